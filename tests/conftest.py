"""Shared fixtures: tiny ROS 2 MCAP logs written into a temporary folder, and the real data."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pipeline.ros2.writer import Ros2LogWriter
from pipeline.types import ImuSample, PoseStamped, TransformStamped, WheelOdometry

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
T0 = 1_700_000_000_000_000_000


def shared_file(relative: str) -> Path:
    """A file of ../shared/data, or skip the test with the reason when it is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (clone outside the workplace)")
    return path


def planar_pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def cloud_points(n: int, t_span_s: float = 0.1, seed: int = 0) -> np.ndarray:
    """A structured x, y, z (float32), intensity, t (uint32 ns offset), ring cloud of ``n`` points."""
    rng = np.random.default_rng(seed)
    points = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4"),
                                ("ring", "<u2")])
    points["x"], points["y"], points["z"] = rng.uniform(-20, 20, (3, n))
    points["intensity"] = rng.uniform(0, 255, n)
    points["t"] = np.linspace(0, t_span_s * 1e9, n).astype(np.uint32)
    points["ring"] = np.arange(n) % 16
    return points


@pytest.fixture
def make_log(tmp_path: Path) -> Callable[..., Path]:
    """A writer of a small LiDAR log: ``frames`` clouds at 10 Hz with IMU, odometry, TF, truth."""

    def make(
        name: str = "log.mcap", frames: int = 5, points: int = 1000, chunk_size: int = 64 * 1024,
        extra: Callable[[Ros2LogWriter], None] | None = None, **writer_args: object,
    ) -> Path:
        path = tmp_path / name
        with Ros2LogWriter(path, chunk_size=chunk_size, **writer_args) as w:
            w.write_tf([TransformStamped(T0, "base_link", "lidar", planar_pose(0.5, 0.0, 0.0, 1.5), static=True)],
                       static=True)
            for k in range(frames * 10 + 1):
                stamp = T0 + k * 10_000_000  # 100 Hz
                t = k * 0.01
                w.write_imu("/imu", ImuSample(stamp, "imu", np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.0, 9.81])))
                if k % 5 == 0:
                    T = planar_pose(1.0 * t, 0.0, 0.1 * t)
                    w.write_odometry("/odom", WheelOdometry(stamp, "odom", "base_link", T, np.array([1.0, 0, 0]),
                                                            np.array([0, 0, 0.1]), np.eye(6), np.eye(6)))
                    w.write_tf([TransformStamped(stamp, "odom", "base_link", T)])
                    w.write_pose("/ground_truth", PoseStamped(stamp, "map", T))
                if k % 10 == 0 and k < frames * 10:
                    w.write_pointcloud("/lidar/points", cloud_points(points, seed=k), stamp, "lidar")
            if extra is not None:
                extra(w)
        return path

    return make


def run_cli(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    """Run ``slamkit ARGS`` as a user would, capturing its output."""
    return subprocess.run([sys.executable, "-m", "cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300)
