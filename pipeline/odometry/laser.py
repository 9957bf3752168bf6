"""2D laser odometry: point-to-line ICP of each scan against a local map of recent keyframes.

Written here because no maintained Python library matches planar scans: Open3D's ICP is 3D and
degenerate on points that all lie in a plane, and the classic 2D matchers (CSM, Karto) ship no
Python packages. Each scan is predicted with wheel odometry (or constant velocity), deskewed to its
first beam with that prediction when the scan gives its beams' time increment, registered by
Gauss-Newton on (x, y, theta) with a Huber kernel, with correspondences from a KD-tree over the
map and line normals from each map point's neighbours.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial import cKDTree

from pipeline.geometry import wrap_angle
from pipeline.errors import BadDataError
from pipeline.geometry import planar_from_pose, planar_pose
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.types import LaserScan, OdometryStep, SensorFrame

_PLANAR_LOCKED_VARIANCE = 1e-8  # z, roll, pitch of planar odometry: known, not estimated


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2]))])


def _between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The pose of b in a's frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(b[2] - a[2]))])


def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + pose[:2]


class _LocalMap:
    """Points of the last keyframes in the odometry frame, thinned to a grid, with line normals."""

    def __init__(self, keyframes: int, resolution: float) -> None:
        self._clouds: deque[np.ndarray] = deque(maxlen=keyframes)
        self._resolution = resolution
        self.points = np.zeros((0, 2))
        self.normals = np.zeros((0, 2))
        self.planarity = np.zeros(0)
        self.tree: cKDTree | None = None

    def add(self, points_odom: np.ndarray) -> None:
        self._clouds.append(points_odom)
        merged = np.vstack(self._clouds)
        _, keep = np.unique(np.floor(merged / self._resolution).astype(np.int64), axis=0, return_index=True)
        self.points = merged[np.sort(keep)]
        self.tree = cKDTree(self.points)
        k = min(6, len(self.points))
        _, neighbours = self.tree.query(self.points, k=k)
        local = self.points[neighbours] - self.points[neighbours].mean(axis=1, keepdims=True)
        eigenvalues, eigenvectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
        self.normals = eigenvectors[:, :, 0]  # the direction of least spread: across the line
        self.planarity = eigenvalues[:, 0] / np.maximum(eigenvalues[:, 1], 1e-12)


class LaserOdometry:
    """Odometry of one planar scanner: ``step(frame)`` registers the scan and returns an OdometryStep."""

    def __init__(self, config: LaserMatcherConfig) -> None:
        self.config = config
        self._map = _LocalMap(config.map_keyframes, config.map_resolution_m)
        self._pose = np.zeros(3)
        self._last_keyframe: np.ndarray | None = None
        self._last_odometry: np.ndarray | None = None
        self._last_delta = np.zeros(3)
        self._last_stamp: int | None = None
        self._index = 0
        self.last_points_base: np.ndarray | None = None  # the last scan, deskewed, in its base frame (for the maps)
        self.sensor_origin_base = np.zeros(3)

    def deskewed_points_base(self) -> np.ndarray | None:
        """The last scan's valid returns, deskewed, in its base frame (z = 0), in beam order."""
        return self.last_points_base

    def metrics(self) -> dict:
        """The 2D matcher reports no figures of its own."""
        return {}

    def _prediction(self, frame: SensorFrame) -> tuple[np.ndarray, str]:
        if frame.wheel_odometry:
            odometry = planar_from_pose(frame.wheel_odometry[-1].T_odom_base)
            previous, self._last_odometry = self._last_odometry, odometry
            if previous is not None:
                return _between(previous, odometry), "wheel_odometry"
        return self._last_delta, "constant_velocity"

    def step(self, frame: SensorFrame) -> OdometryStep:
        scan = frame.data
        if not isinstance(scan, LaserScan):
            raise BadDataError(f"frame {frame.index}: laser odometry needs LaserScan data, got {type(scan).__name__}")
        keep = scan.valid & (scan.ranges <= self.config.max_range_m)
        r, a = scan.ranges[keep].astype(np.float64), scan.angles[keep]
        points = np.column_stack((r * np.cos(a), r * np.sin(a)))
        if frame.T_base_sensor is not None:
            points = points @ frame.T_base_sensor[:2, :2].T + frame.T_base_sensor[:2, 3]
        delta, guess = self._prediction(frame)
        if scan.time_increment > 0:
            beam_times = np.flatnonzero(keep) * scan.time_increment
            if self._last_stamp is not None:
                points = self._deskew(points, beam_times, delta, (frame.stamp_ns - self._last_stamp) / 1e9)
            elif frame.wheel_odometry:  # the first scan: the odometry's twist over one second
                odom = frame.wheel_odometry[-1]
                points = self._deskew(points, beam_times, np.array([*odom.twist_linear[:2], odom.twist_angular[2]]), 1.0)
        self._last_stamp = frame.stamp_ns
        previous = self._pose
        if self._index == 0 or len(points) < 10:
            pose, covariance = _compose(previous, delta), np.diag([0.1, 0.1, 0.05]) ** 2
            if self._index == 0:
                pose = np.zeros(3)
        else:
            pose, covariance = self._register(points, _compose(previous, delta))
        self._last_delta = _between(previous, pose)
        self._pose = pose
        moved = self._last_keyframe is None or (
            np.hypot(*_between(self._last_keyframe, pose)[:2]) > self.config.keyframe_distance_m
            or abs(wrap_angle(pose[2] - self._last_keyframe[2])) > np.deg2rad(self.config.keyframe_angle_deg))
        if moved and len(points) >= 10:
            self._map.add(_transform(pose, points))
            self._last_keyframe = pose
        cov6 = np.diag([0.0, 0.0, _PLANAR_LOCKED_VARIANCE, _PLANAR_LOCKED_VARIANCE, _PLANAR_LOCKED_VARIANCE, 0.0])
        cov6[np.ix_([0, 1, 5], [0, 1, 5])] = covariance
        step = OdometryStep(self._index, frame.stamp_ns, planar_pose(*pose), planar_pose(*self._last_delta), cov6, False,
                            guess)
        self.last_points_base = np.column_stack((points, np.zeros(len(points))))
        self.sensor_origin_base = (np.zeros(3) if frame.T_base_sensor is None else frame.T_base_sensor[:3, 3].copy())
        self._index += 1
        return step

    @staticmethod
    def _deskew(points: np.ndarray, beam_times: np.ndarray, delta: np.ndarray, period_s: float) -> np.ndarray:
        """Points moved to the scan's first beam, assuming the predicted motion at constant velocity."""
        if period_s <= 0:
            return points
        fraction = beam_times / period_s
        theta = fraction * delta[2]
        c, s = np.cos(theta), np.sin(theta)
        x, y = points[:, 0], points[:, 1]
        return np.column_stack((c * x - s * y + fraction * delta[0], s * x + c * y + fraction * delta[1]))

    def _register(self, points: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton point-to-line ICP from ``guess``; the pose and its 3x3 covariance."""
        pose = guess.copy()
        tree, normals, targets = self._map.tree, self._map.normals, self._map.points
        assert tree is not None  # registering needs a map: the first scan makes one
        distance = self.config.max_correspondence_m
        H = np.eye(3)
        residuals = np.zeros(1)
        for iteration in range(self.config.max_iterations):
            moved = _transform(pose, points)
            found, index = tree.query(moved, distance_upper_bound=distance)
            valid = np.isfinite(found) & (self._map.planarity[np.minimum(index, len(targets) - 1)] < 0.1)
            if np.count_nonzero(valid) < 10:
                break
            n, q, p, m = normals[index[valid]], targets[index[valid]], points[valid], moved[valid]
            residuals = np.einsum("ij,ij->i", n, m - q)
            c, s = np.cos(pose[2]), np.sin(pose[2])
            d_theta = np.column_stack((-s * p[:, 0] - c * p[:, 1], c * p[:, 0] - s * p[:, 1]))
            J = np.column_stack((n, np.einsum("ij,ij->i", n, d_theta)))
            weights = np.minimum(1.0, self.config.huber_m / np.maximum(np.abs(residuals), 1e-12))
            H = J.T @ (J * weights[:, None])
            step = -np.linalg.solve(H + 1e-9 * np.eye(3), J.T @ (weights * residuals))
            pose = np.array([pose[0] + step[0], pose[1] + step[1], float(wrap_angle(pose[2] + step[2]))])
            if np.abs(step[:2]).max() < 1e-4 and abs(step[2]) < 1e-5:
                if distance > 2 * self.config.huber_m and iteration < self.config.max_iterations - 1:
                    distance = max(distance / 2, 2 * self.config.huber_m)  # coarse to fine
                    continue
                break
        sigma2 = float(np.mean(residuals**2)) if residuals.size > 3 else 0.01
        return pose, sigma2 * np.linalg.inv(H + 1e-9 * np.eye(3))
