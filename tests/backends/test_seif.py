"""The sparse extended information filter: exact where it does not sparsify, bounded where it does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backends.config import AdaptiveNoiseConfig, EkfConfig, SeifConfig
from backends.ekf_backend import EkfSlamBackend
from backends.noise_bank import NoiseBankBackend
from backends.seif import SeifBackend
from backends.seif_filter import SparseInformationFilter, _marginalized
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.backends.landmark_sim import feed, scored
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> list:
    log = tmp_path_factory.mktemp("seif") / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=50, seed=1, steps=300), log)
    return list(LandmarkLogSource(log))


def _landmarks(estimate) -> dict[int, np.ndarray]:
    return {lm["log_id"]: np.array([lm["x"], lm["y"]]) for lm in estimate.landmarks}


def _two_steps_among(landmarks: int, max_active: int, seed: int) -> SparseInformationFilter:
    """A filter that saw ``landmarks`` random landmarks from two poses, with its exact mean."""
    rng = np.random.default_rng(seed)
    seif = SparseInformationFilter(max_active=max_active, first_estimates=False)
    for _ in range(landmarks):
        seif.add_landmark(rng.normal(size=2) * 5 + 10)
    for motion in (np.array([1.0, 0.2, 0.05]), np.array([0.8, -0.1, 0.02])):
        for k in range(landmarks):
            seif.update(k, rng.normal(size=2) + 8, np.eye(2) * 0.3)
        seif.predict(motion, np.eye(3), np.diag([0.01, 0.01, 0.001]))
    seif.solve_mean()
    return seif


def test_sparsification_moves_no_mean_and_no_map_marginal_and_unlinks_the_pose() -> None:
    seif = _two_steps_among(4, max_active=2, seed=0)  # sparsification keeps the mean it is given: the exact one here
    before = seif.sparse_information().toarray()
    mean = np.linalg.solve(before, np.concatenate((seif.xi_x, seif.xi.ravel())))
    assert seif.sparsify() == 2 and len(seif.active) == 2
    after = seif.sparse_information().toarray()
    np.testing.assert_allclose(np.linalg.solve(after, np.concatenate((seif.xi_x, seif.xi.ravel()))), mean, atol=1e-9)
    np.testing.assert_allclose(_marginalized(after, np.arange(3)), _marginalized(before, np.arange(3)), atol=1e-9)
    for j in range(4):
        assert (np.abs(after[:3, 3 + 2 * j:5 + 2 * j]).max() > 0) == (j in seif.active)


def test_relocalization_keeps_the_mean_adds_only_the_held_sightings_to_the_map_and_links_their_landmarks() -> None:
    """ESEIF's sparsification: the pose marginalized out exactly and found again from two held-back sightings that
    agree with the mean. The mean stays; the map gains what two sightings (4 equations) say beyond a pose (3): rank 1."""
    seif = _two_steps_among(5, max_active=10, seed=3)
    before = seif.sparse_information().toarray()
    mean = np.linalg.solve(before, np.concatenate((seif.xi_x, seif.xi.ravel())))
    held = [(j, seif.predicted(j)[0], np.eye(2) * 0.2) for j in (1, 3)]  # exactly what the mean predicts
    assert seif.relocalize(held) == 3 and sorted(seif.active) == [1, 3]
    after = seif.sparse_information().toarray()
    np.testing.assert_allclose(np.linalg.solve(after, np.concatenate((seif.xi_x, seif.xi.ravel()))), mean, atol=1e-9)
    gained = np.linalg.eigvalsh(_marginalized(after, np.arange(3)) - _marginalized(before, np.arange(3)))
    assert gained[-1] > 1e-3 and np.all(gained[:-1] > -1e-9) and np.all(np.abs(gained[:-1]) < 1e-9), gained


def test_relocalizing_instead_of_sparsifying_keeps_the_bound_and_the_ids(world: list) -> None:
    backend = SeifBackend(SeifConfig(association="unknown", max_active=10, sparsification="relocalization"), False)
    estimate = feed(backend, world, hide=True)
    assert estimate.metrics["relocalizations"] > 10 and len(backend.filter.active) <= 10
    association = scored(world, estimate)["association"]
    assert association["precision"] >= 0.98 and association["recall"] >= 0.95, association
    truth = {f.index: f.ground_truth for f in world}
    error = np.sqrt(np.mean([np.sum((r.pose[:2] - truth[k][:2]) ** 2) for k, r in enumerate(estimate.trajectory)]))
    assert error < 0.6, error  # measured 0.47 m, with 14 relocalizations; the book's sparsification 0.77 m


def test_without_sparsification_it_is_the_ekf(world: list) -> None:
    """The information form of the same linearization (first estimates) is the same filter."""
    ekf = feed(EkfSlamBackend(EkfConfig(association="known", adaptive=AdaptiveNoiseConfig(mode="none")), True), world)
    seif = feed(SeifBackend(SeifConfig(association="known", max_active=10**6, relax_per_frame=10**6,
                                       final_solve=False), True), world)
    ekf_map, seif_map = _landmarks(ekf), _landmarks(seif)
    assert ekf_map.keys() == seif_map.keys()
    assert max(np.linalg.norm(ekf_map[k] - seif_map[k]) for k in ekf_map) < 0.01
    np.testing.assert_allclose(seif.trajectory[-1].pose, ekf.trajectory[-1].pose, atol=0.01)


def test_sparsified_it_keeps_few_links_and_finds_the_hidden_ids(world: list) -> None:
    backend = SeifBackend(SeifConfig(association="unknown", max_active=10), False)
    estimate = feed(backend, world, hide=True)
    assert len(backend.filter.active) <= 10 and estimate.metrics["deactivated"] > 0
    association = scored(world, estimate)["association"]
    assert association["precision"] >= 0.98 and association["recall"] >= 0.95, association  # measured 0.995, 0.979
    assert abs(estimate.metrics["landmarks"] - 50) <= 2
    ekf = feed(EkfSlamBackend(EkfConfig(association="unknown"), False), world, hide=True)
    truth = {f.index: f.ground_truth for f in world}
    seif_error = np.sqrt(np.mean([np.sum((r.pose[:2] - truth[k][:2]) ** 2) for k, r in enumerate(estimate.trajectory)]))
    ekf_error = np.sqrt(np.mean([np.sum((r.pose[:2] - truth[k][:2]) ** 2) for k, r in enumerate(ekf.trajectory)]))
    assert seif_error <= 2.0 * ekf_error, (seif_error, ekf_error)  # measured 0.66 m against 0.38: the approximation


def test_the_cli_runs_it_and_writes_the_map_with_covariances(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    assert run_cli("simulate", "--landmarks", "30", "--seed", "2", "--set", "steps=150", "--out", str(log)).returncode == 0
    done = run_cli("run", str(log), "--backend", "seif", "--out", str(tmp_path / "runs"))
    assert done.returncode == 0, done.stderr
    import json

    folder = tmp_path / "runs" / "latest"
    landmarks = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    assert landmarks and all(lm["cov_xx"] > 0 and lm["cov_yy"] > 0 for lm in landmarks)
    assert json.loads((folder / "metrics.json").read_text())["estimator"]["mode"] == "seif"


def test_the_noise_bank_mends_a_log_that_understates_its_noise_five_times(tmp_path: Path) -> None:
    """The same world stating a fifth of its sigmas, ids hidden, 10 active: as stated the gate refuses
    true pairings (measured: 396 landmarks for 50, recall 0.755); the bank's observation scales (24-28,
    drawn 25) and its evidence's control scale (100) give 74, precision 0.990, recall 0.968."""
    log = tmp_path / "understated.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=50, seed=1, steps=300, stated_noise_scale=0.2), log)
    frames = list(LandmarkLogSource(log))
    as_stated = feed(SeifBackend(SeifConfig(association="unknown", max_active=10), False), frames, hide=True)
    assert as_stated.metrics["landmarks"] > 3 * 50, as_stated.metrics
    banked = feed(NoiseBankBackend(SeifConfig(association="unknown", max_active=10), False), frames, hide=True)
    association = scored(frames, banked)["association"]
    assert banked.metrics["landmarks"] <= 1.6 * 50 and association["recall"] >= 0.95, (banked.metrics, association)
    assert association["precision"] >= 0.98, association
    scales = banked.metrics["noise_scales"]
    assert scales["observation_along"] > 10 and scales["observation_across"] > 10, scales
    assert banked.metrics["noise_bank"]["chosen"]["control_scale"] >= 10, banked.metrics["noise_bank"]
