"""Simulated 64 x 1024 LiDAR sweeps per second, written to MCAP, and the ratio to real time at 10 Hz.

The baseline is the sensor's own rate: 10 sweeps per second of real time. Ray casting alone
(Open3D's RaycastingScene on the same rays) is printed beside it, so the cost of everything else
(poses per column, noise, encoding, zstd, writing) shows. Target: at least 20 sweeps/s.
Run: ``.venv/bin/python benchmarks/simulate.py [--world city] [--duration 10]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.sensors import LidarPattern, Scene, mount  # noqa: E402
from pipeline.simulation.simulate import build_world_and_track, simulate  # noqa: E402
from benchmarks.results import recorded  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="city")
    parser.add_argument("--duration", type=float, default=10.0)
    args = parser.parse_args()
    cfg = SimulationConfig(world=args.world, duration_s=args.duration)
    cfg.imu.enabled = cfg.odometry.enabled = False  # LiDAR only: the figure is sweeps per second
    world, track = build_world_and_track(cfg)
    scene, pattern = Scene(world), LidarPattern.of(cfg.lidar)
    sweeps = int(round(args.duration * cfg.lidar.rate_hz))
    origin = track.at(np.array([0.0]))[1][0] + mount(cfg.lidar.mount_xyz)[:3, 3]
    rays = pattern.directions.reshape(-1, 3)
    start = time.perf_counter()
    for _ in range(sweeps):
        scene.cast(np.broadcast_to(origin, rays.shape), rays)
    cast_rate = sweeps / (time.perf_counter() - start)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = simulate(cfg, Path(tmp) / "bench.mcap")
        elapsed = time.perf_counter() - start
        size = (Path(tmp) / "bench.mcap").stat().st_size
    written = result.messages[cfg.lidar.topic]
    rate = written / elapsed
    print(f"world {args.world}: {len(world.triangles)} triangles; {written} sweeps of {cfg.lidar.beams}x{cfg.lidar.columns}, "
          f"{size / 1e6:.0f} MB, in {elapsed:.2f} s (world building included)")
    print(f"simulate (cast + encode + write): {rate:6.1f} sweeps/s   ratio to real time at 10 Hz: {rate / 10:.2f}")
    print(f"ray casting alone:                {cast_rate:6.1f} sweeps/s   simulate / cast-only: {rate / cast_rate:.2f}")


if __name__ == "__main__":
    with recorded("simulate"):
        main()
