"""An incremental graph grown in iSAM2 and, at its end, iSAM2's estimate polished by batch Levenberg-Marquardt on the
whole graph (iSAM2 relinearizes lazily and stops short of the optimum), with the marginals at it."""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam


@dataclass(frozen=True)
class BatchSolution:
    """The polished estimate, its marginals, the cost before and after the polish, and its time."""

    estimate: gtsam.Values
    marginals: gtsam.Marginals
    incremental_cost: float
    final_cost: float
    seconds: float


def grow(isam: gtsam.ISAM2, graph: gtsam.NonlinearFactorGraph, factors: gtsam.NonlinearFactorGraph,
         values: gtsam.Values, extra_iterations: int = 0) -> None:
    """Add factors and values to iSAM2, and the factors to the whole graph the polish solves; after
    a loop closure, ``extra_iterations`` more passes let iSAM2 relinearize the poses it moved."""
    isam.update(factors, values)
    for _ in range(extra_iterations):
        isam.update()
    graph.push_back(factors)


def polish(isam: gtsam.ISAM2, graph: gtsam.NonlinearFactorGraph, max_iterations: int) -> BatchSolution:
    """Batch Levenberg-Marquardt from iSAM2's current estimate, and the marginals there."""
    estimate = isam.calculateEstimate()
    incremental_cost = float(graph.error(estimate))
    started = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    estimate = gtsam.LevenbergMarquardtOptimizer(graph, estimate, params).optimize()
    seconds = time.perf_counter() - started
    return BatchSolution(estimate, gtsam.Marginals(graph, estimate), incremental_cost, float(graph.error(estimate)), seconds)
