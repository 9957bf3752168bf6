"""An incremental graph grown in iSAM2 and, at its end, iSAM2's estimate polished by batch Levenberg-Marquardt on the
whole graph (iSAM2 relinearizes lazily and stops short of the optimum), with the marginals at it.

``RecordedIsam2`` is the iSAM2 the graph backends grow: gtsam's ISAM2 cannot be pickled, so a run's
checkpoint keeps the updates it was given and rebuilds it by replaying them, which gives the same
Bayes tree (iSAM2 is deterministic in its inputs) and so the same estimates after a resume.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np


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
