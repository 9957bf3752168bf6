"""The EKF's online noise scales on simulated landmark worlds whose logs state their noise right or wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backends.config import AdaptiveNoiseConfig, EkfConfig
from backends.ekf_backend import EkfSlamBackend
from backends.noise_adaptation import NoiseAdaptation
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.backends.landmark_sim import feed, scored

LANDMARKS = 100


def _world(tmp_path: Path, stated_noise_scale: float) -> list:
    log = tmp_path / f"world-{stated_noise_scale}.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=LANDMARKS, seed=3, stated_noise_scale=stated_noise_scale), log)
    return list(LandmarkLogSource(log))


def _hidden_ids_run(frames: list, mode: str) -> dict:
    config = EkfConfig(association="unknown", adaptive=AdaptiveNoiseConfig(mode=mode))
    estimate = feed(EkfSlamBackend(config, known_correspondence=False), frames, hide=True)
    return {**estimate.metrics, **scored(frames, estimate)["association"]}


def test_scaling_acts_across_and_along_the_ray_apart() -> None:
    noise = NoiseAdaptation(AdaptiveNoiseConfig(mode="apply"), applied=True)
    noise.along, noise.across = 4.0, 0.25
    z = np.array([0.0, 10.0])  # the ray is the y axis
    np.testing.assert_allclose(noise.observation_covariance(z, np.eye(2)), np.diag([0.25, 4.0]), atol=1e-12)
    np.testing.assert_allclose(noise.control_covariance(np.eye(3)), np.eye(3))  # no frame seen yet: scale 1


@pytest.fixture(scope="module")
def worlds(tmp_path_factory: pytest.TempPathFactory) -> dict[float, list]:
    folder = tmp_path_factory.mktemp("worlds")
    return {scale: _world(folder, scale) for scale in (1.0, 0.2)}


def test_a_log_that_states_its_noise_right_is_reported_so(worlds: dict) -> None:
    m = _hidden_ids_run(worlds[1.0], "report")
    scales = m["noise_scales"]
    assert not scales["applied"] and scales["samples"] > 1000
    assert 0.7 <= scales["observation_along"] <= 1.3 and 0.7 <= scales["observation_across"] <= 1.3, scales
    assert m["precision"] >= 0.97 and abs(m["landmarks"] - LANDMARKS) <= 10, m


def test_applied_scales_mend_a_log_that_understates_its_noise_five_times(worlds: dict) -> None:
    """Stated sigmas a fifth of the drawn ones: as stated, the gate refuses true pairings and the map
    fills with copies; with the scales applied, the association is that of the log stated right."""
    right = _hidden_ids_run(worlds[1.0], "report")
    as_stated = _hidden_ids_run(worlds[0.2], "report")
    applied = _hidden_ids_run(worlds[0.2], "apply")
    assert as_stated["landmarks"] > 3 * LANDMARKS, as_stated
    scales = applied["noise_scales"]
    assert scales["applied"] and scales["observation_along"] > 5 and scales["control"] > 5, scales
    assert applied["landmarks"] <= 1.35 * right["landmarks"], applied  # measured 121 against 100
    assert applied["precision"] >= right["precision"] - 0.03 and applied["recall"] >= right["recall"] - 0.05, applied
