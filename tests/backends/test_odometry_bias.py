"""Estimating the odometry's systematic heading errors in the EKF's state (``backend.odometry_bias``)."""

from __future__ import annotations

import numpy as np

from backends import odometry_bias
from backends.config import EkfConfig
from backends.ekf_backend import EkfSlamBackend
from backends.ekf_slam import EkfSlam
from pipeline.evaluation import chi2_consistency, pose_nees
from pipeline.geometry import planar_pose
from pipeline.motion_models import compose_jacobians, compose_motion
from pipeline.types import EstimatorInput, LandmarkObservation, OdometryStep

TRUE_BIAS = np.array([0.002, 0.03])  # rad per metre (0.11 degrees, as Victoria Park), and 3% of every turn
CHI2_3_99 = 11.34  # the 99% quantile of a chi-square with 3 dof (the pose's NEES)


def test_the_motion_jacobian_with_respect_to_the_bias_matches_finite_differences() -> None:
    pose, u, bias = np.array([1.0, 2.0, 0.4]), np.array([0.7, 0.05, -0.2]), np.array([0.01, -0.05])
    _, J = odometry_bias.corrected_step(u, bias)
    _, V = compose_jacobians(pose, odometry_bias.corrected_step(u, bias)[0])
    numeric = np.column_stack([
        (compose_motion(pose, odometry_bias.corrected_step(u, bias + d)[0])
         - compose_motion(pose, odometry_bias.corrected_step(u, bias - d)[0])) / 2e-6
        for d in np.eye(2) * 1e-6])
    np.testing.assert_allclose(V @ J, numeric, atol=1e-8)


def _biased_drive(estimate: bool, seed: int = 2) -> tuple[EkfSlamBackend, np.ndarray, list[float]]:
    """900 steps of 0.5 m, a figure of eight (left and right turns, so the two biases separate), among
    landmarks on one half of it seen within 15 m (5 cm noise); the odometry reports each step without
    TRUE_BIAS, plus the 1 cm and 0.05 degrees of noise its covariance states (more turn noise biases
    the estimated scale, see backends.odometry_bias)."""
    rng = np.random.default_rng(seed)
    landmarks = rng.uniform(-40, 40, size=(60, 2))
    landmarks = landmarks[landmarks[:, 0] > 0]  # the left half is bare: dead reckoning there shows the bias
    config = EkfConfig(association="known", odometry_bias=estimate)
    backend = EkfSlamBackend(config, known_correspondence=True)
    sigma_step, sigma_turn, sigma_z = 0.01, np.radians(0.05), 0.05
    covariance = np.diag([sigma_step**2, sigma_step**2, 1e-12, 1e-12, 1e-12, sigma_turn**2])
    pose = np.array([0.0, -20.0, 0.0])
    backend.filter.x[:3] = pose
    truth = []
    for k in range(900):
        turn = (1 if (k // 250) % 2 == 0 else -1) * 2 * np.pi / 250
        motion = np.array([0.5, 0.0, turn]) if k else np.zeros(3)
        pose = compose_motion(pose, motion)
        reported = motion.copy()
        reported[2] = (motion[2] - TRUE_BIAS[0] * motion[0]) / (1 + TRUE_BIAS[1])
        reported += rng.normal(size=3) * [sigma_step, sigma_step, sigma_turn] * (k > 0)
        observations = []
        for i, m in enumerate(landmarks):
            c, s = np.cos(pose[2]), np.sin(pose[2])
            d = m - pose[:2]
            z = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            if np.hypot(*z) < 15:
                observations.append(LandmarkObservation(z + rng.normal(size=2) * sigma_z, np.eye(2) * sigma_z**2,
                                                        landmark_id=i))
        step = OdometryStep(k, k, np.eye(4), planar_pose(*reported), covariance)
        backend.step(EstimatorInput(k, k, step, tuple(observations)))
        truth.append((k, planar_pose(*pose)))
    return backend, pose, pose_nees(backend.result().trajectory, truth)


def test_the_filter_learns_the_bias_and_stays_consistent() -> None:
    backend, pose, nees = _biased_drive(estimate=True)
    estimate, sigma = backend.filter.calibration, np.sqrt(np.diag(backend.filter.calibration_covariance))
    assert np.all(np.abs(estimate - TRUE_BIAS) < 3 * sigma), (estimate, sigma)
    assert np.all(sigma < 0.25 * TRUE_BIAS)  # learnt, not left at the prior
    metrics = chi2_consistency("nees", nees, 3)
    assert metrics["nees_mean"] < 4.5 and metrics["nees_in_95_band"] >= 0.9, metrics
    assert np.mean(np.array(nees) > CHI2_3_99) < 0.01


def test_without_the_bias_the_same_drive_is_overconfident() -> None:
    """The check that the test above could fail: ignoring the bias, the pose error leaves the
    filter's covariance (measured: 68% of steps beyond the 99% quantile, NEES mean 48)."""
    _, _, nees = _biased_drive(estimate=False)
    assert np.mean(np.array(nees) > CHI2_3_99) > 0.3


def test_prediction_with_a_calibration_state_equals_the_dense_product() -> None:
    """The block prediction (vehicle rows and their cross-covariances) against F P F^T + noise
    written out in full over the whole state."""
    rng = np.random.default_rng(3)
    ekf = EkfSlam(calibration=np.array([0.001, 0.01]), calibration_covariance=np.diag([1e-6, 1e-4]),
                  first_estimates=False)
    for z in ([4.0, 1.0], [2.0, -3.0]):
        ekf.add_landmark(np.array(z), np.eye(2) * 0.1)
    A = rng.normal(size=(ekf.size, ekf.size))
    ekf.P[:] = A @ A.T + np.eye(ekf.size)
    P0 = ekf.P.copy()
    u, J = odometry_bias.corrected_step(np.array([0.6, 0.02, 0.1]), ekf.calibration)
    G, V = compose_jacobians(ekf.pose, u)
    M, walk = np.diag([1e-4, 1e-4, 1e-5]), np.diag([1e-8, 1e-7])
    ekf.predict(compose_motion(ekf.pose, u), G, V, M, V @ J, walk)
    F = np.eye(ekf.size)
    F[:3, :3], F[:3, 3:5] = G, V @ J
    noise = np.zeros((ekf.size, ekf.size))
    noise[:3, :3], noise[3:5, 3:5] = V @ M @ V.T, walk
    np.testing.assert_allclose(ekf.P, F @ P0 @ F.T + noise, atol=1e-10)
