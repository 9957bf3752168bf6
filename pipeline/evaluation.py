"""Trajectory accuracy against a reference: timestamp association and aligned ATE.

A first, small evaluation for odometry checks; the full one (evo's APE/RPE, Sim(3), the KITTI
metric) belongs to ``slamkit eval``.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import BadDataError


def associate(stamps: np.ndarray, reference_stamps: np.ndarray, max_difference_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into stamps, into reference_stamps) of the nearest pairs within ``max_difference_ns``.

    ``stamps`` must be sorted.
    """
    right = np.clip(np.searchsorted(stamps, reference_stamps), 1, max(len(stamps) - 1, 1))
    left = right - 1
    nearest = np.where(np.abs(stamps[left] - reference_stamps) <= np.abs(stamps[right] - reference_stamps), left, right)
    close = np.abs(stamps[nearest] - reference_stamps) <= max_difference_ns
    return nearest[close], np.flatnonzero(close)


def aligned_ate_rmse(positions: np.ndarray, reference: np.ndarray) -> float:
    """RMSE of positions after the rigid alignment (rotation and translation, no scale) that fits
    them best to the reference (Umeyama); works for 2D or 3D positions."""
    if len(positions) < 2 or positions.shape != reference.shape:
        raise BadDataError(f"ATE needs two matched trajectories of equal shape, got {positions.shape} and {reference.shape}")
    mean_p, mean_r = positions.mean(axis=0), reference.mean(axis=0)
    U, _, Vt = np.linalg.svd((reference - mean_r).T @ (positions - mean_p))
    D = np.eye(positions.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    aligned = (positions - mean_p) @ R.T + mean_r
    return float(np.sqrt(np.mean(np.sum((aligned - reference) ** 2, axis=1))))


KITTI_SEGMENTS_M = (100, 200, 300, 400, 500, 600, 700, 800)


def kitti_drift(poses: np.ndarray, reference: np.ndarray, step: int = 10,
                lengths: tuple[int, ...] = KITTI_SEGMENTS_M) -> tuple[float, float, int]:
    """The KITTI odometry devkit's metric: translation error in percent and rotation error in
    degrees per metre, averaged over every segment of the given lengths (starting every ``step``
    frames) that the reference trajectory covers; and how many segments there were.

    ``poses`` and ``reference`` are matched (N, 4, 4) arrays. As in the devkit, a segment runs
    from its first frame to the first frame at least ``length`` metres further along the reference.
    """
    if poses.shape != reference.shape or len(poses) < 2:
        raise BadDataError(f"KITTI drift needs matched trajectories, got {poses.shape} and {reference.shape}")
    travelled = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(reference[:, :3, 3], axis=0), axis=1))))
    t_errors, r_errors = [], []
    for first in range(0, len(poses), step):
        for length in lengths:
            last = int(np.searchsorted(travelled, travelled[first] + length))
            if last >= len(poses):
                continue
            delta_ref = np.linalg.inv(reference[first]) @ reference[last]
            delta_est = np.linalg.inv(poses[first]) @ poses[last]
            error = np.linalg.inv(delta_est) @ delta_ref
            t_errors.append(np.linalg.norm(error[:3, 3]) / length)
            angle = np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1.0, 1.0))
            r_errors.append(np.degrees(angle) / length)
    if not t_errors:
        return float("nan"), float("nan"), 0
    return 100 * float(np.mean(t_errors)), float(np.mean(r_errors)), len(t_errors)
