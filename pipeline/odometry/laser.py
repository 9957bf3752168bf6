"""2D laser odometry: point-to-line ICP of each scan against a local map of recent keyframes.

Written here because no maintained Python library matches planar scans: Open3D's ICP is 3D and
degenerate on points that all lie in a plane, and the classic 2D matchers (CSM, Karto) ship no
Python packages. Each scan is predicted with wheel odometry (or constant velocity), deskewed to its
first beam with that prediction when the scan gives its beams' time increment, registered by
Gauss-Newton on (x, y, theta) with a Huber kernel, with correspondences from a KD-tree over the
map and line normals from each map point's neighbours.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import BadDataError
from pipeline.geometry import planar_between, planar_from_pose, planar_pose, planar_transform, wrap_angle
from pipeline.motion_models import compose_motion
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.types import LaserScan, OdometryStep, SensorFrame

_PLANAR_LOCKED_VARIANCE = 1e-8  # z, roll, pitch of planar odometry: known, not estimated
_MIN_MATCHED_POINTS = 10  # a scan with fewer valid returns is not matched
_UNMATCHED_SIGMA = (0.1, 0.1, 0.05)  # x, y (m), theta (rad): an unmatched scan's step, from the prediction alone
log = logging.getLogger(__name__)


class LineMap:
    """Points in one frame, thinned to a grid, with the line normal and planarity at each (from its
    neighbours): what ``match_to_lines`` registers a scan against. ``keyframes`` bounds how many
    added clouds it keeps (the oldest drop out)."""

    def __init__(self, resolution: float, keyframes: int | None = None) -> None:
        self._clouds: deque[np.ndarray] = deque(maxlen=keyframes)
        self._resolution = resolution
        self.points = np.zeros((0, 2))
        self.normals = np.zeros((0, 2))
        self.planarity = np.zeros(0)
        self.tree: cKDTree | None = None

    def add(self, points: np.ndarray) -> None:
        self._clouds.append(points)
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


@dataclass(frozen=True)
class LineMatch:
    """A registration's pose, its 3x3 covariance (sigma^2 H^-1 of the point-to-line residuals), the
    share of the scan's points that found a line within the Huber width, and their RMS residual."""

    pose: np.ndarray
    covariance: np.ndarray
    inlier_share: float
    rms_m: float


def match_to_lines(points: np.ndarray, line_map: LineMap, guess: np.ndarray, config: LaserMatcherConfig) -> LineMatch:
    """Gauss-Newton point-to-line ICP of ``points`` (N, 2) against ``line_map`` from the planar
    pose ``guess``, coarse to fine in the correspondence distance, with a Huber kernel."""
    pose = guess.copy()
    tree, normals, targets = line_map.tree, line_map.normals, line_map.points
    assert tree is not None  # registering needs a map: the first scan makes one
    distance = config.max_correspondence_m
    H = np.eye(3)
    residuals = np.zeros(1)
    for iteration in range(config.max_iterations):
        moved = planar_transform(pose, points)
        found, index = tree.query(moved, distance_upper_bound=distance)
        valid = np.isfinite(found) & (line_map.planarity[np.minimum(index, len(targets) - 1)] < 0.1)
        if np.count_nonzero(valid) < 10:
            break
        n, q, p, m = normals[index[valid]], targets[index[valid]], points[valid], moved[valid]
        residuals = np.einsum("ij,ij->i", n, m - q)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d_theta = np.column_stack((-s * p[:, 0] - c * p[:, 1], c * p[:, 0] - s * p[:, 1]))
        J = np.column_stack((n, np.einsum("ij,ij->i", n, d_theta)))
        weights = np.minimum(1.0, config.huber_m / np.maximum(np.abs(residuals), 1e-12))
        H = J.T @ (J * weights[:, None])
        step = -np.linalg.solve(H + 1e-9 * np.eye(3), J.T @ (weights * residuals))
        pose = np.array([pose[0] + step[0], pose[1] + step[1], float(wrap_angle(pose[2] + step[2]))])
        if np.abs(step[:2]).max() < 1e-4 and abs(step[2]) < 1e-5:
            if distance > 2 * config.huber_m and iteration < config.max_iterations - 1:
                distance = max(distance / 2, 2 * config.huber_m)  # coarse to fine
                continue
            break
    sigma2 = float(np.mean(residuals**2)) if residuals.size > 3 else 0.01
    inliers = np.abs(residuals) <= config.huber_m
    return LineMatch(pose, sigma2 * np.linalg.inv(H + 1e-9 * np.eye(3)), float(inliers.sum()) / max(len(points), 1),
                     float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else float("inf"))


class LaserOdometry:
    """Odometry of one planar scanner: ``step(frame)`` registers the scan and returns an OdometryStep."""

    def __init__(self, config: LaserMatcherConfig) -> None:
        self.config = config
        self._map = LineMap(config.map_resolution_m, config.map_keyframes)
        self._pose = np.zeros(3)
        self._last_keyframe: np.ndarray | None = None
        self._last_odometry: np.ndarray | None = None
        self._last_delta = np.zeros(3)
        self._last_stamp: int | None = None
        self._index = 0
        self.unmatched_scans = 0
        self.implausible_wheel_steps = 0
        self.last_points_base: np.ndarray | None = None  # the last scan, deskewed, in its base frame (for the maps)
        self.sensor_origin_base = np.zeros(3)
        self.last_keyframe = None  # keyframes with visual observations are a camera's

    def deskewed_points_base(self) -> np.ndarray | None:
        """The last scan's valid returns, deskewed, in its base frame (z = 0), in beam order."""
        return self.last_points_base

    def metrics(self) -> dict:
        """How many scans had too few returns to match, and how many wheel steps were implausible."""
        return {"unmatched_scans": self.unmatched_scans, "implausible_wheel_steps": self.implausible_wheel_steps}

    def _prediction(self, frame: SensorFrame) -> tuple[np.ndarray, str]:
        """The step since the last scan: the wheels', unless they jumped farther than any robot
        moves between two scans (a corrupt pose: counted), else the last step again."""
        if frame.wheel_odometry:
            odometry = planar_from_pose(frame.wheel_odometry[-1].T_odom_base)
            previous, self._last_odometry = self._last_odometry, odometry
            if previous is not None:
                delta = planar_between(previous, odometry)
                if np.hypot(delta[0], delta[1]) <= self.config.max_prediction_m:
                    return delta, "wheel_odometry"
                self.implausible_wheel_steps += 1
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
        if self._index == 0:  # the odometry frame's origin: known exactly
            pose, covariance = np.zeros(3), np.zeros((3, 3))
        elif len(points) < _MIN_MATCHED_POINTS or self._map.tree is None:
            # nothing to match, or nothing to match against yet (every earlier scan had too few returns): the
            # prediction, with a wide covariance
            pose, covariance = compose_motion(previous, delta), np.diag(_UNMATCHED_SIGMA) ** 2
            self.unmatched_scans += 1
            if self.unmatched_scans == 1:
                log.warning("frame %d: %d valid returns (of %d beams), and a map needs a scan of %d first: its pose is "
                            "the %s prediction (counted in metrics.json as odometry.unmatched_scans)", frame.index,
                            len(points), len(scan.ranges), _MIN_MATCHED_POINTS, guess)
        else:
            match = match_to_lines(points, self._map, compose_motion(previous, delta), self.config)
            pose, covariance = match.pose, match.covariance * self.config.covariance_scale
        self._last_delta = planar_between(previous, pose)
        self._pose = pose
        moved = self._last_keyframe is None or (
            np.hypot(*planar_between(self._last_keyframe, pose)[:2]) > self.config.keyframe_distance_m
            or abs(wrap_angle(pose[2] - self._last_keyframe[2])) > np.deg2rad(self.config.keyframe_angle_deg))
        if moved and len(points) >= _MIN_MATCHED_POINTS:
            self._map.add(planar_transform(pose, points))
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
