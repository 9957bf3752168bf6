"""Motion models: Jacobians equal finite differences; samples follow the closed-form Gaussian."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from pipeline.geometry import wrap_angle
from pipeline.motion_models import (
    OdometryNoise,
    VelocityNoise,
    dead_reckon,
    odometry_control,
    odometry_jacobians,
    odometry_motion,
    predict_odometry,
    predict_velocity,
    sample_odometry_motion,
    sample_velocity_motion,
    velocity_jacobians,
    velocity_motion,
)

POSE = np.array([1.0, -2.0, 0.7])
NOISE = VelocityNoise(1e-3, 1e-4, 1e-4, 1e-3, 1e-5, 1e-5)


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    columns = []
    for i in range(len(x)):
        step = np.zeros_like(x)
        step[i] = eps
        diff = f(x + step) - f(x - step)
        diff[2] = wrap_angle(diff[2])
        columns.append(diff / (2 * eps))
    return np.column_stack(columns)


@pytest.mark.parametrize("omega", [0.4, -1.3, 0.0])
def test_velocity_jacobians_match_finite_differences(omega: float) -> None:
    v, dt = 2.0, 0.5
    G, V = velocity_jacobians(POSE, v, omega, dt)
    np.testing.assert_allclose(G, numeric_jacobian(lambda p: velocity_motion(p, v, omega, dt), POSE), atol=1e-6)
    controls = np.array([v, omega if omega else 1e-4, 0.0])
    V_at = velocity_jacobians(POSE, v, controls[1], dt)[1]
    numeric = numeric_jacobian(lambda u: velocity_motion(POSE, u[0], u[1], dt, u[2]), controls, eps=1e-7)
    np.testing.assert_allclose(V_at, numeric, atol=1e-5)
    if omega == 0.0:  # the straight-line branch is the limit of the arc's
        np.testing.assert_allclose(V, V_at, atol=1e-4)


def test_odometry_jacobians_match_finite_differences() -> None:
    control = odometry_control(POSE, np.array([2.5, -1.0, 1.9]))
    np.testing.assert_allclose(odometry_motion(POSE, control), [2.5, -1.0, 1.9], atol=1e-12)
    G, V = odometry_jacobians(POSE, control)
    np.testing.assert_allclose(G, numeric_jacobian(lambda p: odometry_motion(p, control), POSE), atol=1e-6)
    np.testing.assert_allclose(V, numeric_jacobian(lambda u: odometry_motion(POSE, u), control), atol=1e-6)


def chi_square_fit(samples: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """Mean squared Mahalanobis distance (3 for a good fit) and the share inside the 95% bound."""
    diff = samples - mean
    diff[:, 2] = wrap_angle(diff[:, 2])
    d2 = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(cov), diff)
    return float(d2.mean()), float(np.mean(d2 < chi2.ppf(0.95, 3)))


def test_velocity_samples_follow_the_predicted_gaussian() -> None:
    rng = np.random.default_rng(0)
    v, omega, dt = 3.0, 0.6, 0.1
    prediction = predict_velocity(POSE, np.zeros((3, 3)), v, omega, dt, NOISE)
    samples = sample_velocity_motion(POSE, v, omega, dt, NOISE, rng, 50_000)
    np.testing.assert_allclose(samples.mean(axis=0), prediction.mean, atol=3e-4)
    mean_d2, inside = chi_square_fit(samples, prediction.mean, prediction.covariance)
    assert mean_d2 == pytest.approx(3.0, rel=0.03)
    assert inside == pytest.approx(0.95, abs=0.005)


def test_odometry_samples_follow_the_predicted_gaussian() -> None:
    rng = np.random.default_rng(1)
    noise = OdometryNoise(0.01, 0.001, 0.002, 0.001)
    control = np.array([0.3, 1.2, -0.2])
    prediction = predict_odometry(POSE, np.zeros((3, 3)), control, noise)
    samples = sample_odometry_motion(POSE, control, noise, rng, 50_000)
    mean_d2, inside = chi_square_fit(samples, prediction.mean, prediction.covariance)
    assert mean_d2 == pytest.approx(3.0, rel=0.05)
    assert inside == pytest.approx(0.95, abs=0.01)


def test_dead_reckoning_uncertainty_only_grows() -> None:
    means, covs = dead_reckon(np.zeros(3), np.zeros((3, 3)), [(1.0, 0.1)] * 100, 0.1, NOISE)
    traces = np.trace(covs, axis1=1, axis2=2)
    assert np.all(np.diff(traces) > 0)
    assert np.all(np.linalg.eigvalsh(covs[1:]) > -1e-15)
    np.testing.assert_allclose(means[-1], velocity_motion(np.zeros(3), 1.0, 0.1, 10.0), atol=1e-9)
