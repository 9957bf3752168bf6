"""Which landmarks of a closed submap are landmarks already in the global map (ids hidden).

Two tests, because the two kinds of overlap are known to different precision:

- against the submap just before it: that submap's end pose is this one's frame, and its joint
  covariance holds the end pose and its landmarks together, so each pair's innovation and its
  exact covariance are known and individual Mahalanobis gating is sound;
- against older parts of the map (a loop): the frame's global estimate has drifted by an unknown
  rigid motion, so pairs are found near where the drift allows, and only a set of at least
  ``min_matches`` pairs that one rigid motion explains within the landmarks' own covariances is
  taken (RANSAC over two-pair hypotheses): one tree near another is no evidence, a constellation is.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from backends.association import chi2_threshold
from backends.submap_join import ClosedSubmap

Pairs = list[tuple[int, int]]  # (landmark of the new submap, global id)


def match_previous(new: ClosedSubmap, previous: ClosedSubmap, gate: float) -> Pairs:
    """Pairs of the new submap's landmarks with the previous submap's, within ``gate`` (chi-square,
    2 dof) of each other in the new submap's frame, one to one, the closest first; a landmark with
    a second one inside its gate is left unmatched (a copy in the map costs less than a wrong pair)."""
    if len(new.mean) == 3 or not previous.landmarks:
        return []
    e = previous.end
    c, s = np.cos(e[2]), np.sin(e[2])
    Rt = np.array([[c, s], [-s, c]])
    predicted = (previous.local_points() - e[:2]) @ Rt.T  # the previous landmarks in the new frame
    points, covariances = new.local_points(), new.local_covariances()
    d2 = np.empty((len(points), len(predicted)))
    P = previous.covariance
    for a, p in enumerate(predicted):
        rows = [0, 1, 2, 3 + 2 * a, 4 + 2 * a]
        J = np.zeros((2, 5))
        J[:, :2], J[:, 2], J[:, 3:] = -Rt, (p[1], -p[0]), Rt
        S = J @ P[np.ix_(rows, rows)] @ J.T + covariances  # (M, 2, 2)
        nu = points - p
        d2[:, a] = np.einsum("mi,mij,mj->m", nu, np.linalg.inv(S), nu)
    inside = d2 <= gate
    d2[(inside.sum(axis=1) > 1)[:, None] | (inside.sum(axis=0) > 1)[None, :]] = np.inf  # ambiguous: left unmatched
    return [(i, previous.landmarks[a]) for i, a in _one_to_one(d2, gate)]


def match_older(points: np.ndarray, joint_covariance: np.ndarray, radius: np.ndarray, landmarks: np.ndarray,
                landmark_covariances: np.ndarray, candidates: np.ndarray, drift: tuple[np.ndarray, np.ndarray],
                gates: tuple[float, float, float], min_matches: int, rng: np.random.Generator, hypotheses: int = 300) -> Pairs:
    """Pairs of new landmarks at global ``points`` (M, 2) (their joint covariance (2M, 2M) in the
    world's axes, without the frame's drift; each searched within ``radius`` (M,)) with the global
    ``landmarks`` whose ids are ``candidates``, explained by one rigid motion; empty unless at least ``min_matches`` agree and
    the set passes the joint compatibility test.

    ``drift`` is the frame's (pose, covariance): a motion that moves the frame further than its
    covariance allows (beyond ``gates[1]``, chi-square 3 dof) is no hypothesis. ``gates[0]`` is a
    pair's chi-square gate (2 dof) once moved; ``gates[2]`` the joint test's probability."""
    if len(points) < min_matches or len(candidates) < min_matches:
        return []
    M = len(points)
    covariances = np.einsum("iaib->iab", joint_covariance.reshape(M, 2, M, 2))  # each point's own 2x2
    tree = cKDTree(landmarks[candidates])
    pairs = np.array([(i, candidates[j]) for i, near in enumerate(tree.query_ball_point(points, radius))
                      for j in near], dtype=int).reshape(-1, 2)
    if len(np.unique(pairs[:, 0])) < min_matches:
        return []
    gate, drift_gate, _ = gates
    best: Pairs = []
    for first, second in _hypothesis_pairs(pairs, points, landmarks, rng, hypotheses):
        motion = rigid_motion(points[pairs[[first, second], 0]], landmarks[pairs[[first, second], 1]])
        if _frame_moved(motion, *drift) > drift_gate:
            continue
        chosen = _inliers(pairs, points, covariances, landmarks, landmark_covariances, motion, gate)
        if len(chosen) > len(best):
            best = chosen
    if len(best) < min_matches:
        return []
    # Refit to every inlier, and keep what that motion still explains (within the drift, too).
    new, old = np.array(best).T
    motion = rigid_motion(points[new], landmarks[old])
    if _frame_moved(motion, *drift) > drift_gate:
        return []
    best = _inliers(pairs, points, covariances, landmarks, landmark_covariances, motion, gate)
    return _jointly_compatible(best, points, joint_covariance, landmarks, landmark_covariances, drift, gates[2],
                               min_matches)


def _jointly_compatible(pairs: Pairs, points: np.ndarray, joint_covariance: np.ndarray, landmarks: np.ndarray,
                        landmark_covariances: np.ndarray, drift: tuple[np.ndarray, np.ndarray], probability: float,
                        min_matches: int) -> Pairs:
    """The pairs whose offsets together are what the frame's drift and the landmarks' covariances
    explain (the joint compatibility test: one drift moves every point at once, and the new
    submap's landmarks err together); while they are not, the pair that fits worst is dropped."""
    pairs = list(pairs)
    pose, covariance = drift
    while len(pairs) >= min_matches:
        new, old = np.array(pairs).T
        nu = (landmarks[old] - points[new]).ravel()
        J = np.zeros((2 * len(pairs), 3))
        J[0::2, 0], J[1::2, 1] = 1.0, 1.0
        J[0::2, 2], J[1::2, 2] = -(points[new, 1] - pose[1]), points[new, 0] - pose[0]
        rows = (2 * new[:, None] + np.arange(2)).ravel()
        S = J @ covariance @ J.T + joint_covariance[np.ix_(rows, rows)]
        for row, a in enumerate(old):
            S[2 * row:2 * row + 2, 2 * row:2 * row + 2] += landmark_covariances[a]
        weighted = np.linalg.solve(S, nu)
        if float(nu @ weighted) <= chi2_threshold(probability, len(nu)):
            return pairs
        pairs.pop(int(np.argmax((nu * weighted).reshape(-1, 2).sum(axis=1))))
    return []


def _frame_moved(motion: tuple[np.ndarray, np.ndarray], pose: np.ndarray, covariance: np.ndarray) -> float:
    """The squared Mahalanobis distance the world motion ``motion`` moves the frame at ``pose`` by,
    under the frame's drift ``covariance``."""
    R, t = motion
    moved = np.append(R @ pose[:2] + t - pose[:2], np.arctan2(R[1, 0], R[0, 0]))
    return float(moved @ np.linalg.solve(covariance + 1e-9 * np.eye(3), moved))


def _hypothesis_pairs(pairs: np.ndarray, points: np.ndarray, landmarks: np.ndarray, rng: np.random.Generator,
                      count: int) -> list[tuple[int, int]]:
    """Up to ``count`` two-pair hypotheses whose two distances agree (a rigid motion keeps them)."""
    n = len(pairs)
    if n * (n - 1) // 2 <= count:
        first, second = np.triu_indices(n, 1)
    else:
        first, second = rng.integers(0, n, count), rng.integers(0, n, count)
    a, b = pairs[first], pairs[second]
    distinct = (a[:, 0] != b[:, 0]) & (a[:, 1] != b[:, 1])
    local = np.linalg.norm(points[a[:, 0]] - points[b[:, 0]], axis=1)
    mapped = np.linalg.norm(landmarks[a[:, 1]] - landmarks[b[:, 1]], axis=1)
    agree = distinct & (np.abs(local - mapped) < 0.1 * np.maximum(local, 1.0)) & (local > 1.0)
    return list(zip(first[agree].tolist(), second[agree].tolist()))


def rigid_motion(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with R source + t closest to target (least squares, Kabsch in 2D)."""
    sc, tc = source.mean(axis=0), target.mean(axis=0)
    H = (source - sc).T @ (target - tc)
    angle = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return R, tc - R @ sc


def _inliers(pairs: np.ndarray, points: np.ndarray, covariances: np.ndarray, landmarks: np.ndarray,
             landmark_covariances: np.ndarray, motion: tuple[np.ndarray, np.ndarray], gate: float) -> Pairs:
    """The pairs that the motion brings within ``gate`` of each other, one to one."""
    R, t = motion
    moved = points[pairs[:, 0]] @ R.T + t
    S = np.einsum("ij,mjk,lk->mil", R, covariances[pairs[:, 0]], R) + landmark_covariances[pairs[:, 1]]
    nu = moved - landmarks[pairs[:, 1]]
    d2 = np.einsum("mi,mij,mj->m", nu, np.linalg.inv(S), nu)
    return _greedy(d2, pairs[:, 0], pairs[:, 1], gate)


def _one_to_one(d2: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """Row-column pairs of the matrix ``d2`` within ``gate``, each row and column used once."""
    rows, columns = np.indices(d2.shape)
    return _greedy(d2.ravel(), rows.ravel(), columns.ravel(), gate)


def _greedy(d2: np.ndarray, rows: np.ndarray, columns: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """The (row, column) pairs within ``gate``, smallest distance first, each row and column once."""
    chosen: list[tuple[int, int]] = []
    used_rows: set[int] = set()
    used_columns: set[int] = set()
    for m in np.argsort(d2):
        if d2[m] > gate:
            break
        i, j = int(rows[m]), int(columns[m])
        if i not in used_rows and j not in used_columns:
            chosen.append((i, j))
            used_rows.add(i)
            used_columns.add(j)
    return chosen
