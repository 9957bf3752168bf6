"""The EKF's online noise scales, and the bank of filters over the control scale, on simulated landmark
worlds whose logs state their noise right or wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backends.config import AdaptiveNoiseConfig, EkfConfig, SeifConfig
from backends.ekf_backend import EkfSlamBackend
from backends.noise_adaptation import NoiseAdaptation
from backends.noise_bank import NoiseBankBackend
from pipeline.config import SlamkitConfig, resolve
from pipeline.errors import BadConfigError
from pipeline.registry import BACKENDS
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from pipeline.types import SensorKind
from tests.backends.landmark_sim import feed, scored

LANDMARKS = 100


def _world(tmp_path: Path, stated_noise_scale: float) -> list:
    log = tmp_path / f"world-{stated_noise_scale}.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=LANDMARKS, seed=3, stated_noise_scale=stated_noise_scale), log)
    return list(LandmarkLogSource(log))


def _hidden_ids_run(frames: list, mode: str) -> dict:
    config = EkfConfig(association="unknown", adaptive=AdaptiveNoiseConfig(mode=mode))
    backend = NoiseBankBackend(config, False) if mode == "bank" else EkfSlamBackend(config, known_correspondence=False)
    estimate = feed(backend, frames, hide=True)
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
    return {scale: _world(folder, scale) for scale in (1.0, 0.2, 5.0)}


@pytest.fixture(scope="module")
def banked(worlds: dict) -> dict[float, dict]:
    """The default bank's run on each world (ids hidden)."""
    return {scale: _hidden_ids_run(frames, "bank") for scale, frames in worlds.items()}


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


def test_the_bank_gives_a_log_understating_its_noise_the_association_of_one_stated_right(banked: dict) -> None:
    """The evidence keeps the stated control noise where it is right and raises it where the log states
    a fifth of its sigmas (a variance 25 times too small). Measured: right, scale 1, 101 landmarks,
    precision 0.987, recall 0.983; understated, scale 31.6, 118, 0.983, 0.975 (as stated: 739)."""
    right, understated = banked[1.0], banked[0.2]
    assert right["noise_bank"]["chosen"]["control_scale"] <= 3.16, right["noise_bank"]
    assert abs(right["landmarks"] - LANDMARKS) <= 10 and right["precision"] >= 0.97, right
    assert understated["noise_bank"]["chosen"]["control_scale"] >= 10, understated["noise_bank"]
    assert understated["landmarks"] <= 1.25 * right["landmarks"], understated
    assert understated["precision"] >= right["precision"] - 0.01, understated
    assert understated["recall"] >= right["recall"] - 0.02, understated


def test_the_bank_mends_a_log_that_overstates_its_noise_five_times(worlds: dict, banked: dict) -> None:
    """Stated sigmas five times the drawn: as stated, the wide gates merge neighbours (measured: 98
    landmarks, precision 0.412); the bank's observation scales shrink R and its evidence keeps the
    control as stated (measured: 109, 0.980, 0.971)."""
    right, mended = banked[1.0], banked[5.0]
    as_stated = _hidden_ids_run(worlds[5.0], "report")
    assert as_stated["precision"] < 0.6, as_stated
    assert mended["precision"] >= right["precision"] - 0.02 and mended["recall"] >= right["recall"] - 0.03, mended
    assert abs(mended["landmarks"] - LANDMARKS) <= 15, mended
    assert mended["noise_scales"]["observation_along"] < 0.2, mended["noise_scales"]  # drawn: 1/25 of the stated


def test_the_bank_stops_filters_that_fall_behind_and_writes_the_best(worlds: dict) -> None:
    config = EkfConfig(association="unknown", adaptive=AdaptiveNoiseConfig(mode="bank", prune_margin=20,
                                                                           try_odometry_bias=False))
    bank = NoiseBankBackend(config, False)
    estimate = feed(bank, worlds[0.2], hide=True)
    filters = estimate.metrics["noise_bank"]["filters"]
    stopped = [f for f in filters if f["stopped_at_frame"] is not None]
    running = [f for f in filters if f["stopped_at_frame"] is None]
    assert len(filters) == 5 and stopped and running, filters
    best = max(running, key=lambda f: f["log_evidence"])
    assert estimate.metrics["noise_bank"]["chosen"]["control_scale"] == best["control_scale"]
    assert all(0 < f["stopped_at_frame"] < len(worlds[0.2]) for f in stopped), filters
    assert len(estimate.trajectory) == len(worlds[0.2])
    assert all(m.backend is None for m in bank.members if m.stopped_at is not None)  # their filters let go


def test_a_bank_whose_maps_grow_large_runs_on_with_its_best_filter_alone(worlds: dict) -> None:
    """Ten full EKFs of N landmarks hold ten times one's covariance: past bank_max_landmarks the best goes on alone."""
    config = EkfConfig(association="unknown", adaptive=AdaptiveNoiseConfig(mode="bank", bank_max_landmarks=30))
    estimate = feed(NoiseBankBackend(config, False), worlds[1.0], hide=True)
    filters = estimate.metrics["noise_bank"]["filters"]
    running = [f for f in filters if f["stopped_at_frame"] is None]
    assert len(running) == 1 and len({f["stopped_at_frame"] for f in filters} - {None}) == 1, filters
    assert max(f["landmarks"] for f in filters) >= 30, filters
    assert estimate.metrics["landmarks"] == running[0]["landmarks"] and len(estimate.trajectory) == len(worlds[1.0])


@pytest.mark.parametrize(("kind", "association", "mode", "expected"), [
    (SensorKind.LANDMARKS, "unknown", "auto", "NoiseBankBackend"),  # a log's stated noise decides its association
    (SensorKind.LANDMARKS, "known", "auto", "EkfSlamBackend"),  # the ids decide it: the stated noise is the model
    (SensorKind.LIDAR, "unknown", "auto", "EkfSlamBackend"),  # the steps' covariance is slamkit's own
    (SensorKind.LIDAR, "unknown", "bank", "NoiseBankBackend"),
])
def test_where_the_bank_is_the_default(kind: SensorKind, association: str, mode: str, expected: str) -> None:
    config = resolve(SlamkitConfig(backend=EkfConfig(association=association, adaptive=AdaptiveNoiseConfig(mode=mode))),
                     kind)
    assert type(BACKENDS["ekf"].build(config, kind)).__name__ == expected


@pytest.mark.parametrize(("association", "expected"), [("unknown", "NoiseBankBackend"), ("known", "SeifBackend")])
def test_the_seif_gets_the_same_default(association: str, expected: str) -> None:
    config = resolve(SlamkitConfig(backend=SeifConfig(association=association)), SensorKind.LANDMARKS)
    assert type(BACKENDS["seif"].build(config, SensorKind.LANDMARKS)).__name__ == expected


def test_a_bank_over_known_ids_is_refused() -> None:
    config = resolve(SlamkitConfig(backend=EkfConfig(adaptive=AdaptiveNoiseConfig(mode="bank"))), SensorKind.LANDMARKS)
    with pytest.raises(BadConfigError, match="hidden ids"):
        BACKENDS["ekf"].build(config, SensorKind.LANDMARKS)
