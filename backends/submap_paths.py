"""The path inside one submap solved again once the joined map is known.

A submap's local filter starts with no landmarks, so its first poses are dead reckoning from the
submap's frame until it has mapped some: a filter does not go back to them. Once the submaps are
joined, each submap's path is the small batch problem of its own steps and sightings with the
frame it starts from and the landmarks it saw held at the joined estimate (GTSAM's Levenberg-
Marquardt over the submap's poses only): its cost is the submap's, not the map's, and it smooths
the path as the graph backend would, without solving the whole graph.
"""

from __future__ import annotations

import gtsam
import numpy as np

from backends.bearing import bearing_range_covariance
from pipeline.types import LandmarkObservation

_FIXED_SIGMA = 1e-6  # the start frame and the landmarks are held where the joined map put them
_MAX_ITERATIONS = 10
X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L


def recover_path(start: np.ndarray, steps: list[tuple[np.ndarray, np.ndarray]],
                 sightings: list[list[tuple[int, LandmarkObservation]]], landmarks: np.ndarray,
                 initial: np.ndarray) -> np.ndarray:
    """World poses (n, 3) of a submap's n frames: ``steps`` (each step's (x, y, theta) and its
    covariance) from ``start``, and each frame's ``sightings`` (global landmark id, observation) of
    ``landmarks`` (world points by id, held fixed); ``initial`` (n, 3) is the filter's path."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    fixed_pose = gtsam.noiseModel.Isotropic.Sigma(3, _FIXED_SIGMA)
    fixed_point = gtsam.noiseModel.Isotropic.Sigma(2, _FIXED_SIGMA)
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*start), fixed_pose))
    values.insert(X(0), gtsam.Pose2(*start))
    for i, ((u, Q), seen, pose) in enumerate(zip(steps, sightings, initial), start=1):
        graph.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), gtsam.Pose2(*u), gtsam.noiseModel.Gaussian.Covariance(Q)))
        values.insert(X(i), gtsam.Pose2(*pose))
        for g, obs in seen:
            if not values.exists(L(g)):
                graph.add(gtsam.PriorFactorPoint2(L(g), gtsam.Point2(*landmarks[g]), fixed_point))
                values.insert(L(g), gtsam.Point2(*landmarks[g]))
            bearing, rng, cov = bearing_range_covariance(obs.z, obs.R)
            graph.add(gtsam.BearingRangeFactor2D(X(i), L(g), gtsam.Rot2(bearing), rng,
                                                 gtsam.noiseModel.Gaussian.Covariance(cov)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(_MAX_ITERATIONS)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(i)) for i in range(1, len(steps) + 1))])
