"""Correlative scan matching with branch and bound: it finds the pose, and it is exact (the same
best score as trying every pose of the window)."""

from __future__ import annotations

import numpy as np
import pytest

from backends.correlative import LikelihoodGrid
from pipeline.geometry import planar_between, planar_transform


def room(rng: np.random.Generator) -> np.ndarray:
    """Points on the walls of a 10 m x 6 m room with a pillar and a cabinet."""
    t = rng.random(3000)
    walls = [((0, 0), (10, 0)), ((10, 0), (10, 6)), ((10, 6), (0, 6)), ((0, 6), (0, 0)),
             ((3, 3), (4, 3)), ((4, 3), (4, 3.6)), ((7, 5), (7, 6)), ((7, 5), (8.5, 5))]
    segments = np.array(walls, dtype=float)[rng.integers(0, len(walls), len(t))]
    return segments[:, 0] + (segments[:, 1] - segments[:, 0]) * t[:, None]


def scan_from(points: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The points as seen from ``pose`` (in its frame), with 1 cm noise, every third."""
    local = planar_transform(planar_between(pose, np.zeros(3)), points)
    return local[::3] + rng.normal(0.0, 0.01, (len(local[::3]), 2))


@pytest.mark.parametrize("offset", [(0.6, -0.4, 8.0), (-0.9, 0.7, -12.0)])
def test_finds_the_pose_from_an_offset_guess(offset: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(1)
    walls = room(rng)
    grid = LikelihoodGrid(walls, 0.05, 0.05, 8)
    true = np.array([4.0, 2.0, 0.4])
    guess = true + np.array([offset[0], offset[1], np.deg2rad(offset[2])])
    found = grid.match(scan_from(walls, true, rng), guess, 1.0, np.deg2rad(15.0), 0.3)
    assert found is not None and found.score > 0.6
    error = planar_between(true, found.pose)
    assert np.hypot(error[0], error[1]) <= 0.08 and abs(error[2]) <= np.deg2rad(0.6)


def test_branch_and_bound_is_as_good_as_every_pose() -> None:
    rng = np.random.default_rng(2)
    walls = room(rng)
    grid = LikelihoodGrid(walls, 0.05, 0.05, 4)
    scan = scan_from(walls, np.array([6.0, 3.0, -0.3]), rng)[::4]
    guess = np.array([6.2, 2.9, -0.25])
    found = grid.match(scan, guess, 0.3, np.deg2rad(4.0), 0.0)
    assert found is not None
    best = 0.0
    reach = float(np.percentile(np.linalg.norm(scan, axis=1), 90))
    step = float(np.clip(0.05 / reach, np.deg2rad(0.1), np.deg2rad(1.0)))
    for heading in guess[2] + np.arange(-np.deg2rad(4.0), np.deg2rad(4.0) + step / 2, step):
        for dx in np.arange(-6, 7) * 0.05:
            for dy in np.arange(-6, 7) * 0.05:
                best = max(best, grid.score(planar_transform(np.array([guess[0] + dx, guess[1] + dy, heading]), scan)))
    assert found.score == pytest.approx(best, abs=1e-12)


def test_a_scan_of_elsewhere_is_no_match() -> None:
    rng = np.random.default_rng(3)
    grid = LikelihoodGrid(room(rng), 0.05, 0.05, 8)
    angles = rng.uniform(0, 2 * np.pi, 300)
    circle = np.column_stack((2.5 * np.cos(angles), 2.5 * np.sin(angles)))  # a round room the map does not have
    assert grid.match(circle, np.array([5.0, 3.0, 0.0]), 1.0, np.deg2rad(10.0), 0.6) is None
