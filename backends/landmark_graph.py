"""Planar landmark SLAM as a GTSAM factor graph, solved in batch: the reference for the filters.

Poses are Pose2 (x, y, theta), landmarks Point2; each control is a BetweenFactorPose2 with its own
covariance, each observation a BearingRangeFactor2D. An observation comes as a point (x, y) in the
robot frame with a 2x2 covariance; its bearing-range covariance is J R J^T with J the Jacobian of
(atan2(y, x), hypot(x, y)): for a covariance the landmark log's reader made from a bearing-range
noise (load2D's reading, ``pipeline.sources.landmark_log``) that is that noise again, exactly
GTSAM's factor. Landmarks are keyed by the log's ids (known correspondence).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from backends.bearing import bearing_range_covariance
from pipeline.motion_models import compose_motion
from pipeline.geometry import planar_covariance, planar_from_pose
from pipeline.types import LandmarkFrame

_PRIOR_SIGMA = 1e-6  # the first pose is the origin, as the filters start


@dataclass
class GraphSolution:
    """Optimized poses (F, 3) in frame order, landmarks by log id, and the graph's final error."""

    poses: np.ndarray
    landmarks: dict[int, np.ndarray]
    initial_error: float
    final_error: float
    iterations: int


def solve_landmark_log(frames: Iterable[LandmarkFrame], initial_poses: np.ndarray | None = None,
                       initial_landmarks: dict[int, np.ndarray] | None = None, max_iterations: int = 100) -> GraphSolution:
    """Build the graph of a landmark log and solve it with Levenberg-Marquardt.

    Initial values are ``initial_poses`` (F, 3) and ``initial_landmarks`` when given (a filter's
    estimate: Victoria Park's dead reckoning is too far off for LM to converge from), else dead
    reckoning and each landmark's first sighting.
    """
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, _PRIOR_SIGMA)))
    pose = np.zeros(3)
    count = 0
    for frame in frames:
        i = frame.index
        if i > 0:
            u = planar_from_pose(frame.control.T_delta)
            Q = planar_covariance(frame.control.covariance)
            graph.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), gtsam.Pose2(*u), gtsam.noiseModel.Gaussian.Covariance(Q)))
            pose = compose_motion(pose, u)
        initial.insert(X(i), gtsam.Pose2(*(pose if initial_poses is None else initial_poses[i])))
        for obs in frame.observations:
            bearing, rng, cov = bearing_range_covariance(obs.z, obs.R)
            graph.add(gtsam.BearingRangeFactor2D(X(i), L(obs.landmark_id), gtsam.Rot2(bearing), rng,
                                                 gtsam.noiseModel.Gaussian.Covariance(cov)))
            if not initial.exists(L(obs.landmark_id)):
                if initial_landmarks is not None and obs.landmark_id in initial_landmarks:
                    initial.insert(L(obs.landmark_id), gtsam.Point2(*initial_landmarks[obs.landmark_id]))
                    continue
                c, s = np.cos(pose[2]), np.sin(pose[2])
                initial.insert(L(obs.landmark_id), gtsam.Point2(pose[0] + c * obs.z[0] - s * obs.z[1],
                                                                pose[1] + s * obs.z[0] + c * obs.z[1]))
        count = i + 1
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(i)) for i in range(count))])
    landmarks = {int(gtsam.Symbol(key).index()): np.asarray(result.atPoint2(key))
                 for key in result.keys() if gtsam.Symbol(key).chr() == ord("l")}
    return GraphSolution(poses, landmarks, graph.error(initial), graph.error(result), optimizer.iterations())


def run_folder_values(folder: Path, pose_ids: list[int]) -> gtsam.Values:
    """A run folder's poses (``trajectory.tum``, frame k as the log's pose id ``pose_ids[k]``) and
    landmarks (by the log's ids) as values of ``gtsam.load2D``'s graph of the same log, so GTSAM's
    own reading of the file can score the run."""
    values = gtsam.Values()
    trajectory = np.loadtxt(folder / "trajectory.tum", ndmin=2)  # t x y z qx qy qz qw, planar: yaw from qz, qw
    for pose_id, (_, x, y, _, _, _, qz, qw) in zip(pose_ids, trajectory):
        values.insert(pose_id, gtsam.Pose2(x, y, 2 * np.arctan2(qz, qw)))
    L = gtsam.symbol_shorthand.L
    for lm in json.loads((folder / "landmarks.json").read_text())["landmarks"]:
        if lm["log_id"] is not None and not values.exists(L(lm["log_id"])):
            values.insert(L(lm["log_id"]), gtsam.Point2(lm["x"], lm["y"]))
    return values
