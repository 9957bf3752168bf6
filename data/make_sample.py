"""Write ``data/sample.mcap``: a small, deterministic ROS 2 log of a robot driving in a room.

The room (30 m x 20 m walls, flat floor, eight poles) is ray-cast analytically in numpy; each LiDAR
point is cast from the pose at its own time, so the clouds carry real motion distortion. Topics:
``/lidar/points`` (16 beams x 180 azimuths, per-point time ``t`` in uint32 ns), ``/scan``,
``/imu`` (100 Hz), ``/odom`` (20 Hz, noisy), ``/tf``, ``/tf_static``, ``/ground_truth`` (50 Hz).

Run ``python data/make_sample.py`` from the project root; the same seed gives the same bytes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.ros2.writer import Ros2LogWriter  # noqa: E402
from pipeline.types import ImuSample, LaserScan, PoseStamped, TransformStamped, WheelOdometry  # noqa: E402

START_NS = 1_700_000_000_000_000_000
DURATION_S = 2.0
SPEED_MPS, YAW_RATE = 1.5, 0.3
LIDAR_X, LIDAR_HEIGHT = 0.2, 1.2  # mounting of the LiDAR on base_link
ROOM_X, ROOM_Y = (-15.0, 15.0), (-10.0, 10.0)
POLES = np.array([[4.0, 3.0], [-5.0, 4.0], [6.0, -5.0], [-3.0, -6.0], [10.0, 6.0], [-10.0, -4.0], [0.0, 8.0], [12.0, -8.0]])
POLE_RADIUS = 0.15


def pose_at(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, yaw of base_link at times ``t`` (s): a circle of radius v / omega from the origin."""
    yaw = YAW_RATE * t
    x = SPEED_MPS / YAW_RATE * np.sin(yaw)
    y = SPEED_MPS / YAW_RATE * (1.0 - np.cos(yaw))
    return x, y, yaw


def matrix(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def cast(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Range to the first hit of each ray (floor, walls, poles); inf where nothing is hit."""
    best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = -origins[:, 2] / dirs[:, 2]
        best = np.where((t_floor > 0), np.minimum(best, t_floor), best)
        for axis, bounds in ((0, ROOM_X), (1, ROOM_Y)):
            for wall in bounds:
                t = (wall - origins[:, axis]) / dirs[:, axis]
                best = np.where(t > 0, np.minimum(best, t), best)
        dxy = dirs[:, :2]
        a = np.einsum("ij,ij->i", dxy, dxy)
        for pole in POLES:
            oc = origins[:, :2] - pole
            b = 2 * np.einsum("ij,ij->i", oc, dxy)
            c = np.einsum("ij,ij->i", oc, oc) - POLE_RADIUS**2
            disc = b * b - 4 * a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            best = np.where((disc >= 0) & (t > 0), np.minimum(best, t), best)
    return best


def lidar_cloud(t0: float, rng: np.random.Generator) -> np.ndarray:
    """One 16 x 180 sweep over 0.1 s starting at ``t0``, as a PointCloud2-ready structured array."""
    beams, azimuths, sweep = 16, 180, 0.1
    elevation = np.deg2rad(np.linspace(-15, 15, beams))
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)
    el_grid, az_grid = np.meshgrid(elevation, az, indexing="ij")
    offsets = (az_grid / (2 * np.pi) * sweep).reshape(-1)
    x, y, yaw = pose_at(t0 + offsets)
    local = np.stack((np.cos(el_grid) * np.cos(az_grid), np.cos(el_grid) * np.sin(az_grid), np.sin(el_grid)), axis=-1)
    local = local.reshape(-1, 3)
    world_dirs = np.column_stack((np.cos(yaw) * local[:, 0] - np.sin(yaw) * local[:, 1],
                                  np.sin(yaw) * local[:, 0] + np.cos(yaw) * local[:, 1], local[:, 2]))
    origins = np.column_stack((x + LIDAR_X * np.cos(yaw), y + LIDAR_X * np.sin(yaw), np.full_like(x, LIDAR_HEIGHT)))
    ranges = cast(origins, world_dirs) + rng.normal(0, 0.01, len(local))
    ranges[ranges > 60] = np.nan  # no return
    points = np.zeros(len(local), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                         ("t", "<u4"), ("ring", "<u2")])
    for i, axis in enumerate("xyz"):
        points[axis] = local[:, i] * ranges
    points["intensity"] = np.round(np.clip(100 - ranges, 0, 100))
    points["t"] = np.round(offsets * 1e9).astype(np.uint32)
    points["ring"] = np.repeat(np.arange(beams), azimuths)
    return points


def laser_scan(t: float, rng: np.random.Generator) -> LaserScan:
    n = 360
    angles = -np.pi + 2 * np.pi * np.arange(n) / n
    x, y, yaw = (float(v) for v in pose_at(np.array(t)))
    dirs = np.column_stack((np.cos(yaw + angles), np.sin(yaw + angles), np.zeros(n)))
    ranges = cast(np.tile((x, y, 0.3), (n, 1)), dirs) + rng.normal(0, 0.01, n)
    ranges[ranges > 30] = np.inf
    return LaserScan(_ns(t), "laser", -np.pi, 2 * np.pi / n, 0.1, 30.0, ranges.astype(np.float32), scan_time=0.1)


def _ns(t: float) -> int:
    return START_NS + int(round(t * 1e9))


def main(out: Path) -> None:
    rng = np.random.default_rng(0)
    with Ros2LogWriter(out, chunk_size=256 * 1024) as w:
        static = [
            TransformStamped(START_NS, "base_link", "lidar", matrix(LIDAR_X, 0.0, 0.0, LIDAR_HEIGHT), static=True),
            TransformStamped(START_NS, "base_link", "laser", matrix(0.1, 0.0, 0.0, 0.3), static=True),
            TransformStamped(START_NS, "base_link", "imu_link", np.eye(4), static=True),
        ]
        w.write_tf(static, static=True)
        odom_pose = np.zeros(3)
        steps = int(DURATION_S * 100)
        for k in range(steps + 1):
            t = k / 100
            ns = _ns(t)
            x, y, yaw = (float(v) for v in pose_at(np.array(t)))
            w.write_imu("/imu", ImuSample(ns, "imu_link", np.array([0, 0, YAW_RATE]) + rng.normal(0, 0.01, 3),
                                          np.array([0, SPEED_MPS * YAW_RATE, 9.81]) + rng.normal(0, 0.05, 3)))
            if k % 2 == 0:
                w.write_pose("/ground_truth", PoseStamped(ns, "map", matrix(x, y, yaw)))
            if k % 5 == 0:
                dt = 0.05
                v, om = SPEED_MPS * (1 + rng.normal(0, 0.02)), YAW_RATE * (1 + rng.normal(0, 0.05))
                if k:
                    odom_pose += (v * dt * np.cos(odom_pose[2]), v * dt * np.sin(odom_pose[2]), om * dt)
                T_odom = matrix(*odom_pose)
                w.write_odometry("/odom", WheelOdometry(ns, "odom", "base_link", T_odom, np.array([v, 0, 0]),
                                                        np.array([0, 0, om]), np.eye(6) * 0.01, np.eye(6) * 0.01))
                w.write_tf([TransformStamped(ns, "odom", "base_link", T_odom)])
            if k % 10 == 0 and t < DURATION_S:
                w.write_pointcloud("/lidar/points", lidar_cloud(t, rng), ns, "lidar", log_time_ns=_ns(t + 0.1))
                w.write_scan("/scan", laser_scan(t, rng))


if __name__ == "__main__":
    main(Path(__file__).resolve().parent / "sample.mcap")
