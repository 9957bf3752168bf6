"""An incremental graph grown in iSAM2 and, at its end, iSAM2's estimate polished by batch Levenberg-Marquardt on the
whole graph (iSAM2 relinearizes lazily and stops short of the optimum), with the marginals at it.

``RecordedIsam2`` is the iSAM2 the graph backends grow: gtsam's ISAM2 cannot be pickled, so a run's
checkpoint keeps the updates it was given and rebuilds it by replaying them, which gives the same
Bayes tree (iSAM2 is deterministic in its inputs) and so the same estimates after a resume.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import gtsam
import numpy as np

from pipeline.geometry import planar_from_pose
from pipeline.types import OdometryStep, PoseRecord

X = gtsam.symbol_shorthand.X
_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])  # x, y, z, roll, pitch, yaw -> GTSAM's Pose3 tangent (rotation first)
_PRIOR_SIGMA = 1e-6


def pose_noise(covariance: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian model for a 6x6 covariance in slamkit's order (a floor keeps a zero one solvable)."""
    c = covariance[np.ix_(_TO_GTSAM, _TO_GTSAM)]
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T) + np.eye(6) * 1e-9)


@dataclass(frozen=True)
class BatchSolution:
    """The polished estimate, its marginals, the cost before and after the polish, and its time."""

    estimate: gtsam.Values
    marginals: gtsam.Marginals
    incremental_cost: float
    final_cost: float
    seconds: float


class RecordedIsam2:
    """A gtsam.ISAM2 that keeps every update it was given, so that it pickles by replay."""

    def __init__(self) -> None:
        self._isam = gtsam.ISAM2()
        self._updates: list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values]] = []

    def update(self, factors: gtsam.NonlinearFactorGraph | None = None, values: gtsam.Values | None = None) -> None:
        """One iSAM2 update (without arguments: one more relinearization pass)."""
        factors = gtsam.NonlinearFactorGraph() if factors is None else factors
        values = gtsam.Values() if values is None else values
        self._isam.update(factors, values)
        self._updates.append((factors, values))

    def calculateEstimate(self) -> gtsam.Values:  # noqa: N802 - gtsam's name
        return self._isam.calculateEstimate()

    def calculateEstimatePose2(self, key: int) -> gtsam.Pose2:  # noqa: N802
        return self._isam.calculateEstimatePose2(key)

    def calculateEstimatePose3(self, key: int) -> gtsam.Pose3:  # noqa: N802
        return self._isam.calculateEstimatePose3(key)

    def calculateEstimatePoint3(self, key: int) -> np.ndarray:  # noqa: N802
        return self._isam.calculateEstimatePoint3(key)

    def __getstate__(self) -> dict:
        return {"updates": self._updates}

    def __setstate__(self, state: dict) -> None:
        self.__init__()  # type: ignore[misc]
        for factors, values in state["updates"]:
            self.update(factors, values)


def grow(isam: RecordedIsam2, graph: gtsam.NonlinearFactorGraph, factors: gtsam.NonlinearFactorGraph,
         values: gtsam.Values, extra_iterations: int = 0) -> None:
    """Add factors and values to iSAM2, and the factors to the whole graph the polish solves; after
    a loop closure, ``extra_iterations`` more passes let iSAM2 relinearize the poses it moved."""
    isam.update(factors, values)
    for _ in range(extra_iterations):
        isam.update()
    graph.push_back(factors)


def polish(isam: RecordedIsam2, graph: gtsam.NonlinearFactorGraph, max_iterations: int) -> BatchSolution:
    """Batch Levenberg-Marquardt from iSAM2's current estimate, and the marginals there."""
    estimate = isam.calculateEstimate()
    incremental_cost = float(graph.error(estimate))
    started = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    estimate = gtsam.LevenbergMarquardtOptimizer(graph, estimate, params).optimize()
    seconds = time.perf_counter() - started
    return BatchSolution(estimate, gtsam.Marginals(graph, estimate), incremental_cost, float(graph.error(estimate)), seconds)


class Pose3Graph:
    """A graph of one Pose3 per frame grown in iSAM2 and polished once when asked: what the LiDAR and
    the camera graph share. ``_last`` is iSAM2's estimate of the newest pose."""

    def __init__(self) -> None:
        self.isam = RecordedIsam2()
        self.graph = gtsam.NonlinearFactorGraph()
        self.stamps: list[int] = []
        self.update_seconds: list[float] = []
        self._last = gtsam.Pose3()

    def _next_pose(self, step: OdometryStep, control_scale: float) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The next frame's pose, from the last by the odometry's step (or at the origin, held by a prior,
        for the first), with its factor; the frame's stamp joins ``stamps``."""
        k = len(self.stamps)
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            factors.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, _PRIOR_SIGMA)))
            values.insert(X(0), gtsam.Pose3())
        else:
            delta = gtsam.Pose3(step.T_delta)
            factors.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), delta, pose_noise(step.covariance * control_scale)))
            values.insert(X(k), self._last.compose(delta))
        self.stamps.append(step.stamp_ns)
        return factors, values

    def _update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, newest: int,
                extra_iterations: int = 0) -> None:
        started = time.perf_counter()
        grow(self.isam, self.graph, factors, values, extra_iterations)
        self._last = self.isam.calculateEstimatePose3(X(newest))
        self.update_seconds.append(time.perf_counter() - started)
        self.__dict__.pop("_final", None)

    @cached_property
    def _final(self) -> BatchSolution:
        """The graph's batch solution (until the next frame)."""
        return polish(self.isam, self.graph, 100)

    @property
    def trajectory(self) -> list[PoseRecord]:
        """Every pose of the final estimate; the covariance is the planar part of its marginal, in
        the world frame (x, y, yaw)."""
        solution = self._final
        estimate, marginals = solution.estimate, solution.marginals
        records = []
        for k, stamp in enumerate(self.stamps):
            T = estimate.atPose3(X(k)).matrix()
            body = marginals.marginalCovariance(X(k))  # rotation then translation, in the body frame
            planar = body[np.ix_([3, 4, 2], [3, 4, 2])]
            R = np.eye(3)
            R[:2, :2] = T[:2, :2]
            records.append(PoseRecord(stamp, planar_from_pose(T), R @ planar @ R.T, T))
        return records

    def isam2_seconds(self) -> dict[str, float | None]:
        seconds = np.array(self.update_seconds)
        return {"isam2_ms_per_step_mean": float(1e3 * seconds.mean()) if seconds.size else None,
                "isam2_ms_per_step_max": float(1e3 * seconds.max()) if seconds.size else None}
