"""Runs that survive being stopped: SIGKILL, SIGTERM and two quick Ctrl-C at a random frame leave
a run folder with every finished frame and a checkpoint, and ``slamkit run --resume`` then ends
with the trajectory of an uninterrupted run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from tests.backends.test_laser_slam import corridor_log
from tests.conftest import ROOT, run_cli

SAMPLE = ROOT / "data" / "sample.mcap"
_RNG = np.random.default_rng(27)


def _command(log: Path, out: Path, *options: str) -> list[str]:
    return [sys.executable, "-m", "cli", "run", str(log), "--out", str(out), *options]


def _finished_frames(folder: Path) -> int:
    """Frames in the appended odometry (its header line aside), 0 before the file exists."""
    try:
        return max(len((folder / "odometry.tum").read_text().splitlines()) - 1, 0)
    except FileNotFoundError:
        return 0


def _stopped_run(command: list[str], out: Path, at_frame: int, signals: tuple[int, ...]) -> tuple[int, Path]:
    """Start a run, send ``signals`` once ``at_frame`` frames are finished; its exit code and folder."""
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while _finished_frames(out / "latest") < at_frame:
        assert process.poll() is None, f"the run ended before frame {at_frame}: {process.stderr.read() if process.stderr else ''}"
        assert time.monotonic() < deadline
        time.sleep(0.005)
    for s in signals:
        process.send_signal(s)
    code = process.wait(timeout=240)
    return code, (out / "latest").resolve()


def _resumed(folder: Path) -> None:
    result = run_cli("run", "--resume", str(folder))
    assert result.returncode == 0, result.stderr
    assert not (folder / "checkpoint").exists()  # a complete run needs none
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]  # no temporary file left behind


def _same_trajectory(folder: Path, reference: Path) -> None:
    ours, theirs = (np.loadtxt(f / "trajectory.tum") for f in (folder, reference))
    assert ours.shape == theirs.shape
    # Within 1e-6 m, not bit for bit: numpy's SIMD sums round by the arrays' alignment in memory, which a
    # checkpoint's arrays need not share with the originals (the last bit of a landmark was seen to differ).
    print(f"largest difference from the uninterrupted run: {np.abs(ours - theirs).max():.3g}")
    assert np.abs(ours - theirs).max() <= 1e-6
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["interrupted"] is None and metrics["resumed_at_frames"]


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str], Path]:
    """The simulated ring corridor (250 scans, 73 loop closures) and its uninterrupted graph run."""
    folder = tmp_path_factory.mktemp("resume")
    log = corridor_log(folder, 50.0, 3.0, 5.0)
    options = ["--topic", "/scan", "--backend", "graph", "--set", "output.checkpoint_every_frames=9"]
    reference = run_cli("run", str(log), "--out", str(folder / "reference"), *options)
    assert reference.returncode == 0, reference.stderr
    return log, options, (folder / "reference" / "latest").resolve()


@pytest.mark.timeout(600)
@pytest.mark.parametrize("signals", [(signal.SIGKILL,), (signal.SIGTERM,), (signal.SIGINT, signal.SIGINT)],
                         ids=["sigkill", "sigterm", "two-ctrl-c"])
def test_a_stopped_graph_run_resumes_to_the_same_trajectory(corridor: tuple[Path, list[str], Path],
                                                            tmp_path: Path, signals: tuple[int, ...]) -> None:
    log, options, reference = corridor
    at_frame = int(_RNG.integers(10, 200))
    code, folder = _stopped_run(_command(log, tmp_path, *options), tmp_path, at_frame, signals)
    assert code == (-signal.SIGKILL if signals == (signal.SIGKILL,) else 130)
    finished = np.loadtxt(folder / "odometry.tum")  # every frame finished before the stop, as the full run has them
    assert len(finished) >= at_frame
    assert np.array_equal(finished, np.loadtxt(reference / "odometry.tum")[:len(finished)])
    assert (folder / "checkpoint" / "state.pkl").exists()
    if code == 130:  # stopped as Ctrl-C stops: the run folder is written for the frames done
        assert json.loads((folder / "metrics.json").read_text())["interrupted"].startswith("interrupted")
    _resumed(folder)
    _same_trajectory(folder, reference)


@pytest.mark.timeout(300)
def test_a_killed_lidar_ekf_run_resumes_to_the_same_trajectory(tmp_path: Path) -> None:
    """KISS-ICP's map and threshold, the pole extractor and the EKF's map (29 trees of a simulated
    park in 40 sweeps) come back from the checkpoint."""
    cfg = SimulationConfig(world="park", duration_s=4.0, seed=0)
    cfg.laser.enabled = False
    log = tmp_path / "park.mcap"
    simulate(cfg, log)
    options = ["--backend", "ekf", "--set", "output.checkpoint_every_frames=4"]
    assert run_cli("run", str(log), "--out", str(tmp_path / "reference"), *options).returncode == 0
    reference = (tmp_path / "reference" / "latest").resolve()
    code, folder = _stopped_run(_command(log, tmp_path / "killed", *options), tmp_path / "killed",
                                int(_RNG.integers(5, 30)), (signal.SIGKILL,))
    assert code == -signal.SIGKILL and not (folder / "metrics.json").exists()
    _resumed(folder)
    _same_trajectory(folder, reference)
    ours, theirs = (json.loads((f / "landmarks.json").read_text())["landmarks"] for f in (folder, reference))
    assert len(ours) >= 20 and [lm["id"] for lm in ours] == [lm["id"] for lm in theirs]
    assert np.abs(np.array([(lm["x"], lm["y"]) for lm in ours]) - [(lm["x"], lm["y"]) for lm in theirs]).max() <= 1e-6


def test_resume_says_what_it_cannot_resume(tmp_path: Path) -> None:
    done = run_cli("run", str(SAMPLE), "--topic", "/scan", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    folder = (tmp_path / "latest").resolve()
    for args, message in ((["--resume", str(folder)], "the run there is complete"),
                          (["--resume", str(tmp_path / "nowhere")], "no such run folder"),
                          ([str(SAMPLE), "--resume", str(folder)], "drop LOG")):
        result = run_cli("run", *args)
        assert result.returncode == 2 and message in result.stderr, result.stderr
    (folder / "checkpoint").mkdir()
    (folder / "checkpoint" / "state.pkl").write_bytes(b"not a pickle")
    result = run_cli("run", "--resume", str(folder))
    assert result.returncode == 2 and "cannot read the checkpoint" in result.stderr, result.stderr


@pytest.mark.timeout(300)
def test_a_killed_camera_graph_run_resumes_to_the_same_trajectory(tmp_path: Path) -> None:
    """The visual odometry's local map and keyframes, the bundle adjustment's graph and the kept
    keyframe images come back from the checkpoint (a simulated RGB-D walk, 30 frames)."""
    cfg = SimulationConfig(world="hallway", duration_s=3.0, seed=0)
    cfg.lidar.enabled = False
    cfg.rgbd.enabled, cfg.rgbd.rate_hz = True, 10.0
    log = tmp_path / "hallway.mcap"
    simulate(cfg, log)
    options = ["--backend", "graph", "--set", "output.checkpoint_every_frames=4"]
    assert run_cli("run", str(log), "--out", str(tmp_path / "reference"), *options).returncode == 0
    reference = (tmp_path / "reference" / "latest").resolve()
    code, folder = _stopped_run(_command(log, tmp_path / "killed", *options), tmp_path / "killed",
                                int(_RNG.integers(6, 24)), (signal.SIGKILL,))
    assert code == -signal.SIGKILL and not (folder / "metrics.json").exists()
    _resumed(folder)
    _same_trajectory(folder, reference)
    assert sorted(p.name for p in (folder / "keyframes").iterdir()) == sorted(
        p.name for p in (reference / "keyframes").iterdir())
    assert (folder / "dense_map.ply").stat().st_size == (reference / "dense_map.ply").stat().st_size


@pytest.mark.timeout(300)
def test_a_killed_noise_bank_run_resumes_to_the_same_trajectory(tmp_path: Path) -> None:
    """The default bank of filters on a landmark log with its ids hidden (ten EKFs, their evidence and
    the stopped ones) comes back from the checkpoint and writes the same chosen filter's path."""
    from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world

    log = tmp_path / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=60, seed=4, stated_noise_scale=0.2), log)
    options = ["--backend", "ekf", "--set", "backend.association=unknown", "--set", "output.checkpoint_every_frames=40"]
    assert run_cli("run", str(log), "--out", str(tmp_path / "reference"), *options).returncode == 0
    reference = (tmp_path / "reference" / "latest").resolve()
    frames = len(np.loadtxt(reference / "trajectory.tum"))
    code, folder = _stopped_run(_command(log, tmp_path / "killed", *options), tmp_path / "killed",
                                int(_RNG.integers(50, frames // 2)), (signal.SIGKILL,))
    assert code == -signal.SIGKILL
    _resumed(folder)
    _same_trajectory(folder, reference)
    ours, theirs = (json.loads((f / "metrics.json").read_text())["estimator"]["noise_bank"] for f in (folder, reference))
    assert ours["chosen"] == theirs["chosen"] and len(ours["filters"]) == 10
    for a, b in zip(ours["filters"], theirs["filters"]):
        assert a["stopped_at_frame"] == b["stopped_at_frame"] and a["landmarks"] == b["landmarks"]
        assert a["log_evidence"] == pytest.approx(b["log_evidence"], abs=0.02)
