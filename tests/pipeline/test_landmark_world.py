"""Simulated landmark worlds in Victoria Park's text format, with their truth beside them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.conftest import run_cli


def test_the_log_reads_back_with_its_truth(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    world = simulate_landmark_world(LandmarkWorldConfig(landmarks=50, seed=1), log)
    frames = list(LandmarkLogSource(log))
    assert len(frames) == len(world.poses) and sum(len(f.observations) for f in frames) == world.sightings
    np.testing.assert_allclose(frames[0].ground_truth, [0.0, 0.0, 0.0], atol=1e-9)  # the log's own origin
    # Every sighting is its landmark seen from the true pose, within the stated noise (0.2 m: 5 sigma).
    for f in frames[:: max(1, len(frames) // 50)]:
        x, y, theta = f.ground_truth
        for obs in f.observations:
            c, s = np.cos(theta), np.sin(theta)
            true_xy = world.landmarks[obs.landmark_id] - (x, y)
            assert np.linalg.norm(obs.z - (c * true_xy[0] + s * true_xy[1], -s * true_xy[0] + c * true_xy[1])) < 1.0
            np.testing.assert_allclose(obs.R, np.eye(2) * 0.04)
    csv = np.loadtxt(tmp_path / "world.landmarks.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, 1:], world.landmarks, atol=1e-5)


def test_a_misstated_log_states_its_scaled_noise(tmp_path: Path) -> None:
    log = tmp_path / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=20, stated_noise_scale=0.2, steps=30), log)
    frames = list(LandmarkLogSource(log))
    assert len(frames) == 30
    seen = [o for f in frames for o in f.observations]
    assert seen and np.allclose(seen[0].R, np.eye(2) * (0.2 * 0.2) ** 2)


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
