"""FastSLAM 2.0 and 1.0 on a simulated landmark loop, and on Victoria Park through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backends.config import FastSlamConfig
from backends.fastslam import FastSlamBackend
from tests.backends.landmark_sim import circle_world, feed, scored
from tests.conftest import run_cli, shared_file


def _backend(known: bool, **options: object) -> FastSlamBackend:
    config = FastSlamConfig(association="known" if known else "unknown", control_covariance_scale=1.0,
                            view_range_m=15.0, view_fov_deg=180.0, **options)  # type: ignore[arg-type]
    return FastSlamBackend(config, known)


@pytest.mark.parametrize("version, largest_rmse_m", [(2, 0.6), (1, 1.5)])
def test_known_ids_map_a_loop(version: int, largest_rmse_m: float) -> None:
    """Two loops among 60 trees (59 ever seen), 100 particles: the path within a few decimetres
    (0.41 m RMS for 2.0, where the odometry is 34 m off)."""
    frames, world = circle_world(600)
    estimate = feed(_backend(True, version=version), frames)
    figures = scored(frames, estimate)
    assert figures["estimate"]["rmse_m"] < largest_rmse_m, figures["estimate"]
    assert len(estimate.landmarks) == 59
    errors = [np.hypot(lm["x"] - world[lm["log_id"]][0], lm["y"] - world[lm["log_id"]][1]) for lm in estimate.landmarks]
    assert np.sqrt(np.mean(np.square(errors))) < largest_rmse_m
    assert estimate.metrics["mode"] == f"fastslam_{version}" and estimate.metrics["resamples"] > 0


def test_hidden_ids_are_recovered_per_particle() -> None:
    frames, _ = circle_world(600)
    estimate = feed(_backend(False), frames, hide=True)
    association = scored(frames, estimate)["association"]
    assert association["precision"] >= 0.99 and association["recall"] >= 0.97, association
    assert len([lm for lm in estimate.landmarks if lm["confirmed"]]) == association["true_landmarks"]


def test_a_spurious_landmark_dies_in_its_particles() -> None:
    """One clutter point seen once, then expected in view for many scans: no particle keeps it."""
    frames, _ = circle_world(200, clutter=[(20, np.array([6.0, 0.5]))])
    backend = _backend(False)
    estimate = feed(backend, frames, hide=True)
    clutter = {(f.index, i) for f in frames for i, o in enumerate(f.observations) if o.landmark_id == -1}
    assert clutter and all(slot is None for f, i, slot in estimate.decisions if (f, i) in clutter)
    assert scored(frames, estimate)["association"]["precision"] >= 0.99


def test_the_same_seed_gives_the_same_run() -> None:
    frames, _ = circle_world(100)
    first, second = (feed(_backend(True, seed=3), frames) for _ in range(2))
    assert np.array_equal(np.array([p.pose for p in first.trajectory]), np.array([p.pose for p in second.trajectory]))


def test_victoria_park_runs_as_a_backend(tmp_path: Path) -> None:
    log = shared_file("victoria-park/victoria_park.txt")
    done = run_cli("run", str(log), "--backend", "fastslam", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    folder = (tmp_path / "latest").resolve()
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["frames"] == 6969 and metrics["estimator"]["landmarks"] == 151
    assert metrics["estimator"]["noise_scales"]["control"] > 1  # the file understates its odometry's noise
    landmarks = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    assert all(lm["cov_xx"] > 0 and lm["cov_yy"] > 0 for lm in landmarks)
    assert len(np.loadtxt(folder / "trajectory.tum")) == 6969
