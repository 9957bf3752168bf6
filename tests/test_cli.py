"""The command line as a user meets it: real files in, tables or JSON out, clear errors, no tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.conftest import ROOT, run_cli, shared_file

SAMPLE = ROOT / "data" / "sample.mcap"


def assert_clean_error(result, code: int, *fragments: str) -> None:
    assert result.returncode == code, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    for fragment in fragments:
        assert fragment in result.stderr


@pytest.mark.realdata
def test_info_json_on_the_real_turtlebot_log() -> None:
    log = shared_file("trajectories/nav2_turtlebot.mcap")
    result = run_cli("info", str(log), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    topics = {t["topic"]: t for t in info["topics"]}
    assert topics["/odom"]["message_count"] == 2639 and topics["/odom"]["type"] == "nav_msgs/msg/Odometry"
    assert topics["/tf"]["message_count"] == 5422 and topics["/tf"]["role"] == "tf"
    assert topics["/tf_static"]["message_count"] == 1
    assert topics["/amcl_pose"]["role"] == "pose" and topics["/odom"]["role"] == "odometry"
    assert info["message_count"] == 8197 and info["duration_s"] == pytest.approx(97.355, abs=1e-3)
    assert topics["/odom"]["rate_hz"] == pytest.approx(2639 / info["duration_s"])


@pytest.mark.realdata
def test_real_log_streams_every_message_in_order() -> None:
    from pipeline.sources.mcap_records import McapMessageStream
    from pipeline.sources.tf_buffer import TransformBuffer
    from pipeline.ros2.convert import CONVERTERS
    from mcap_ros2.decoder import DecoderFactory

    stream = McapMessageStream(shared_file("trajectories/nav2_turtlebot.mcap"))
    factory, tf, times, stamps = DecoderFactory(), TransformBuffer(cache_s=200), [], []
    for m in stream:
        times.append(m.log_time)
        if m.channel.topic in ("/tf", "/tf_static"):
            for t in CONVERTERS["tf2_msgs/msg/TFMessage"](factory.decoder_for("cdr", m.schema)(bytes(m.data)), m.channel.topic):
                tf.add(t)
                stamps.append(t.stamp_ns)
    assert len(times) == 8197 and times == sorted(times)
    assert "rplidar_link" in tf.frames
    # The header stamps are simulation time (about 930 s), not the wall-clock log times.
    middle = sorted(stamps)[len(stamps) // 2]
    assert tf.lookup("base_link", "rplidar_link", middle) is not None
    T_map_base = tf.lookup("map", "base_link", middle)
    assert T_map_base is not None and abs(T_map_base[2, 3]) < 0.5  # a ground robot


def test_info_table_and_frames_on_the_sample() -> None:
    result = run_cli("info", str(SAMPLE), "--frames", "--topic", "/lidar/points")
    assert result.returncode == 0, result.stderr
    assert "/lidar/points" in result.stdout and "sensor_msgs/msg/PointCloud2" in result.stdout
    assert "frames of /lidar/points (lidar): 20" in result.stdout
    assert "ground truth in 20" in result.stdout and "extrinsics from TF in 20" in result.stdout


def test_info_json_frames_of_the_scan(tmp_path: Path) -> None:
    result = run_cli("info", str(SAMPLE), "--json", "--topic", "/scan")
    frames = json.loads(result.stdout)["frames"]
    assert frames["kind"] == "scan" and frames["frames"] == 20 and frames["imu_samples"] > 150


def test_config_prints_defaults_and_rejects_unknown_keys() -> None:
    result = run_cli("config")
    assert result.returncode == 0 and "primary_topic: null" in result.stdout
    assert_clean_error(run_cli("config", "--set", "source.primary_topik=/x"), 2, "unknown key 'source.primary_topik'")


def test_bad_inputs_end_in_clear_errors(tmp_path: Path) -> None:
    assert_clean_error(run_cli("info", str(tmp_path / "missing.mcap")), 3, "no such file")
    assert_clean_error(run_cli("info", str(tmp_path)), 3, "is a directory")
    (tmp_path / "empty.mcap").touch()
    assert_clean_error(run_cli("info", str(tmp_path / "empty.mcap")), 3, "the file is empty")
    (tmp_path / "text.mcap").write_text("hello")
    assert_clean_error(run_cli("info", str(tmp_path / "text.mcap")), 3, "not a log slamkit reads")
    (tmp_path / "a-file").touch()
    assert_clean_error(run_cli("run", str(SAMPLE), "--topic", "/scan", "--out", str(tmp_path / "a-file")), 2, "is a file")
    assert_clean_error(run_cli("run", str(SAMPLE), "-c", str(tmp_path)), 2, "is a folder")


def test_version_and_exit_codes_of_stopped_runs(tmp_path: Path) -> None:
    """--version prints it; a run stopped by bad data exits 4 with its folder written (zero frames included)."""
    shown = run_cli("--version")
    assert shown.returncode == 0 and shown.stdout.startswith("slamkit ")
    stopped = run_cli("run", str(SAMPLE), "--topic", "/lidar/points", "--set", "odometry.min_range_m=90",
                      "--out", str(tmp_path / "runs"))
    assert stopped.returncode == 4 and "stopped by an error" in stopped.stderr and "Traceback" not in stopped.stderr
    assert (tmp_path / "runs" / "latest" / "metrics.json").is_file()


def test_topic_that_does_not_exist_lists_the_valid_ones() -> None:
    result = run_cli("info", str(SAMPLE), "--topic", "/velodyne_points")
    assert_clean_error(result, 2, "topic '/velodyne_points'", "/ground_truth, /imu, /lidar/points")


def test_several_primaries_ask_for_a_choice() -> None:
    assert_clean_error(run_cli("info", str(SAMPLE), "--frames"), 2, "pick one with --topic")


def test_truncated_and_corrupt_logs_on_the_command_line(make_log: Callable[..., Path], tmp_path: Path) -> None:
    full = make_log(frames=8, points=2000, chunk_size=16 * 1024)
    data = full.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    result = run_cli("info", str(truncated), "--frames")
    assert result.returncode == 0, result.stderr
    assert "truncated log: read" in result.stderr and "(no summary: read whole)" in result.stdout

    corrupt = bytearray(data)
    middle = len(data) // 3
    corrupt[middle : middle + 16] = bytes(16)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(corrupt))
    assert_clean_error(run_cli("info", str(broken), "--frames"), 3, "corrupt chunk at byte offset", "--skip-corrupt")
    skipped = run_cli("info", str(broken), "--frames", "--skip-corrupt")
    assert skipped.returncode == 0, skipped.stderr
    assert "skipped corrupt chunk at byte offset" in skipped.stderr


def test_wrong_options_print_usage_not_a_traceback() -> None:
    result = run_cli("run", "x.mcap", "--bogus")
    assert_clean_error(result, 2, "No such option: --bogus", "Usage: slamkit run")
    assert_clean_error(run_cli("info"), 2, "Missing argument")


def test_run_writes_a_folder_and_says_where(tmp_path: Path) -> None:
    log = tmp_path / "corridor.mcap"
    made = run_cli("simulate", "--world", "corridor", "--duration", "3", "--sensors", "laser,odometry", "--out", str(log))
    assert made.returncode == 0, made.stderr
    result = run_cli("run", str(log), "--out", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stderr
    assert "30 frames" in result.stdout and "run folder:" in result.stdout
    assert (tmp_path / "runs" / "latest" / "odometry.tum").exists()
    assert_clean_error(run_cli("run", str(log), "--backend", "slam"), 2, "available backends: none, ekf, graph")
    for backend in ("ekf", "graph"):  # a 2D laser log runs through either estimator
        mapped = run_cli("run", str(log), "--backend", backend, "--out", str(tmp_path / backend))
        assert mapped.returncode == 0, mapped.stderr
        assert (tmp_path / backend / "latest" / "occupancy.pgm").exists()


@pytest.mark.realdata
def test_eval_prints_evo_figures_and_json() -> None:
    est, ref = shared_file("trajectories/fr2_desk_ORB.txt"), shared_file("trajectories/fr2_desk_groundtruth.txt")
    table = run_cli("eval", str(est), str(ref))
    assert table.returncode == 0, table.stderr
    assert "APE (m)" in table.stdout and "0.008119" in table.stdout  # evo_ape's rmse for this pair
    as_json = json.loads(run_cli("eval", str(est), str(ref), "--json", "--align", "sim3").stdout)
    assert as_json["align"] == "sim3" and as_json["matched_poses"] > 2000
    assert_clean_error(run_cli("eval", str(est), str(ref), "--align", "affine"), 2, "--align affine: choose one of")


def test_small_failure_paths(make_log: Callable[..., Path], tmp_path: Path) -> None:
    """A log with no sensor topic is a bad log (3); --plot-frame past the end says so (2); -v and --debug
    work after the command too."""
    no_sensor = make_log("imu-only.mcap", frames=0)
    assert_clean_error(run_cli("run", str(no_sensor), "--out", str(tmp_path / "runs")), 3, "no primary sensor topic")
    assert_clean_error(run_cli("features", str(SAMPLE), "--topic", "/scan", "--plot", str(tmp_path / "p.png"),
                               "--plot-frame", "5000"), 2, "--plot-frame 5000", "has 20 frames")
    verbose = run_cli("info", str(SAMPLE), "-v", "--debug")
    assert verbose.returncode == 0, verbose.stderr


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path: Path) -> None:
    """timeout, docker stop and Slurm send SIGTERM: the run writes the frames done and exits 130."""
    import signal
    import time

    log = tmp_path / "city.mcap"
    made = run_cli("simulate", "--world", "city", "--duration", "20", "--sensors", "lidar,imu,odometry",
                   "--lidar-beams", "32", "--out", str(log))
    assert made.returncode == 0, made.stderr
    runs = tmp_path / "runs"
    process = subprocess.Popen([sys.executable, "-m", "cli", "run", str(log), "--out", str(runs)], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(runs.glob("city-*/config.yaml")):
        time.sleep(0.05)
    time.sleep(1.0)  # some frames in
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    metrics = json.loads((runs / "latest" / "metrics.json").read_text())
    assert metrics["interrupted"] == "interrupted by the user" and 0 < metrics["frames"] < 200
    assert (runs / "latest" / "trajectory.tum").is_file()


def test_a_damaged_schema_record_is_a_bad_log(tmp_path: Path) -> None:
    """A flipped byte in a schema name outside the chunks was a UnicodeDecodeError (internal error)."""
    data = bytearray(SAMPLE.read_bytes())
    data[data.rfind(b"sensor_msgs/msg/PointCloud2") + 3] = 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    assert_clean_error(run_cli("info", str(damaged)), 3, "corrupt schema record at byte offset", "--skip-corrupt")
    assert run_cli("info", str(damaged), "--skip-corrupt").returncode == 0


def test_a_log_cut_before_its_first_message_is_a_bad_log(tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[:650_000])  # the sample's one chunk is 686 kB: nothing complete is left
    result = run_cli("run", str(cut), "--topic", "/scan", "--out", str(tmp_path / "runs"))
    assert_clean_error(result, 3, "no readable topic at all", "truncated")


def test_info_reads_a_landmark_log_and_a_carmen_log(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    assert run_cli("simulate", "--landmarks", "20", "--set", "steps=30", "--out", str(log)).returncode == 0
    done = run_cli("info", str(log), "--json")
    assert done.returncode == 0, done.stderr
    topics = {t["topic"]: t for t in json.loads(done.stdout)["topics"]}
    assert topics["ODOMETRY"]["message_count"] == 29 and topics["LANDMARK"]["role"] == "landmarks"
    ranges = " ".join(["2.0"] * 180)
    carmen = tmp_path / "lab.clf"
    carmen.write_text("".join(f"FLASER 180 {ranges} 0 0 0 0 0 0 {t}.0 host {t}.0\n" for t in range(1, 6)))
    done = run_cli("info", str(carmen), "--json")
    assert done.returncode == 0, done.stderr
    assert {t["topic"]: t["message_count"] for t in json.loads(done.stdout)["topics"]}["FLASER"] == 5
