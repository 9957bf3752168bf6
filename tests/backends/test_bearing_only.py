"""Bearing-only EKF-SLAM: the bearing model's and the triangulation's Jacobians, and delayed
initialization on a simulated loop (landmarks placed where they are, with honest covariances)."""

from __future__ import annotations

import numpy as np
import pytest

from backends import bearing
from backends.config import EkfConfig
from backends.ekf_backend import EkfSlamBackend
from pipeline.errors import BadConfigError
from pipeline.evaluation import chi2_consistency, pose_nees
from pipeline.geometry import planar_pose, wrap_angle
from pipeline.motion_models import compose_motion
from pipeline.types import EstimatorInput, LandmarkObservation, OdometryStep


def _numeric(f, x: np.ndarray, step: float = 1e-6) -> np.ndarray:
    columns = []
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = step
        columns.append((np.atleast_1d(f(x + d)) - np.atleast_1d(f(x - d))) / (2 * step))
    return np.column_stack(columns)


def test_bearing_jacobians_match_finite_differences() -> None:
    pose, landmark = np.array([1.0, -2.0, 0.7]), np.array([6.0, 3.0])
    _, H_x, H_m = bearing.predict(pose, landmark)
    np.testing.assert_allclose(H_x, _numeric(lambda p: bearing.predict(p, landmark)[0], pose), atol=1e-7)
    np.testing.assert_allclose(H_m, _numeric(lambda m: bearing.predict(pose, m)[0], landmark), atol=1e-7)


def test_triangulation_finds_the_landmark_and_its_jacobians_match_finite_differences() -> None:
    landmark = np.array([8.0, 5.0])
    pose_a, pose_b = np.array([0.0, 0.0, 0.3]), np.array([4.0, -1.0, -0.2])
    b_a, b_b = bearing.predict(pose_a, landmark)[0], bearing.predict(pose_b, landmark)[0]
    m, J_a, J_b, j_a, j_b, t = bearing.triangulate(pose_a, b_a, pose_b, b_b)
    np.testing.assert_allclose(m, landmark, atol=1e-9)
    assert t > 0
    np.testing.assert_allclose(J_a, _numeric(lambda p: bearing.triangulate(p, b_a, pose_b, b_b)[0], pose_a), atol=1e-6)
    np.testing.assert_allclose(J_b, _numeric(lambda p: bearing.triangulate(pose_a, b_a, p, b_b)[0], pose_b), atol=1e-6)
    np.testing.assert_allclose(j_a, _numeric(lambda b: bearing.triangulate(pose_a, b[0], pose_b, b_b)[0], np.array([b_a])),
                               atol=1e-6)
    np.testing.assert_allclose(j_b, _numeric(lambda b: bearing.triangulate(pose_a, b_a, pose_b, b[0])[0], np.array([b_b])),
                               atol=1e-6)


def _bearing_only_loop(seed: int) -> tuple[EkfSlamBackend, np.ndarray, list[float]]:
    """600 steps round a 16 m circle among 40 landmarks, seen within 25 m at a bearing with 1 degree
    of noise (the range is in z but its R makes it worthless); odometry with 2 cm and 0.5 degree noise."""
    rng = np.random.default_rng(seed)
    landmarks = rng.uniform(-30, 30, size=(40, 2))
    backend = EkfSlamBackend(EkfConfig(bearing_only=True, association="known"), known_correspondence=True)
    sigma_bearing, sigma_step, sigma_turn = np.radians(1.0), 0.02, np.radians(0.5)
    covariance = np.diag([sigma_step**2, sigma_step**2, 1e-12, 1e-12, 1e-12, sigma_turn**2])
    pose = np.zeros(3)
    truth = []
    for k in range(600):
        motion = np.array([0.5, 0.0, 2 * np.pi / 200]) if k else np.zeros(3)
        pose = compose_motion(pose, motion)
        measured = motion + rng.normal(size=3) * [sigma_step, sigma_step, sigma_turn] * (k > 0)
        observations = []
        for i, m in enumerate(landmarks):
            d = m - pose[:2]
            r = float(np.hypot(*d))
            if r < 25:
                b = float(wrap_angle(np.arctan2(d[1], d[0]) - pose[2])) + rng.normal() * sigma_bearing
                observations.append(LandmarkObservation(r * np.array([np.cos(b), np.sin(b)]),
                                                        np.eye(2) * (r * sigma_bearing) ** 2, landmark_id=i))
        step = OdometryStep(k, k, np.eye(4), planar_pose(*measured), covariance)
        backend.step(EstimatorInput(k, k, step, tuple(observations)))
        truth.append((k, planar_pose(*pose)))
    return backend, landmarks, pose_nees(backend.result().trajectory, truth)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_delayed_initialization_maps_a_loop_consistently(seed: int) -> None:
    """Every landmark seen from two places 30 degrees apart is mapped near where it is, and the
    filter's pose error stays inside its covariance (NEES, dof 3)."""
    backend, landmarks, nees = _bearing_only_loop(seed)
    estimate = backend.result()
    metrics = {**estimate.metrics, **chi2_consistency("nees", nees, 3)}
    assert metrics["landmarks"] >= 30 and estimate.nis_dof == 1, metrics
    assert metrics["nees_in_95_band"] >= 0.85 and metrics["nees_mean"] < 4.0, metrics
    ids = [r.log_id for r in backend.records]
    errors = backend.filter.landmarks() - landmarks[ids]
    assert np.sqrt((errors**2).sum(axis=1).mean()) < 0.3
    covariances = backend.filter.landmark_covariances()
    nees = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(covariances), errors)
    assert nees.mean() < 2 * 2.0  # dof 2
    np.testing.assert_allclose(backend.filter.P, backend.filter.P.T, atol=1e-9)


def test_bearing_only_needs_known_ids() -> None:
    with pytest.raises(BadConfigError, match="known correspondence"):
        EkfSlamBackend(EkfConfig(bearing_only=True), known_correspondence=False)
