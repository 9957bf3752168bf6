"""Association decisions on crafted distances: maximum likelihood, the new-landmark threshold, JCBB."""

from __future__ import annotations

import numpy as np

from backends.association import DISCARD, NEW, chi2_threshold, joint_compatibility, maximum_likelihood

GATE, ALPHA = chi2_threshold(0.99, 2), chi2_threshold(0.9999, 2)


def test_maximum_likelihood_pairs_each_landmark_once_and_decides_the_rest() -> None:
    d2 = np.array([[0.5, 30.0], [1.0, 40.0], [60.0, 50.0], [12.0, 40.0]])
    log_det = np.zeros_like(d2)
    # obs 0 takes landmark 0 (the better likelihood); obs 1 then has no free landmark in its gate and
    # is ambiguous; obs 2 is beyond alpha of all: new; obs 3 is between the gate and alpha: ambiguous.
    assert maximum_likelihood(d2, log_det, GATE, ALPHA) == [0, DISCARD, NEW, DISCARD]


def test_maximum_likelihood_weighs_the_innovation_covariance() -> None:
    d2 = np.array([[2.0, 2.5]])
    log_det = np.array([[3.0, 0.0]])  # landmark 0 is much more uncertain: less likely at the same distance
    assert maximum_likelihood(d2, log_det, GATE, ALPHA) == [1]


def test_joint_compatibility_rejects_pairings_that_are_only_individually_compatible() -> None:
    """Both observations individually nearest to their own landmark, but together they say the pose
    moved two ways at once; the swapped pairing is jointly consistent. Nearest neighbour takes the
    first, JCBB the second."""
    d2 = np.array([[1.0, 2.0], [2.0, 1.0]])

    def joint_d2(pairs: list[tuple[int, int]]) -> float:
        total = sum(d2[i, j] for i, j in pairs)
        return total + (50.0 if set(pairs) == {(0, 0), (1, 1)} else 0.0)

    assert maximum_likelihood(d2, np.zeros_like(d2), GATE, ALPHA) == [0, 1]
    assert joint_compatibility(d2, GATE, ALPHA, 0.99, joint_d2) == [1, 0]


def test_joint_compatibility_leaves_an_outlier_unpaired() -> None:
    d2 = np.array([[1.0, 40.0], [5.0, 8.0]])

    def joint_d2(pairs: list[tuple[int, int]]) -> float:
        return sum(d2[i, j] for i, j in pairs) + (30.0 if len(pairs) == 2 else 0.0)

    result = joint_compatibility(d2, GATE, ALPHA, 0.99, joint_d2)
    assert result[0] == 0 and result[1] == DISCARD
