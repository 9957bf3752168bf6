"""Data association for unknown correspondence: which landmark (if any) each observation is.

Maximum likelihood (Probabilistic Robotics, table 10.2): each observation goes to the landmark of
highest likelihood, that is of lowest D^2 + ln det S, among those inside the chi-square gate on
the squared Mahalanobis distance D^2; one landmark takes at most one observation of a frame.
An observation farther than the new-landmark threshold alpha from every landmark starts a new one;
between the gate and alpha it is ambiguous and discarded, so a near miss never creates a duplicate.
Joint compatibility branch and bound (Neira and Tardos, 2001) is the option for cluttered scenes:
it takes the largest set of pairings that are jointly compatible, not just one by one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.chi_square import chi2_quantile

NEW = -1  # the observation starts a new landmark
DISCARD = -2  # ambiguous: neither a known landmark nor clearly a new one
_LOG_2PI = float(np.log(2 * np.pi))
_JCBB_MAX_NODES = 20_000  # a frame with more branches than this keeps the best hypothesis found so far


def chi2_threshold(probability: float, dof: int) -> float:
    """The chi-square quantile: D^2 below it with the given probability when the pairing is right."""
    return chi2_quantile(probability, dof)


def unpaired_decision(d2_row: np.ndarray, new_threshold: float) -> int:
    """NEW when the observation is beyond alpha from every landmark, else DISCARD."""
    return NEW if d2_row.size == 0 or float(d2_row.min()) > new_threshold else DISCARD


def log_ratio_to_new(d2: float, log_det: float, log_new_area: float) -> float:
    """A pairing's log-likelihood, D^2 and ln det S of its Gaussian innovation (dof 2), against the
    observation being a new landmark uniform over an area of ``exp(log_new_area)``: what a noise
    bank's filters are compared by (``backends.noise_bank``)."""
    return log_new_area - 0.5 * (d2 + log_det) - _LOG_2PI


def maximum_likelihood(d2: np.ndarray, log_det: np.ndarray, gate: float, new_threshold: float) -> list[int]:
    """One landmark index, NEW or DISCARD per observation, from D^2 and ln det S, both (M, N).

    Pairings are taken best likelihood first, each observation and each landmark at most once.
    """
    M = d2.shape[0]
    result = [DISCARD] * M
    if d2.size:
        cost = np.where(d2 < gate, d2 + log_det, np.inf)
        taken_obs, taken_lm = set(), set()
        for flat in np.argsort(cost, axis=None):
            i, j = divmod(int(flat), d2.shape[1])
            if not np.isfinite(cost[i, j]):
                break
            if i in taken_obs or j in taken_lm:
                continue
            result[i] = j
            taken_obs.add(i)
            taken_lm.add(j)
            if len(taken_obs) == M:  # every observation paired: the rest of the order changes nothing
                break
    for i in range(M):
        if result[i] == DISCARD:
            result[i] = unpaired_decision(d2[i], new_threshold)
    return result


def joint_compatibility(d2: np.ndarray, gate: float, new_threshold: float, joint_probability: float,
                        joint_d2: Callable[[list[tuple[int, int]]], float], dof: int = 2) -> list[int]:
    """JCBB: the hypothesis with the most jointly compatible pairings (then the lowest joint D^2).

    ``joint_d2(pairs)`` returns the joint squared Mahalanobis distance of a list of
    (observation, landmark) pairings; a hypothesis is kept while it is below the chi-square quantile
    of ``joint_probability`` with ``dof`` times its number of pairings.
    """
    M = d2.shape[0]
    candidates = [list(np.flatnonzero(d2[i] < gate)[np.argsort(d2[i][d2[i] < gate])]) for i in range(M)]
    best: dict = {"pairs": [], "d2": np.inf}
    nodes = 0

    def search(i: int, pairs: list[tuple[int, int]], used: set[int], current: float) -> None:
        nonlocal nodes
        nodes += 1
        if i == M:
            if len(pairs) > len(best["pairs"]) or (len(pairs) == len(best["pairs"]) and current < best["d2"]):
                best["pairs"], best["d2"] = list(pairs), current
            return
        if nodes > _JCBB_MAX_NODES:
            return
        for j in candidates[i]:
            if j in used:
                continue
            trial = pairs + [(i, int(j))]
            value = joint_d2(trial)
            if value < chi2_threshold(joint_probability, dof * len(trial)):
                search(i + 1, trial, used | {int(j)}, value)
        if len(pairs) + (M - i - 1) >= len(best["pairs"]):  # leaving i unpaired can still win
            search(i + 1, pairs, used, current)

    search(0, [], set(), 0.0)
    result = [unpaired_decision(d2[i], new_threshold) for i in range(M)]
    for i, j in best["pairs"]:
        result[i] = j
    return result
