"""Frames per second of ``slamkit run --backend none`` next to ``kiss_icp_pipeline`` on the same sweeps.

Simulates a city drive (``--duration`` s of 64 x 1024 sweeps at 10 Hz) into MCAP, and writes the
same sweeps as KITTI ``.bin`` files (the form kiss_icp_pipeline's generic loader reads; its MCAP
loader fails on mcap-ros2-support's messages, see the README). Both commands run whole, as a user
runs them, with the same range limits and voxel size; each is timed from start to exit, so
reading, deskewing and writing results all count. kiss_icp_pipeline reads no per-point time from
.bin files, so it does not deskew, and it writes poses only: slamkit runs without deskew writing its
KITTI and TUM poses (like for like: ``mapping.enabled=false``, ``output.formats=[tum,kitti]``), then
with its maps, grid, results MCAP and plots, then with deskew too; and first the lean profile
(``odometry.profile=lean``: KISS-ICP's own step and nothing else) writing poses only.
Targets (issue 26): the lean profile at least 0.95 of the peer, the default with every output and
deskew at least 0.8.
Each command runs ``--repeat`` times, interleaved, and its fastest run counts. Each also runs on the
log's first sweeps alone (0.2 s), to split its time into starting up (imports, opening the log, writing
the run folder) and the frames after: the per-frame ratio is what a long log tends to.
Run: ``.venv/bin/python benchmarks/odometry.py [--duration 10] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import simulate  # noqa: E402
from pipeline.sources.config import SourceConfig  # noqa: E402
from pipeline.sources.mcap_source import McapSource  # noqa: E402
from benchmarks.results import recorded  # noqa: E402


def timed(command: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(command, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def write_logs(log: Path, scans: Path, duration_s: float) -> int:
    """A simulated city drive into ``log``, and its sweeps as KITTI .bin files into ``scans``; the sweep count."""
    config = SimulationConfig(world="city", duration_s=duration_s)
    config.imu.enabled = config.odometry.enabled = False  # the same input for both: the sweeps alone
    simulate(config, log)
    scans.mkdir()
    frames = 0
    for frame in McapSource(log, SourceConfig()):
        cloud = frame.data
        intensity = cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud), np.float32)
        np.column_stack((cloud.points_xyz, intensity)).astype(np.float32).tofile(scans / f"{frame.index:06d}.bin")
        frames += 1
    return frames


def commands(bin_dir: Path, log: Path, scans: Path, runs: Path) -> dict[str, list[str]]:
    """The peer's command and slamkit's four, on ``log`` (slamkit) and ``scans`` (the peer)."""
    out = {"peer": [str(bin_dir / "kiss_icp_pipeline"), "--dataloader", "generic", "--config", "kiss.yaml", str(scans)]}
    poses_only = ["--set", "mapping.enabled=false", "--set", "output.formats=[tum,kitti]"]
    lean = ["--set", "odometry.profile=lean", *poses_only]
    for label, deskew, outputs in (("lean, no deskew, poses only", "false", lean),
                                   ("no deskew, poses only", "false", poses_only), ("no deskew, all outputs", "false", []),
                                   ("deskew, all outputs", "true", [])):
        out[label] = [str(bin_dir / "slamkit"), "run", str(log), "--out", str(runs),
                      "--set", "odometry.voxel_size_m=1.0", "--set", "odometry.initial_guess=constant_velocity",
                      "--set", f"odometry.deskew={deskew}", *outputs]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3, help="runs of each command; the fastest counts")
    args = parser.parse_args()
    bin_dir = Path(sys.executable).parent
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        frames = write_logs(tmp_path / "city.mcap", tmp_path / "scans", args.duration)
        start_frames = write_logs(tmp_path / "start.mcap", tmp_path / "start", 0.2)  # the same drive's first sweeps
        (tmp_path / "kiss.yaml").write_text(
            "out_dir: results\ndata:\n  max_range: 100.0\n  min_range: 1.0\n  deskew: true\nmapping:\n  voxel_size: 1.0\n"
        )
        whole = commands(bin_dir, tmp_path / "city.mcap", tmp_path / "scans", tmp_path / "runs")
        start = commands(bin_dir, tmp_path / "start.mcap", tmp_path / "start", tmp_path / "runs")
        best = {label: float("inf") for label in whole}
        best_start = dict(best)
        for _ in range(args.repeat):  # interleaved, best of each: the machines are shared and noisy
            for label in whole:
                best[label] = min(best[label], timed(whole[label], tmp_path))
                best_start[label] = min(best_start[label], timed(start[label], tmp_path))
    peer, peer_start = best.pop("peer"), best_start.pop("peer")
    peer_frame = (peer - peer_start) / (frames - start_frames)
    print(f"{frames} sweeps of 64 x 1024 points (city, {args.duration:.0f} s), fastest of {args.repeat} runs each; "
          f"start: the run on the first {start_frames} sweeps; per frame: the rest over the other sweeps")
    print(f"kiss_icp_pipeline (.bin, no deskew):       {frames / peer:6.2f} frames/s ({peer:.1f} s; "
          f"start {peer_start:.2f} s, {1e3 * peer_frame:.1f} ms per frame)")
    for label, elapsed in best.items():
        per_frame = (elapsed - best_start[label]) / (frames - start_frames)
        print(f"slamkit run --backend none (MCAP, {label + '):':30s} {frames / elapsed:6.2f} frames/s ({elapsed:.1f} s; "
              f"start {best_start[label]:.2f} s, {1e3 * per_frame:.1f} ms per frame)  ratio to kiss_icp_pipeline "
              f"{peer / elapsed:.2f}, per frame {peer_frame / per_frame:.2f}")


if __name__ == "__main__":
    with recorded("odometry"):
        main()
