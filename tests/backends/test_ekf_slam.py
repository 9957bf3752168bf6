"""EKF-SLAM: Jacobians, the linear Kalman case, numerics over many updates, consistency, association."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from backends import point_landmark
from backends.config import EkfConfig
from backends.ekf_backend import EkfSlamBackend
from backends.ekf_slam import EkfSlam, joint_innovation
from pipeline.motion_models import compose_jacobians, compose_motion
from pipeline.types import EstimatorInput
from tests.backends.landmark_sim import circle_world, feed, scored
from tests.pipeline.test_motion_models import numeric_jacobian

POSE = np.array([1.0, -2.0, 0.7])
LANDMARK = np.array([6.0, 3.5])


def plain_numeric(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    return np.column_stack([(f(x + e) - f(x - e)) / (2 * eps) for e in np.eye(len(x)) * eps])


def test_point_landmark_jacobians_match_finite_differences() -> None:
    z, H_x, H_m = point_landmark.predict(POSE, LANDMARK)
    np.testing.assert_allclose(H_x, plain_numeric(lambda p: point_landmark.predict(p, LANDMARK)[0], POSE), atol=1e-7)
    np.testing.assert_allclose(H_m, plain_numeric(lambda m: point_landmark.predict(POSE, m)[0], LANDMARK), atol=1e-7)
    m, G_x, G_z = point_landmark.inverse(POSE, z)
    np.testing.assert_allclose(m, LANDMARK, atol=1e-12)  # the inverse model inverts the model
    np.testing.assert_allclose(G_x, plain_numeric(lambda p: point_landmark.inverse(p, z)[0], POSE), atol=1e-7)
    np.testing.assert_allclose(G_z, plain_numeric(lambda zz: point_landmark.inverse(POSE, zz)[0], z), atol=1e-7)
    zx, zy = point_landmark.observe_many(POSE, np.array([LANDMARK[0], LANDMARK[0] + 1]), np.array([LANDMARK[1], LANDMARK[1] + 1]))
    np.testing.assert_allclose([zx[0], zy[0]], z)
    np.testing.assert_allclose([zx[1], zy[1]], point_landmark.predict(POSE, LANDMARK + 1)[0])


def test_compose_jacobians_match_finite_differences() -> None:
    delta = np.array([0.8, -0.2, 0.3])
    G, V = compose_jacobians(POSE, delta)
    np.testing.assert_allclose(G, numeric_jacobian(lambda p: compose_motion(p, delta), POSE), atol=1e-7)
    np.testing.assert_allclose(V, numeric_jacobian(lambda u: compose_motion(POSE, u), delta), atol=1e-7)


def test_linear_case_equals_the_kalman_filter() -> None:
    """Heading fixed at zero (no heading noise) makes motion and observation linear: the EKF must
    then be the Kalman filter, written here as the textbook writes it, with full matrices."""
    rng = np.random.default_rng(3)
    ekf = EkfSlam(first_estimates=False)
    R = np.array([[0.2, 0.05], [0.05, 0.3]])
    Q = np.diag([0.01, 0.02, 0.0])
    truth = rng.uniform(-5, 5, (3, 2))
    for z in truth:
        ekf.add_landmark(z, R)
    x, P = ekf.x.copy(), ekf.P.copy()
    n = len(x)
    for _ in range(40):
        u = rng.normal(0, 1, 3) * [1, 1, 0]
        G, V = compose_jacobians(ekf.pose, u)
        ekf.predict(compose_motion(ekf.pose, u), G, V, Q)
        F = np.eye(n)
        x[:2] += u[:2]
        P = F @ P @ F.T
        P[:3, :3] += Q
        for j in range(3):
            z = truth[j] - x[:2] + rng.normal(0, 0.3, 2)
            ekf.update(j, z, R)
            H = np.zeros((2, n))
            H[:, :2] = -np.eye(2)
            H[:, 3 + 2 * j:5 + 2 * j] = np.eye(2)
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            x = x + K @ (z - H @ x)
            P = (np.eye(n) - K @ H) @ P
    np.testing.assert_allclose(ekf.x, x, atol=1e-9)
    np.testing.assert_allclose(ekf.P, P, atol=1e-9)


def test_covariance_stays_symmetric_positive_definite_over_many_updates() -> None:
    rng = np.random.default_rng(5)
    ekf = EkfSlam()
    R = np.eye(2) * 0.05
    landmarks = rng.uniform(-20, 20, (8, 2))
    for m in landmarks:
        ekf.add_landmark(m, R)
    pose = np.zeros(3)
    Q = np.diag([1e-3, 1e-3, 1e-4])
    updates = 0
    while updates < 100_000:
        u = np.array([0.3, 0.0, 0.05])
        pose = compose_motion(pose, u)
        G, V = compose_jacobians(ekf.pose, u)
        ekf.predict(compose_motion(ekf.pose, u), G, V, Q)
        for j in range(len(landmarks)):
            z = point_landmark.predict(pose, landmarks[j])[0] + rng.normal(0, 0.2, 2)
            ekf.update(j, z, R)
            updates += 1
        if updates % 20_000 < len(landmarks):
            assert np.linalg.eigvalsh(0.5 * (ekf.P + ekf.P.T))[0] > 0
    P = ekf.P
    assert np.abs(P - P.T).max() <= 1e-12 * np.abs(P).max()
    assert np.linalg.eigvalsh(0.5 * (P + P.T))[0] > 0
    assert np.all(np.isfinite(ekf.x))


def test_new_landmark_is_correlated_with_the_pose_it_was_seen_from() -> None:
    P_xx = np.diag([0.5, 0.4, 0.1])
    ekf = EkfSlam(pose=POSE, pose_covariance=P_xx)
    z, R = np.array([4.0, 1.0]), np.eye(2) * 0.01
    j = ekf.add_landmark(z, R)
    _, G_x, G_z = point_landmark.inverse(POSE, z)
    block = ekf.P[3 + 2 * j:5 + 2 * j]
    np.testing.assert_allclose(block[:, :3], G_x @ P_xx)  # the cross-covariance, never zero
    np.testing.assert_allclose(block[:, 3:], G_x @ P_xx @ G_x.T + G_z @ R @ G_z.T)
    assert np.abs(block[:, 2]).min() > 0.1  # heading uncertainty moves the landmark
    assert np.linalg.eigvalsh(ekf.P)[0] > -1e-12


def test_joint_innovation_of_one_pairing_is_the_single_one() -> None:
    ekf = EkfSlam(pose=POSE, pose_covariance=np.diag([0.5, 0.4, 0.1]))
    ekf.add_landmark(np.array([4.0, 1.0]), np.eye(2) * 0.1)
    ekf.add_landmark(np.array([2.0, -3.0]), np.eye(2) * 0.1)
    z, R = np.array([4.2, 0.8]), np.eye(2) * 0.1
    nu, S = joint_innovation(ekf, [(0, z, R)])
    nu1, S1 = ekf.innovation(0, z, R)
    np.testing.assert_allclose(nu, nu1)
    np.testing.assert_allclose(S, S1, atol=1e-12)
    d2, _ = ekf.gate_all(z, R)
    np.testing.assert_allclose(d2[0], nu1 @ np.linalg.solve(S1, nu1))


@pytest.mark.parametrize("first_estimates", [True, False])
def test_gate_all_equals_each_landmarks_innovation(first_estimates: bool) -> None:
    """The gate's entry-by-entry S against H P H^T of each landmark, with calibration states in the
    state and a covariance filled by motion and corrections."""
    rng = np.random.default_rng(7)
    ekf = EkfSlam(pose=POSE, pose_covariance=np.diag([0.5, 0.4, 0.1]), first_estimates=first_estimates,
                  calibration=np.zeros(2), calibration_covariance=np.diag([1e-4, 1e-3]))
    R = np.array([[0.2, 0.05], [0.05, 0.3]])
    for _ in range(12):
        ekf.add_landmark(rng.uniform(-8, 8, 2), R)
    for step in range(20):
        u = np.array([0.5, 0.05, 0.1])
        G, V = compose_jacobians(ekf.pose, u)
        ekf.predict(compose_motion(ekf.pose, u), G, V, np.diag([0.01, 0.01, 0.003]), rng.normal(size=(3, 2)) * 0.1)
        j = step % ekf.n_landmarks
        ekf.update(j, point_landmark.predict(ekf.pose, ekf.landmarks()[j])[0] + rng.normal(size=2) * 0.2, R)
    z = rng.uniform(-5, 5, 2)
    d2, log_det = ekf.gate_all(z, R)
    for j in range(ekf.n_landmarks):
        nu, S = ekf.innovation(j, z, R)
        np.testing.assert_allclose(d2[j], nu @ np.linalg.solve(S, nu), rtol=1e-10)
        np.testing.assert_allclose(log_det[j], np.log(np.linalg.det(S)), rtol=1e-10, atol=1e-12)
    # Many observations at once: each row as the observation's own gate.
    zs, Rs = rng.uniform(-5, 5, (4, 2)), np.array([R * scale for scale in (0.5, 1.0, 2.0, 4.0)])
    many_d2, many_log_det = ekf.gate_all(zs, Rs)
    assert many_d2.shape == many_log_det.shape == (4, ekf.n_landmarks)
    for i in range(4):
        one_d2, one_log_det = ekf.gate_all(zs[i], Rs[i])
        np.testing.assert_allclose(many_d2[i], one_d2, rtol=1e-12)
        np.testing.assert_allclose(many_log_det[i], one_log_det, rtol=1e-12)


def run_backend(frames, config: EkfConfig, known: bool) -> EkfSlamBackend:
    backend = EkfSlamBackend(config, known)
    feed(backend, frames, hide=not known)
    return backend


def figures(frames, config: EkfConfig, known: bool) -> dict:
    """The filter's own metrics with its consistency and association against the frames' truth."""
    estimate = run_backend(frames, config, known).result()
    score = scored(frames, estimate)
    return {**estimate.metrics, **score.get("consistency", {}),
            **{f"association_{k}": v for k, v in score.get("association", {}).items()}}


def test_nees_is_consistent_on_a_simulated_loop() -> None:
    """Three loops among 60 landmarks: with first-estimate Jacobians the NEES stays in its chi-square
    band; plain EKF-SLAM grows overconfident over many loops (its known inconsistency)."""
    frames, _ = circle_world(900)
    fej = figures(frames, EkfConfig(), known=True)
    assert fej["nees_in_95_band"] >= 0.9, fej
    assert 2.0 < fej["nees_mean"] < 4.5
    assert abs(fej["nis_mean"] - 2.0) < 0.2
    # Eight loops with a noisy heading and half of each loop blind: where linearization errors show.
    fej_nees, plain_nees = [], []
    for seed in (1, 2, 3):
        frames, _ = circle_world(2400, seed=seed, heading_variance=4e-4, around_loop=False)
        fej_nees.append(figures(frames, EkfConfig(), known=True)["nees_mean"])
        plain_nees.append(figures(frames, EkfConfig(first_estimate_jacobians=False), known=True)["nees_mean"])
    assert np.mean(fej_nees) < 4.5, fej_nees
    assert np.mean(plain_nees) > 1.5 * np.mean(fej_nees), (plain_nees, fej_nees)


def test_unknown_correspondence_matches_the_hidden_ids() -> None:
    frames, world = circle_world(600)
    m = figures(frames, EkfConfig(association="unknown"), known=False)
    assert m["association_precision"] >= 0.99 and m["association_recall"] >= 0.97, m
    assert m["confirmed_landmarks"] == m["association_true_landmarks"]


def test_jcbb_agrees_with_the_hidden_ids() -> None:
    frames, _ = circle_world(300, seed=4)
    m = figures(frames, EkfConfig(association="unknown", joint_compatibility=True), known=False)
    assert m["association"] == "joint_compatibility"
    assert m["association_precision"] >= 0.99 and m["association_recall"] >= 0.97, m


def test_spurious_observation_is_removed_by_probation() -> None:
    """One clutter point seen once, then expected in view for many scans: it is removed, and the
    real landmarks stay."""
    frames, _ = circle_world(200, clutter=[(20, np.array([6.0, 0.5]))])
    backend = run_backend(frames, EkfConfig(association="unknown"), known=False)
    estimate = backend.result()
    m = {**estimate.metrics, **scored(frames, estimate)["association"]}
    assert m["removed_landmarks"] >= 1
    mapped = {lm["id"] for lm in estimate.landmarks}
    clutter = {(f.index, i) for f in frames for i, o in enumerate(f.observations) if o.landmark_id == -1}
    assert clutter and not any(key in mapped for f, i, key in estimate.decisions if (f, i) in clutter)
    assert m["precision"] >= 0.99


def test_wrong_association_is_rejected_by_the_gate() -> None:
    """An observation 3 m from the landmark it is closest to, with 0.1 m noise: the gate refuses the
    pairing (it becomes a candidate landmark), and the pose is not pulled."""
    frames, world = circle_world(50)
    backend = run_backend(frames, EkfConfig(association="unknown"), known=False)
    pose = backend.filter.pose
    j = 0
    z = point_landmark.predict(pose, backend.filter.landmarks()[j])[0] + np.array([3.0, 0.0])
    d2, _ = backend.filter.gate_all(z, np.eye(2) * 0.1)
    assert d2.min() > chi2.ppf(0.999, 2)
    from pipeline.types import LandmarkObservation
    count = backend.filter.n_landmarks
    backend.step(EstimatorInput(50, 0, frames[0].control, (LandmarkObservation(z, np.eye(2) * 0.1),)))
    assert backend.filter.n_landmarks == count + 1
    np.testing.assert_allclose(backend.filter.pose, pose, atol=1e-12)


@pytest.mark.parametrize("known", [True, False])
def test_landmark_table_has_covariance_and_existence(known: bool) -> None:
    frames, world = circle_world(120)
    table = run_backend(frames, EkfConfig(), known=known).landmark_table()
    assert table and all(row["cov_xx"] > 0 and row["cov_yy"] > 0 and 0 < row["existence"] < 1 for row in table)


def test_odometry_alphas_add_the_motion_models_noise() -> None:
    """alpha1 (rotation noise from rotation) widens the heading after a turn, not after a straight step."""
    from pipeline.geometry import planar_pose
    from pipeline.sources.landmark_log import planar_control_covariance
    from pipeline.types import OdometryStep

    cov = planar_control_covariance(1e-4, 0, 0, 1e-4, 0, 1e-6)
    turn, straight = (OdometryStep(1, 1, np.eye(4), planar_pose(*u), cov) for u in ((0.5, 0.0, 0.5), (0.5, 0.0, 0.0)))
    for control, widened in ((turn, True), (straight, False)):
        plain, noisy = EkfSlamBackend(EkfConfig(), True), EkfSlamBackend(EkfConfig(odometry_alphas=(0.01, 0, 0, 0)), True)
        plain.step(EstimatorInput(1, 1, control))
        noisy.step(EstimatorInput(1, 1, control))
        ratio = noisy.filter.pose_covariance[2, 2] / plain.filter.pose_covariance[2, 2]
        assert (ratio > 2) == widened


def test_a_wrong_id_is_rejected_by_the_known_gate() -> None:
    from pipeline.types import LandmarkObservation

    frames, world = circle_world(60)
    backend = run_backend(frames, EkfConfig(known_gate_probability=0.9999), known=True)
    j = backend.by_log_id[frames[-1].observations[0].landmark_id]
    z = point_landmark.predict(backend.filter.pose, backend.filter.landmarks()[j])[0] + np.array([2.0, 0.0])
    wrong = LandmarkObservation(z, np.eye(2) * 0.1, landmark_id=frames[-1].observations[0].landmark_id)
    pose = backend.filter.pose
    backend.step(EstimatorInput(60, 0, frames[0].control, (wrong,)))
    assert backend.rejected == 1 and backend.metrics()["rejected_by_gate"] == 1
    np.testing.assert_allclose(backend.filter.pose, pose, atol=1e-12)

