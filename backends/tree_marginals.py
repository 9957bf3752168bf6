"""Every variable's marginal covariance from one elimination: a pass down GTSAM's Bayes tree.

GTSAM's ``Marginals.marginalCovariance`` answers one key at a time: each call forms the joint of
the key's clique and its separator and eliminates it again, so asking it for every key costs the
number of keys times a dense solve of the largest cliques (31 s for the 1,044 frames of a
10,000-landmark submap join, and some 3 s a key at 50,000). One top-down pass computes each
clique's joint covariance from its conditional and its parent's, the recursion of Kaess and
Dellaert's covariance recovery (2009), at about the cost of the elimination itself; GTSAM does not
expose that pass, hence it is written here. It pays where cliques are large (a submap's factor
joins all its landmarks); on a pose graph of small cliques its Python loop loses to GTSAM's per-key
answers (Intel's 1,728 poses: 0.79 against 0.11 s), so the pose-graph backends keep those.

A clique's conditional is ``R x_F + S x_S = d`` (unit noise after whitening), so with
``X = R^-1 S``: ``Sigma_FS = -X Sigma_SS`` and ``Sigma_FF = R^-1 R^-T - Sigma_FS X^T``, where the
separator's ``Sigma_SS`` is part of the parent clique's joint (the running intersection property).
"""

from __future__ import annotations

from collections.abc import Mapping

import gtsam
import numpy as np
from scipy.linalg import solve_triangular


def marginal_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                         dimensions: Mapping[int, int]) -> dict[int, np.ndarray]:
    """The marginal covariance of every key of ``values``, in GTSAM's tangent spaces, as
    ``gtsam.Marginals`` would give it, with ``graph`` linearized there; ``dimensions`` gives each
    key's tangent dimension (every key's: a clique is reached through its parents)."""
    linear = graph.linearize(values)
    tree = linear.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(linear))
    cliques, children = _cliques(tree, dimensions)
    marginals: dict[int, np.ndarray] = {}
    joints: dict[int, tuple[np.ndarray, dict[int, int]]] = {}  # a clique's joint, kept until its children are done
    waiting: dict[int, int] = {}
    stack = list(children.get(None, []))
    while stack:
        first = stack.pop()
        keys, n_frontal, R, S, parent = cliques[first]
        R_inverse = solve_triangular(R, np.eye(len(R)))
        if parent is None:
            joint = R_inverse @ R_inverse.T
        else:
            parent_joint, parent_offsets = joints[parent]
            rows = np.concatenate([parent_offsets[k] + np.arange(dimensions[k]) for k in keys[n_frontal:]])
            separator = parent_joint[np.ix_(rows, rows)]
            X = R_inverse @ S
            cross = -X @ separator
            joint = np.block([[R_inverse @ R_inverse.T - cross @ X.T, cross], [cross.T, separator]])
            waiting[parent] -= 1
            if not waiting[parent]:
                del joints[parent]
        offsets = dict(zip(keys, np.cumsum([0] + [dimensions[k] for k in keys[:-1]]).tolist()))
        for key in keys[:n_frontal]:
            block = slice(offsets[key], offsets[key] + dimensions[key])
            marginals[key] = joint[block, block].copy()
        if first in children:
            joints[first], waiting[first] = (joint, offsets), len(children[first])
            stack.extend(children[first])
    return marginals


def _cliques(tree: gtsam.GaussianBayesTree, dimensions: Mapping[int, int]) -> tuple[dict, dict]:
    """Each clique by its first frontal key: (keys, frontal count, R, S, parent's first frontal key
    or None), whitened; and each clique's children (the roots under None)."""
    cliques: dict[int, tuple] = {}
    for key in dimensions:
        clique = tree[key]
        conditional = clique.conditional()
        first = conditional.firstFrontalKey()
        if first in cliques:
            continue
        keys, R, S = list(conditional.keys()), conditional.R(), conditional.S()
        model = conditional.get_model()
        if model is not None:  # a conditional with its own sigmas: whiten its rows
            R, S = R / model.sigmas()[:, None], S / model.sigmas()[:, None]
        n_frontal, rows = 0, 0
        while rows < len(R):
            rows += dimensions[keys[n_frontal]]
            n_frontal += 1
        parent = None if clique.isRoot() else clique.parent().conditional().firstFrontalKey()
        cliques[first] = (keys, n_frontal, R, S, parent)
    children: dict[int | None, list[int]] = {}
    for first, (*_, parent) in cliques.items():
        children.setdefault(parent, []).append(first)
    return cliques, children
