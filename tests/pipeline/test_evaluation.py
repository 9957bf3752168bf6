"""Evaluation helpers: association, aligned ATE, and the KITTI devkit's segment metric."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.evaluation import aligned_ate_rmse, associate, kitti_drift


def straight_line(n: int, step: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def test_kitti_metric_of_a_one_percent_scale_error_is_one_percent() -> None:
    reference = straight_line(1001, 1.0)  # 1 km, a pose every metre
    estimate = reference.copy()
    estimate[:, 0, 3] *= 1.01
    drift, rotation, segments = kitti_drift(estimate, reference)
    assert drift == pytest.approx(1.0, abs=1e-9) and rotation == pytest.approx(0.0, abs=1e-9)
    # Segments of 100..800 m starting every 10 frames that fit in 1 km, as the devkit counts them.
    assert segments == sum(len(range(0, 1001 - length, 10)) for length in range(100, 801, 100))


def test_kitti_metric_of_a_constant_yaw_rate_error() -> None:
    reference = straight_line(401, 1.0)
    estimate = reference.copy()
    for i in range(401):  # 0.01 degree of heading error gained per metre, applied in place
        estimate[i, :3, :3] = Rotation.from_euler("z", 0.01 * i, degrees=True).as_matrix()
    _, rotation, _ = kitti_drift(estimate, reference)
    assert rotation == pytest.approx(0.01, rel=1e-6)


def test_kitti_metric_needs_a_long_enough_drive() -> None:
    drift, _, segments = kitti_drift(straight_line(50, 1.0), straight_line(50, 1.0))
    assert segments == 0 and np.isnan(drift)


def test_association_and_aligned_ate() -> None:
    stamps = np.array([0, 100, 200, 300])
    mine, theirs = associate(stamps, np.array([-40, 95, 260, 1000]), max_difference_ns=45)
    assert mine.tolist() == [0, 1, 3] and theirs.tolist() == [0, 1, 2]
    rng = np.random.default_rng(0)
    reference = rng.uniform(-10, 10, (50, 2))
    c, s = np.cos(0.3), np.sin(0.3)
    moved = reference @ np.array([[c, -s], [s, c]]).T + (5.0, -2.0)
    assert aligned_ate_rmse(moved, reference) == pytest.approx(0.0, abs=1e-9)
    noisy = aligned_ate_rmse(moved + rng.normal(0, 0.1, moved.shape), reference)
    assert noisy == pytest.approx(0.1 * np.sqrt(2), rel=0.1)  # 0.1 m per axis in 2D
