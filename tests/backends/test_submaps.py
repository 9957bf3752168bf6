"""EKF-SLAM in submaps: the joining factor's Jacobians, the loop test, and the joined map against
the full EKF and the truth on a simulated landmark world, and against the batch optimum on Victoria Park."""

from __future__ import annotations

import pickle
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backends.config import EkfConfig, SubmapConfig
from backends.ekf_backend import EkfSlamBackend
from backends.landmark_graph import solve_landmark_log
from backends.submap_join import ClosedSubmap, levenberg_marquardt, submap_error
from backends.submap_matching import match_older
from backends.submaps import SubmapEkfBackend
from pipeline.errors import BadConfigError
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from pipeline.types import EstimatorInput
from tests.backends.landmark_sim import feed, scored
from tests.backends.planar_graphs import planar_landmark_graph
from tests.conftest import run_cli, shared_file


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> list:
    """100 landmarks, the serpentine forth and back (761 frames): lanes overlap, so loops close."""
    log = tmp_path_factory.mktemp("submaps") / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=100, seed=0), log)
    return list(LandmarkLogSource(log))


def _submaps(association: str, recover_paths: bool = True) -> SubmapEkfBackend:
    config = EkfConfig(association=association, submaps=SubmapConfig(enabled=True, recover_paths=recover_paths))
    return SubmapEkfBackend(config, association == "known")


def _path_rmse(world: list, estimate) -> float:
    return float(np.sqrt(np.mean([np.sum((r.pose[:2] - f.ground_truth[:2]) ** 2)
                                  for f, r in zip(world, estimate.trajectory)])))


def test_the_joining_factor_jacobians_are_its_derivatives() -> None:
    rng = np.random.default_rng(3)
    M = 3
    submap = ClosedSubmap(0, rng.normal(size=3 + 2 * M), np.eye(3 + 2 * M))
    base, end, points = rng.normal(size=3), rng.normal(size=3), rng.normal(size=(M, 2)) * 5
    jacobians: list = [None] * (2 + M)
    error = submap_error(base, end, points, submap, jacobians)

    def moved_pose(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:  # GTSAM's Pose2 retraction, to first order
        c, s = np.cos(pose[2]), np.sin(pose[2])
        return pose + np.array([c * delta[0] - s * delta[1], s * delta[0] + c * delta[1], delta[2]])

    h = 1e-6
    for column in range(3):
        delta = np.zeros(3)
        delta[column] = h
        numeric = (submap_error(moved_pose(base, delta), end, points, submap) - error) / h
        np.testing.assert_allclose(jacobians[0][:, column], numeric, atol=1e-4)
        numeric = (submap_error(base, moved_pose(end, delta), points, submap) - error) / h
        np.testing.assert_allclose(jacobians[1][:, column], numeric, atol=1e-4)
    for i in range(M):
        for column in range(2):
            moved = points.copy()
            moved[i, column] += h
            numeric = (submap_error(base, end, moved, submap) - error) / h
            np.testing.assert_allclose(jacobians[2 + i][:, column], numeric, atol=1e-4)


def test_a_loop_needs_a_constellation_one_motion_explains() -> None:
    rng = np.random.default_rng(0)
    old = rng.uniform(0, 60, (40, 2))
    old_covariances = np.repeat(np.eye(2)[None] * 0.01, 40, axis=0)
    angle, shift = 0.03, np.array([1.2, -0.8])  # the new frame's drift
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    seen = old[:6] @ R.T + shift + rng.normal(0, 0.05, (6, 2))
    joint = np.eye(12) * 0.01
    drift = (np.array([30.0, 30.0, 0.0]), np.diag([1.0, 1.0, 0.001]))
    arguments = dict(radius=np.full(6, 5.0), landmarks=old, landmark_covariances=old_covariances,
                     candidates=np.arange(40), drift=drift, gates=(13.8, 16.3, 0.95), min_matches=4)
    pairs = match_older(seen, joint, rng=np.random.default_rng(1), **arguments)
    assert sorted(pairs) == [(i, i) for i in range(6)]
    scattered = rng.uniform(0, 60, (6, 2))  # six points from elsewhere: no motion brings four onto the old map
    assert match_older(scattered, joint, rng=np.random.default_rng(1), **arguments) == []


def test_known_ids_submaps_stay_small_and_the_joined_map_holds_to_the_truth(world: list) -> None:
    backend = _submaps("known")
    estimate = feed(backend, world)
    assert estimate.metrics["submaps"] >= 4 and estimate.metrics["loop_closures"] >= 1
    most = SubmapConfig().max_landmarks
    assert max(len(s.landmarks) for s in backend.submaps) <= most + 10  # closed at the count, plus one frame's new ones
    assert estimate.metrics["landmarks"] == 100
    full = feed(EkfSlamBackend(EkfConfig(association="known"), True), world)
    error, full_error = _path_rmse(world, estimate), _path_rmse(world, full)
    assert error <= 1.5 * full_error, (error, full_error)  # measured 0.17 m against 0.25
    filtered = _path_rmse(world, feed(_submaps("known", recover_paths=False), world))
    assert error < 0.9 * filtered, (error, filtered)  # the path solved again against the joined map: 0.17 m, 0.21 filtered
    accuracy = scored(world, estimate)
    assert accuracy["consistency"]["nees_in_95_band"] >= 0.8, accuracy["consistency"]  # measured 0.905


def test_hidden_ids_are_found_within_and_across_submaps(world: list) -> None:
    estimate = feed(_submaps("unknown"), world, hide=True)
    association = scored(world, estimate)["association"]
    assert association["precision"] >= 0.97 and association["recall"] >= 0.95, association  # measured 0.985, 0.978
    assert abs(estimate.metrics["landmarks"] - 100) <= 15, estimate.metrics["landmarks"]  # measured 114
    full = feed(EkfSlamBackend(EkfConfig(association="unknown"), False), world, hide=True)
    # measured 0.41 m against 0.23: the submaps closed by the pose's uncertainty are small here, and small submaps
    # close fewer loops with ids hidden (0.25 m closed by the landmark count alone; docs/backends.md, Submaps)
    assert _path_rmse(world, estimate) <= 2.0 * _path_rmse(world, full)


def test_the_noise_scales_are_estimated_over_every_submap(tmp_path: Path) -> None:
    """A log stating a fifth of its noise's sigma: one estimate carried from submap to submap reports
    the variance about 25 times the stated, as the full EKF does, and over all the log's pairings."""
    log = tmp_path / "understated.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=100, seed=3, stated_noise_scale=0.2), log)
    frames = list(LandmarkLogSource(log))
    backend = _submaps("known")
    scales = feed(backend, frames).metrics["noise_scales"]
    assert len(backend.submaps) >= 4 and not scales["applied"]
    assert scales["samples"] > 5 * SubmapConfig().max_landmarks, scales  # more than the last submap's pairings
    assert 10 <= scales["observation_along"] <= 60 and 10 <= scales["observation_across"] <= 60, scales


def test_it_pickles_mid_run_for_checkpoints(world: list) -> None:
    backend = _submaps("known")
    for frame in world[:300]:
        backend.step(EstimatorInput(frame.index, frame.stamp_ns, frame.control, frame.observations, scanned=frame.scanned))
    copy = pickle.loads(pickle.dumps(backend))
    assert len(copy.submaps) == len(backend.submaps) >= 1


def test_combinations_it_cannot_run_are_refused(tmp_path: Path) -> None:
    with pytest.raises(BadConfigError, match="bearing_only"):
        SubmapEkfBackend(EkfConfig(association="known", bearing_only=True, submaps=SubmapConfig(enabled=True)), True)
    log = tmp_path / "world.txt"
    assert run_cli("simulate", "--landmarks", "30", "--seed", "2", "--set", "steps=150", "--out", str(log)).returncode == 0
    done = run_cli("run", str(log), "--backend", "ekf", "--set", "backend.submaps.enabled=true",
                   "--set", "backend.submaps.max_landmarks=10", "--out", str(tmp_path / "runs"))
    assert done.returncode == 0, done.stderr
    assert (next((tmp_path / "runs").glob("world-*")) / "landmarks.csv").exists()


def test_victoria_park_submaps_hold_to_the_batch_optimum() -> None:
    """Known ids on the real log, scored against GTSAM's batch solution of the same factors (LM from
    the submaps' own estimate). Submaps closed by landmark count alone (50) were 25 m off: a local
    map built while the pose grows metres uncertain is biased, and no join undoes a bias."""
    frames = list(LandmarkLogSource(shared_file("victoria-park/victoria_park.txt")))
    estimate = feed(SubmapEkfBackend(EkfConfig(submaps=SubmapConfig(enabled=True)), True), frames)
    landmarks = {row["log_id"]: np.array([row["x"], row["y"]]) for row in estimate.landmarks}
    batch = solve_landmark_log(frames, np.array([r.pose for r in estimate.trajectory]), landmarks)
    assert batch.final_error == pytest.approx(2339.22, rel=1e-3)
    errors = [np.linalg.norm(batch.landmarks[k] - m) for k, m in landmarks.items()]
    assert len(errors) == 151 and np.sqrt(np.mean(np.square(errors))) <= 0.7  # measured 0.44 m (the full EKF 1.31)


def test_steps_too_uncertain_for_the_rule_do_not_make_a_submap_of_every_frame(world: list) -> None:
    """The uncertainty rule closes a submap only once it holds ten frames: a log whose every step turns
    the heading by more than a degree's sigma does not make a submap (and a joined graph) of each frame."""
    backend = _submaps("known")
    for frame in world[:200]:
        control = replace(frame.control, covariance=frame.control.covariance * 400.0)
        backend.step(EstimatorInput(frame.index, frame.stamp_ns, control, frame.observations, scanned=frame.scanned))
    assert np.sqrt(backend.current.control_covariance(np.zeros(3), control)[2, 2]) > np.radians(1.0)
    assert len(backend.submaps) == 200 // SubmapConfig().min_frames


def test_the_joins_levenberg_marquardt_reaches_gtsams_minimum_from_far_off() -> None:
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    dimensions = planar_landmark_graph(np.random.default_rng(2), 0, 30, 20, graph, values)
    far = gtsam.Values()
    rng = np.random.default_rng(5)
    for key, dimension in dimensions.items():  # headings off by up to 0.4 rad: Gauss-Newton's first steps overshoot
        far.insert(key, values.atPose2(key).retract(rng.normal(scale=[0.5, 0.5, 0.2])) if dimension == 3
                   else values.atPoint2(key) + rng.normal(scale=1.0, size=2))
    ours = levenberg_marquardt(graph, far, list(dimensions.items()))
    theirs = gtsam.LevenbergMarquardtOptimizer(graph, far, gtsam.LevenbergMarquardtParams()).optimize()
    assert graph.error(ours) < 0.01 * graph.error(far)
    assert graph.error(ours) == pytest.approx(graph.error(theirs), rel=1e-4)
