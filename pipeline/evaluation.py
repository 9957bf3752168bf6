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
