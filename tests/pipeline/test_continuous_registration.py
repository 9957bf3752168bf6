"""The continuous-time registration: a sweep bent by a turn within it, fitted back to its scene."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.odometry.continuous import SweepMotion, register_sweep


def _pose(yaw_deg: float, pitch_deg: float, translation: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZY", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    T[:3, 3] = translation
    return T


def _courtyard(rng: np.random.Generator) -> np.ndarray:
    """Four walls, the ground and a few pillars: surfaces that constrain every motion."""
    n = 6000
    walls = [np.column_stack((rng.uniform(-20, 20, n), np.full(n, side), rng.uniform(-1.5, 5, n))) for side in (-12, 15)]
    walls += [np.column_stack((np.full(n, side), rng.uniform(-12, 15, n), rng.uniform(-1.5, 5, n))) for side in (-20, 18)]
    ground = np.column_stack((rng.uniform(-20, 18, (3 * n, 2)), np.full(3 * n, -1.5)))
    centres, which, around = rng.uniform(-8, 8, (8, 2)), rng.integers(0, 8, n), rng.uniform(0, 2 * np.pi, n)
    pillars = np.column_stack((centres[which] + 0.4 * np.column_stack((np.cos(around), np.sin(around))), rng.uniform(-1.5, 4, n)))
    return np.vstack((*walls, ground, pillars))


def _sweep(scene: np.ndarray, truth: SweepMotion) -> tuple[np.ndarray, np.ndarray]:
    """The scene as a spinning sensor measures it while moving: each point at the time the beam
    passes its azimuth, in the sensor frame of that time."""
    seen = (scene - truth.begin[:3, 3]) @ truth.begin[:3, :3]
    fractions = (np.arctan2(seen[:, 1], seen[:, 0]) + np.pi) / (2 * np.pi)
    R, t = truth.poses_at(fractions)
    return np.einsum("nji,nj->ni", R, scene - t), fractions


def test_a_sweep_turned_20_degrees_within_it_is_fitted_back_to_its_begin_and_end() -> None:
    rng = np.random.default_rng(3)
    scene = _courtyard(rng)
    truth = SweepMotion(_pose(5, 0, (0.0, 0.0, 0.0)), _pose(25, 3, (0.15, 0.05, 0.0)))
    points, fractions = _sweep(scene[::4], truth)
    # Registered as one rigid cloud the sweep sits somewhere in between; start both poses there.
    rigid = _pose(15, 1.5, (0.07, 0.02, 0.0))
    fitted = register_sweep(points, fractions, SweepMotion(rigid, rigid), scene, max_distance=1.5, kernel=0.5)
    for got, want in ((fitted.begin, truth.begin), (fitted.end, truth.end)):
        # Measured: both within 3e-6 degrees and 1e-6 m on the noise-free scene (as one rigid cloud the
        # sweep's points sit 3.4 m RMS from where they belong).
        assert np.degrees(Rotation.from_matrix(want[:3, :3].T @ got[:3, :3]).magnitude()) < 0.05
        assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 0.005
    deskewed = fitted.deskewed(points, fractions)  # in the sensor frame at the sweep's last point
    at_end = (scene[::4] - truth.end[:3, 3]) @ truth.end[:3, :3]
    assert np.sqrt(np.mean(np.sum((deskewed - at_end) ** 2, axis=1))) < 0.01


def test_the_interpolated_pose_runs_from_begin_to_end() -> None:
    motion = SweepMotion(_pose(0, 0, (0.0, 0.0, 0.0)), _pose(20, 0, (1.0, 0.0, 0.0)))
    assert np.allclose(motion.at(0.0), motion.begin) and np.allclose(motion.at(1.0), motion.end, atol=1e-12)
    half = motion.at(0.5)
    assert np.isclose(np.degrees(Rotation.from_matrix(half[:3, :3]).magnitude()), 10.0, atol=0.05)
    assert np.allclose(half[:3, 3], [0.5, 0.0, 0.0])
