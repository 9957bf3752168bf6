"""Continuous-time registration of one sweep: its poses at the first and the last point, together.

A sweep is measured over 0.1 s; a sensor swung by hand turns up to 20 degrees within it, so the
sweep as measured is bent, and no single pose registers it. Without an IMU nothing measured that
turn, and a constant velocity guessed from keyframes half a second apart is no guess at all.
Following CT-ICP (Dellenbach et al., 2022), the pose at each point's time is interpolated between
a begin and an end pose, and both are fitted to the local map at once by Gauss-Newton on
point-to-plane residuals. KISS-ICP registers one pose only and exposes no correspondences, and
no library registers a sweep this way, so it is written here (numpy, pykdtree's k-d tree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import interpolate_pose, local_surfaces, rotation_matrix, rotation_vector
from pipeline.odometry.neighbours import NeighbourTree

_BINS = 256  # times the rotation is interpolated at (20 degrees over a sweep: 0.08 degrees apart)
_NEIGHBOURS = 6  # map points a correspondence's plane is fitted to


@dataclass
class SweepMotion:
    """The sensor's poses (map frame) at a sweep's first and last point."""

    begin: np.ndarray
    end: np.ndarray

    def poses_at(self, fractions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (N, 3, 3) and translations (N, 3) at ``fractions`` of the sweep (0 first point,
        1 last): the rotation turned at a constant rate, the translation moved evenly."""
        turn = rotation_vector(self.begin[:3, :3].T @ self.end[:3, :3])
        levels = np.linspace(0.0, 1.0, _BINS)
        rotations = self.begin[:3, :3] @ rotation_matrix(levels[:, None] * turn)
        bins = np.rint(np.clip(fractions, 0.0, 1.0) * (_BINS - 1)).astype(np.int64)
        translations = (1.0 - fractions)[:, None] * self.begin[:3, 3] + fractions[:, None] * self.end[:3, 3]
        return rotations[bins], translations

    def at(self, fraction: float) -> np.ndarray:
        """The pose at ``fraction`` of the sweep."""
        return interpolate_pose(self.begin, self.end, float(np.clip(fraction, 0.0, 1.0)))

    def to_map(self, points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
        """``points`` (sensor frame, each at its own time) in the map frame."""
        R, t = self.poses_at(fractions)
        return np.einsum("nij,nj->ni", R, points) + t

    def deskewed(self, points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
        """``points`` moved to the sensor frame at the sweep's last point."""
        world = self.to_map(points, fractions)
        return (world - self.end[:3, 3]) @ self.end[:3, :3]


def _perturbed(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``T`` moved by ``delta`` (translation, rotation vector) on the left, in the map frame."""
    R = rotation_matrix(delta[3:])
    moved = np.eye(4)
    moved[:3, :3] = R @ T[:3, :3]
    moved[:3, 3] = R @ T[:3, 3] + delta[:3]
    return moved


def register_sweep(points: np.ndarray, fractions: np.ndarray, start: SweepMotion, map_points: np.ndarray,
                   max_distance: float, kernel: float, iterations: int = 20, tolerance: float = 1e-4,
                   coarse: float = 3.0) -> SweepMotion:
    """The begin and end poses that fit ``points`` (sensor frame, at ``fractions`` of the sweep) to
    the planes of ``map_points``, from ``start``.

    Each point's pose is the interpolation at its time; a motion of the begin pose moves it by
    (1 - fraction) of that motion, one of the end pose by fraction of it, which gives the 12
    columns of the Jacobian. Correspondences farther than ``max_distance`` are dropped, the rest
    weighed by a Geman-McClure kernel of scale ``kernel`` (KISS-ICP's kernel and threshold). A first
    pass at ``coarse`` times both lets the points of the sweep's far end, which a rigid start
    places farthest off, pull the pose there.
    """
    tree = NeighbourTree(map_points)
    motion = SweepMotion(start.begin.copy(), start.end.copy())
    for scale in (coarse, 1.0):
        motion = _gauss_newton(points, fractions, motion, tree, scale * max_distance, scale * kernel, iterations, tolerance)
    return motion


def _gauss_newton(points: np.ndarray, fractions: np.ndarray, motion: SweepMotion, tree: NeighbourTree, max_distance: float,
                  kernel: float, iterations: int, tolerance: float) -> SweepMotion:
    """Gauss-Newton steps of ``register_sweep`` at one correspondence distance and kernel."""
    map_points = tree.data
    k = min(_NEIGHBOURS, len(map_points))
    for _ in range(iterations):
        world = motion.to_map(points, fractions)
        distances, neighbours = tree.query(world, k=k)
        matched = distances[:, 0] < max_distance
        if matched.sum() < 12:
            break
        near = map_points[neighbours[matched]]
        normals = local_surfaces(near)[1]
        w, a = world[matched], fractions[matched]
        residuals = np.einsum("ni,ni->n", w - near[:, 0], normals)
        J = np.hstack((normals, np.cross(w, normals)))  # d(n . (w - q)) / d(translation, rotation) on the left
        J12 = np.hstack(((1.0 - a)[:, None] * J, a[:, None] * J))
        weights = (kernel**2 / (kernel**2 + residuals**2)) ** 2
        H = J12.T @ (weights[:, None] * J12)
        H += 1e-9 * np.trace(H) * np.eye(12)  # keeps the solve defined in a scene that constrains little
        delta = np.linalg.solve(H, -J12.T @ (weights * residuals))
        motion = SweepMotion(_perturbed(motion.begin, delta[:6]), _perturbed(motion.end, delta[6:]))
        if np.linalg.norm(delta) < tolerance:
            break
    return motion
