"""``slamkit eval`` equals evo's own command-line tools on the real trajectories in ../shared/data."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from pipeline.errors import BadDataError
from pipeline.evaluation import EvaluationOptions, evaluate
from tests.conftest import shared_file

EVO_BIN = Path(sys.executable).parent


def evo_stats(tool: str, fmt: str, reference: Path, estimate: Path, tmp_path: Path, *extra: str) -> dict:
    """The statistics evo_ape / evo_rpe save for one comparison."""
    out = tmp_path / f"{tool}.zip"
    subprocess.run([str(EVO_BIN / tool), fmt, str(reference), str(estimate), *extra, "--save_results", str(out),
                    "--no_warnings"], check=True, capture_output=True, timeout=300)
    with zipfile.ZipFile(out) as z:
        return json.loads(z.read("stats.json"))


CASES = [
    ("kitti", "trajectories/KITTI_00_ORB.txt", "trajectories/KITTI_00_gt.txt"),
    ("tum", "trajectories/fr2_desk_ORB.txt", "trajectories/fr2_desk_groundtruth.txt"),
]


@pytest.mark.realdata
@pytest.mark.parametrize(("fmt", "estimate", "reference"), CASES)
def test_ape_and_rpe_equal_evo(fmt: str, estimate: str, reference: str, tmp_path: Path) -> None:
    est, ref = shared_file(estimate), shared_file(reference)
    ours = evaluate(est, ref, EvaluationOptions(file_format=fmt, align="se3"))
    ape = evo_stats("evo_ape", fmt, ref, est, tmp_path, "-a")
    rpe = evo_stats("evo_rpe", fmt, ref, est, tmp_path, "-a", "--delta", "1", "--delta_unit", "f")
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours["ape_m"][key] == pytest.approx(ape[key], abs=1e-9)
        assert ours["rpe_m"][key] == pytest.approx(rpe[key], abs=1e-9)


@pytest.mark.realdata
def test_sim3_and_metre_deltas_equal_evo(tmp_path: Path) -> None:
    est, ref = shared_file("trajectories/KITTI_00_ORB.txt"), shared_file("trajectories/KITTI_00_gt.txt")
    ours = evaluate(est, ref, EvaluationOptions(align="sim3", rpe_delta=100, rpe_unit="m"))
    ape = evo_stats("evo_ape", "kitti", ref, est, tmp_path, "-as")
    rpe = evo_stats("evo_rpe", "kitti", ref, est, tmp_path, "-as", "--delta", "100", "--delta_unit", "m")
    assert ours["ape_m"]["rmse"] == pytest.approx(ape["rmse"], abs=1e-9)
    assert ours["rpe_m"]["rmse"] == pytest.approx(rpe["rmse"], abs=1e-9)
    assert ours["kitti"]["segments"] > 1000 and 0.3 < ours["kitti"]["drift_percent"] < 2.0


def test_clear_errors_for_no_overlap_and_bad_files(tmp_path: Path) -> None:
    a, b = tmp_path / "a.tum", tmp_path / "b.tum"
    a.write_text("".join(f"{t} {t} 0 0 0 0 0 1\n" for t in range(10)))
    b.write_text("".join(f"{t + 1000} {t} 0 0 0 0 0 1\n" for t in range(10)))
    with pytest.raises(BadDataError, match="no poses within 0.01 s of each other"):
        evaluate(a, b)
    c = tmp_path / "c.txt"
    c.write_text("1 2 3\n")
    with pytest.raises(BadDataError, match="3 columns per line; TUM has 8, KITTI 12, EuRoC"):
        evaluate(c, a)
    with pytest.raises(BadDataError, match="no such trajectory file"):
        evaluate(tmp_path / "missing.tum", a)
    static = tmp_path / "static.tum"
    static.write_text("".join(f"{t} 0 0 0 0 0 0 1\n" for t in range(10)))
    with pytest.raises(BadDataError, match="cannot align"):
        evaluate(static, static, EvaluationOptions(align="sim3"))


@pytest.mark.realdata
def test_mcap_topics_equal_evo_on_the_real_turtlebot_log(tmp_path: Path) -> None:
    log = shared_file("trajectories/nav2_turtlebot.mcap")
    ours = evaluate(f"{log}:/odom", f"{log}:/amcl_pose", EvaluationOptions(max_difference_s=0.05))
    out = tmp_path / "ape.zip"
    subprocess.run([str(EVO_BIN / "evo_ape"), "bag2", str(log), "/amcl_pose", "/odom", "-a", "--t_max_diff", "0.05",
                    "--save_results", str(out), "--no_warnings"], check=True, capture_output=True, timeout=300)
    with zipfile.ZipFile(out) as z:
        theirs = json.loads(z.read("stats.json"))
    assert ours["matched_poses"] == 134
    for key in ("rmse", "mean", "max"):
        assert ours["ape_m"][key] == pytest.approx(theirs[key], abs=1e-9)
    with pytest.raises(BadDataError, match="carries tf2_msgs/msg/TFMessage, not poses"):
        evaluate(f"{log}:/tf", f"{log}:/amcl_pose")
    with pytest.raises(BadDataError, match="no messages on topic '/odm'; its topics are: /amcl_pose, /odom"):
        evaluate(f"{log}:/odm", f"{log}:/amcl_pose")


@pytest.mark.realdata
@pytest.mark.parametrize(("evo_mode", "reference", "estimate", "poses"), [
    ("bag", "trajectories/ROS_example.bag:groundtruth", "trajectories/ROS_example.bag:ORB-SLAM", 2550),
    ("euroc", "trajectories/V102_groundtruth.csv", "trajectories/V102.txt", 798),
])
def test_ros1_bag_topics_and_euroc_csv_equal_evo(evo_mode: str, reference: str, estimate: str, poses: int,
                                                 tmp_path: Path) -> None:
    """A ROS 1 bag's pose topics (``LOG:TOPIC``, as for an MCAP) and EuRoC's ground-truth CSV."""
    def resolved(name: str) -> str:
        log, _, topic = name.partition(":")
        return f"{shared_file(log)}:{topic}" if topic else str(shared_file(log))

    ours = evaluate(resolved(estimate), resolved(reference))
    evo_args = ([str(shared_file(reference.partition(":")[0])), reference.partition(":")[2], estimate.partition(":")[2]]
                if evo_mode == "bag" else [str(shared_file(reference)), str(shared_file(estimate))])
    out = tmp_path / "ape.zip"
    subprocess.run([str(EVO_BIN / "evo_ape"), evo_mode, *evo_args, "-a", "--save_results", str(out), "--no_warnings"],
                   check=True, capture_output=True, timeout=300)
    with zipfile.ZipFile(out) as z:
        theirs = json.loads(z.read("stats.json"))
    assert ours["matched_poses"] == poses
    for key in ("rmse", "mean", "max"):
        assert ours["ape_m"][key] == pytest.approx(theirs[key], abs=1e-9)
