"""LiDAR loop closure: Scan Context's heading, ICP verification and the drift gate on synthetic
clouds, and ``slamkit run --backend graph`` on a simulated city drive that closes its loop, with
and without false closures injected."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from backends.config import LoopClosureConfig
from backends.lidar_graph import LidarGraphBackend, bearing_range_3d
from backends.loop_closure import LoopClosure, LoopDetector, descriptor_distance, scan_context
from pipeline.config import load_config
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from tests.conftest import planar_pose


def street(seed: int = 0) -> np.ndarray:
    """Points of a street scene in a world frame: ground, facades with recesses, poles."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack((rng.uniform(-40, 40, 8000), rng.uniform(-40, 40, 8000), np.zeros(8000)))
    parts = [ground]
    for x0 in range(-40, 40, 12):
        depth = rng.uniform(8, 14)
        height = rng.uniform(5, 20)
        for side in (-1, 1):
            n = 1500
            parts.append(np.column_stack((rng.uniform(x0, x0 + 9, n), np.full(n, side * depth), rng.uniform(0, height, n))))
            parts.append(np.column_stack((np.full(n, x0), side * rng.uniform(depth, depth + 8, n), rng.uniform(0, height, n))))
    for x in rng.uniform(-35, 35, 12):
        y = rng.choice([-6.0, 6.0])
        angle = rng.uniform(0, 2 * np.pi, 200)
        parts.append(np.column_stack((x + 0.15 * np.cos(angle), y + 0.15 * np.sin(angle), rng.uniform(0, 5, 200))))
    return np.vstack(parts)


def seen_from(world: np.ndarray, T_world_base: np.ndarray) -> np.ndarray:
    """The world's points in a base frame, within 50 m."""
    inverse = np.linalg.inv(T_world_base)
    local = world @ inverse[:3, :3].T + inverse[:3, 3]
    return local[np.hypot(local[:, 0], local[:, 1]) < 50]


def test_scan_context_gives_the_heading_between_two_views() -> None:
    world = street()
    config = LoopClosureConfig()
    a = scan_context(seen_from(world, planar_pose(0, 0, 0)), config)
    b = scan_context(seen_from(world, planar_pose(0.3, 0.0, np.radians(42))), config)
    distance, shift = descriptor_distance(b, a)
    yaw = -360.0 * shift / config.sectors
    assert distance < 0.2 and abs((yaw - 42 + 180) % 360 - 180) <= 360 / config.sectors
    far = scan_context(seen_from(street(seed=9), planar_pose(0, 0, 0)), config)
    assert descriptor_distance(far, a)[0] > distance  # another street looks less alike


def test_a_closure_is_verified_by_icp_and_gated_by_the_drift() -> None:
    world = street()
    config = LoopClosureConfig(min_separation_s=1.0)
    T_old, T_new = planar_pose(0, 0, 0), planar_pose(1.2, -0.4, np.radians(25))
    detector = LoopDetector(config)
    detector.add(0, 0, seen_from(world, T_old), 0.0)
    detector.add(50, 10_000_000_000, seen_from(world, T_new), 100.0)
    drifted = planar_pose(4.0, 3.0, np.radians(20))  # the estimate of the new pose, off by 4.4 m and 5 degrees
    closures = detector.detect(np.array([T_old[:2, 3], drifted[:2, 3]]), [T_old, drifted])
    assert len(closures) == 1
    error = np.linalg.inv(T_new) @ closures[0].T_old_new
    assert np.linalg.norm(error[:3, 3]) < 0.05 and np.degrees(abs(np.arctan2(error[1, 0], error[0, 0]))) < 0.5
    assert np.all(np.linalg.eigvalsh(closures[0].covariance) > 0)
    # The same match, but the estimate puts the keyframes 60 m apart after 100 m of travel: no drift
    # of 5% explains that, so the match is taken for a look-alike place and refused.
    far = planar_pose(60.0, 0.0, np.radians(25))
    assert detector.detect(np.array([T_old[:2, 3], far[:2, 3]]), [T_old, far]) == []


def _position_rmse(backend: LidarGraphBackend, truth: list[tuple[int, np.ndarray]]) -> float:
    origin = np.linalg.inv(truth[0][1])
    truth_at = {stamp: origin @ T for stamp, T in truth}
    errors = [np.linalg.norm(r.T[:2, 3] - truth_at[r.stamp_ns][:2, 3]) for r in backend.trajectory]
    return float(np.sqrt(np.mean(np.square(errors))))


@pytest.fixture(scope="module")
def city_run(tmp_path_factory: pytest.TempPathFactory):
    """60 s of the city at 12 m/s: 720 m, one lap of 640 m and the first 80 m again."""
    folder = tmp_path_factory.mktemp("city-loop")
    log = folder / "city.mcap"
    simulation = SimulationConfig(world="city", duration_s=60.0, seed=0)
    simulation.lidar.beams = 32
    simulation.motion.speed_mps = 12.0
    simulate(simulation, log)
    config = load_config(None, ["mapping.enabled=false"], backend="graph")
    return run(log, config, out_root=folder / "runs")


def test_loop_closure_halves_the_odometry_error(city_run) -> None:
    metrics = city_run.metrics["estimator"]
    assert metrics["loop_closures"] >= 10
    assert city_run.metrics["accuracy"]["estimate"]["ratio_to_odometry"] <= 0.5, city_run.metrics["accuracy"]
    truth = dict(city_run.truth)
    stamps = [step.stamp_ns for step in city_run.steps]
    for old, new in metrics["loop_closure_frames"]:  # every closure joins places within a few metres
        assert np.linalg.norm(truth[stamps[old]][:2, 3] - truth[stamps[new]][:2, 3]) < 8.0
    graph, _ = gtsam.readG2o(str(city_run.folder / "pose_graph.g2o"), True)  # the closures are in the exported graph
    assert graph.size() == len(stamps) - 1 + metrics["loop_closures"]


def test_ten_percent_false_closures_do_not_wreck_the_map(city_run) -> None:
    backend: LidarGraphBackend = city_run.estimator
    clean = _position_rmse(backend, city_run.truth)
    true_closures = list(backend.closures)
    rng = np.random.default_rng(0)
    frames = backend.detector.frames
    for _ in range(int(np.ceil(0.1 * len(true_closures)))):
        old, new = sorted(rng.choice(frames, 2, replace=False))
        while new - old < 100:
            old, new = sorted(rng.choice(frames, 2, replace=False))
        # a look-alike place: a plausible registration, as confident as the true closures
        wrong = planar_pose(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        backend.add_closure(LoopClosure(int(old), int(new), wrong, true_closures[0].covariance, "injected", 0.9, 0.3))
    corrupted = _position_rmse(backend, city_run.truth)
    assert corrupted <= 1.2 * clean, (clean, corrupted)


def test_bearing_range_covariance_is_the_spread_of_sampled_points() -> None:
    rng = np.random.default_rng(2)
    point, covariance = np.array([12.0, -5.0, 0.3]), np.diag([0.04, 0.09, 0.25])
    bearing, distance, noise = bearing_range_3d(point, covariance)
    assert abs(distance - np.linalg.norm(point)) < 1e-12
    samples = rng.multivariate_normal(point, covariance, 100_000)
    tangent = np.array([bearing.localCoordinates(gtsam.Unit3(p)) for p in samples[:20_000]])
    spread = np.cov(np.column_stack((tangent, np.linalg.norm(samples[:20_000], axis=1))).T)
    np.testing.assert_allclose(np.diag(spread), np.diag(noise), rtol=0.05)
    scale = np.sqrt(np.outer(np.diag(noise), np.diag(noise)))
    np.testing.assert_allclose(spread / scale, noise / scale, atol=0.03)  # correlations, to sampling noise


def test_poles_as_graph_landmarks_on_a_simulated_park(tmp_path: Path) -> None:
    """Every trunk mapped once (probation, the radius signature, no second pole inside one), and the
    path held to the trunks as the EKF holds it."""
    log = tmp_path / "park.mcap"
    simulate(SimulationConfig(world="park", duration_s=10.0, seed=0), log)
    config = load_config(None, ["mapping.enabled=false", "backend.loop.landmarks=true"], backend="graph")
    metrics = run(log, config, out_root=tmp_path / "runs").metrics
    mapped, accuracy = metrics["accuracy"]["map"], metrics["accuracy"]["estimate"]
    assert metrics["estimator"]["landmarks"] >= 30 and mapped["duplicates"] == 0 and mapped["spurious"] == 0, mapped
    assert mapped["landmark_rms_m"] < 0.3 and accuracy["ratio_to_odometry"] < 0.3, accuracy
