"""Every marginal from one pass down the Bayes tree, against GTSAM's own per-key Marginals."""

from __future__ import annotations

import gtsam
import numpy as np

from backends.tree_marginals import marginal_covariances
from tests.backends.planar_graphs import planar_landmark_graph


def _assert_as_gtsam(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, dimensions: dict[int, int]) -> None:
    ours = marginal_covariances(graph, values, dimensions)
    theirs = gtsam.Marginals(graph, values)
    assert set(ours) == set(dimensions)
    for key in dimensions:
        np.testing.assert_allclose(ours[key], theirs.marginalCovariance(key), rtol=1e-7, atol=1e-12)


def test_every_marginal_is_gtsams() -> None:
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    dimensions = planar_landmark_graph(np.random.default_rng(0), 0, 40, 30, graph, values)
    _assert_as_gtsam(graph, values, dimensions)


def test_a_graph_of_two_unconnected_parts_has_a_tree_of_two_roots() -> None:
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    rng = np.random.default_rng(1)
    dimensions = planar_landmark_graph(rng, 0, 12, 6, graph, values) | planar_landmark_graph(rng, 1000, 9, 4, graph, values)
    _assert_as_gtsam(graph, values, dimensions)
