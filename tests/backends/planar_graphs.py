"""A planar landmark graph for the tests of the GTSAM helpers: a loop of poses and landmarks seen from several."""

from __future__ import annotations

import gtsam
import numpy as np

X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L


def planar_landmark_graph(rng: np.random.Generator, first_pose: int, poses: int, landmarks: int,
                    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> dict[int, int]:
    """A planar path with a loop and landmarks seen from several poses, noisy initial values;
    returns each key's dimension."""
    graph.add(gtsam.PriorFactorPose2(X(first_pose), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.1, 0.05])))
    step = gtsam.noiseModel.Diagonal.Sigmas([0.2, 0.1, 0.03])
    truth = [gtsam.Pose2(10 * np.cos(a), 10 * np.sin(a), a + np.pi / 2) for a in np.linspace(0, 2 * np.pi, poses)]
    for k in range(poses - 1):
        graph.add(gtsam.BetweenFactorPose2(X(first_pose + k), X(first_pose + k + 1), truth[k].between(truth[k + 1]), step))
    graph.add(gtsam.BetweenFactorPose2(X(first_pose), X(first_pose + poses - 1), truth[0].between(truth[-1]), step))
    points = rng.uniform(-14, 14, size=(landmarks, 2))
    sighting = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.3])
    for j, point in enumerate(points):
        for k in rng.choice(poses, size=3, replace=False):
            graph.add(gtsam.BearingRangeFactor2D(X(first_pose + k), L(first_pose + j), truth[k].bearing(point),
                                                 truth[k].range(point), sighting))
    for k, pose in enumerate(truth):
        values.insert(X(first_pose + k), pose.retract(rng.normal(scale=0.05, size=3)))
    for j, point in enumerate(points):
        values.insert(L(first_pose + j), point + rng.normal(scale=0.1, size=2))
    return {X(first_pose + k): 3 for k in range(poses)} | {L(first_pose + j): 2 for j in range(landmarks)}
