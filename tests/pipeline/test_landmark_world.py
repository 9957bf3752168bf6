"""Simulated landmark worlds in Victoria Park's text format, with their truth beside them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from backends.bearing import bearing_range_covariance
from pipeline.geometry import wrap_angle
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.conftest import run_cli


def test_the_log_reads_back_with_its_truth(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    world = simulate_landmark_world(LandmarkWorldConfig(landmarks=50, seed=1), log)
    frames = list(LandmarkLogSource(log))
    assert len(frames) == len(world.poses) and sum(len(f.observations) for f in frames) == world.sightings
    np.testing.assert_allclose(frames[0].ground_truth, [0.0, 0.0, 0.0], atol=1e-9)  # the log's own origin
    # Every sighting is its landmark seen from the true pose with the noise the log states, as load2D
    # reads it: range sigma 0.2 m, bearing sigma 0.2 / sqrt(10) rad.
    errors, stated = [], []
    for f in frames:
        x, y, theta = f.ground_truth
        for obs in f.observations:
            c, s = np.cos(theta), np.sin(theta)
            true_xy = world.landmarks[obs.landmark_id] - (x, y)
            truth = np.array([c * true_xy[0] + s * true_xy[1], -s * true_xy[0] + c * true_xy[1]])
            bearing, rng, covariance = bearing_range_covariance(obs.z, obs.R)
            errors.append((wrap_angle(bearing - np.arctan2(truth[1], truth[0])), rng - np.hypot(*truth)))
            stated.append((*np.diag(covariance), rng))
    stated = np.array(stated)
    beyond_range_noise = stated[:, 2] >= 0.2  # nearer, the bearing's variance is held up (the next-but-one test)
    np.testing.assert_allclose(stated[beyond_range_noise, :2], np.tile([0.004, 0.04], (beyond_range_noise.sum(), 1)),
                               rtol=1e-9)
    assert np.all(stated[~beyond_range_noise, 0] > 0.004) and beyond_range_noise.mean() > 0.99
    np.testing.assert_allclose(np.std(errors, axis=0), [0.2 / np.sqrt(10), 0.2], rtol=0.05)
    csv = np.loadtxt(tmp_path / "world.landmarks.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, 1:], world.landmarks, atol=1e-5)


def test_a_misstated_log_states_its_scaled_noise(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=20, stated_noise_scale=0.2, steps=30), log)
    frames = list(LandmarkLogSource(log))
    assert len(frames) == 30
    seen = [o for f in frames for o in f.observations]
    assert seen and np.allclose(bearing_range_covariance(seen[0].z, seen[0].R)[2], np.diag([0.1, 1.0]) * 0.04 ** 2)
    cartesian = [o for f in LandmarkLogSource(log, landmark_noise="cartesian") for o in f.observations]
    assert np.allclose(cartesian[0].R, np.eye(2) * 0.04 ** 2)


def test_landmark_covariance_is_read_as_gtsam_load2d_reads_it(tmp_path: Path) -> None:
    """An isotropic LANDMARK covariance is load2D's bearing-range noise; any other is the x-y covariance."""
    import gtsam

    log = tmp_path / "log.txt"
    log.write_text("ODOMETRY 0 1 1 0 0 0.0001 0 0 4e-06 0 4e-06\nLANDMARK 1 5 10 2 0.4 0 0.4\nLANDMARK 1 6 10 2 0.5 0.1 0.3\n")
    isotropic, other = [o for f in LandmarkLogSource(log) for o in f.observations]
    graph, _ = gtsam.load2D(str(log))
    sigmas = next(graph.at(i) for i in range(graph.size())
                  if isinstance(graph.at(i), gtsam.BearingRangeFactor2D)).noiseModel().sigmas()
    np.testing.assert_allclose(bearing_range_covariance(isotropic.z, isotropic.R)[2], np.diag(np.square(sigmas)),
                               atol=1e-12)
    np.testing.assert_allclose(other.R, [[0.5, 0.1], [0.1, 0.3]])


def test_simulate_then_run_scores_against_the_truth(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    done = run_cli("simulate", "--landmarks", "60", "--seed", "2", "--out", str(log))
    assert done.returncode == 0, done.stderr
    done = run_cli("run", str(log), "--backend", "ekf", "--out", str(tmp_path / "runs"))
    assert done.returncode == 0, done.stderr
    accuracy = json.loads((tmp_path / "runs" / "latest" / "metrics.json").read_text())["accuracy"]
    assert accuracy["estimate"]["ratio_to_odometry"] < 0.5, accuracy["estimate"]
    assert 0.85 <= accuracy["consistency"]["nees_in_95_band"], accuracy["consistency"]
    refused = run_cli("simulate", "--landmarks", "60", "--world", "park", "--out", str(log))
    assert refused.returncode == 2 and "--world" in refused.stderr


def test_a_sighting_within_its_range_noise_of_the_sensor_claims_no_more_than_at_that_range(tmp_path: Path) -> None:
    """load2D's bearing noise across the ray shrinks with the range; within sigma_r of the sensor it is held at
    its value there, so a sighting 10 um off does not state 1e12 of information; farther off nothing changes."""
    log = tmp_path / "log.txt"
    log.write_text("ODOMETRY 0 1 1 0 0 0.0001 0 0 4e-06 0 4e-06\n"
                   "LANDMARK 1 5 0 0.00001 0.04 0 0.04\nLANDMARK 1 6 0.1 0.1 0.04 0 0.04\nLANDMARK 1 7 0 0.3 0.04 0 0.04\n")
    at_10um, at_14cm, at_30cm = [o for f in LandmarkLogSource(log) for o in f.observations]
    np.testing.assert_allclose(at_10um.R, np.diag([0.04 * 0.004, 0.04]), atol=1e-15)  # across the ray: x
    np.testing.assert_allclose(np.linalg.eigvalsh(at_14cm.R), [0.04 * 0.004, 0.04], rtol=1e-9)
    np.testing.assert_allclose(bearing_range_covariance(at_30cm.z, at_30cm.R)[2], np.diag([0.004, 0.04]), atol=1e-15)
