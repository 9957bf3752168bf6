"""Per-frame checks of a LiDAR registration: is the frame lost, and which directions are unconstrained.

KISS-ICP accepts whatever its ICP converges to. A frame is judged lost here when the registered
sweep does not overlap the previous one, when too few of its points find a partner, when the
registration moved the prediction much farther than the adaptive threshold expects, or when it
disagrees with an IMU or wheel prediction. Degeneracy follows Zhang, Kaess and Singh (ICRA 2016,
"On degeneracy of optimization-based state estimation problems"): eigen-directions of the
registration's information matrix with small eigenvalues are unconstrained; the correction along
them is dropped (the prediction stands: their solution remapping) and the covariance there is
inflated. The eigenvalues are taken against the points' displacement metric, so one threshold
serves translations and rotations alike.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import invert_pose, local_surfaces, rotation_angle, rotation_matrix, rotation_vector, skew
from pipeline.odometry.config import RobustnessConfig
from pipeline.odometry.neighbours import NeighbourTree

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
_ONE_RING_RAD = np.radians(0.1)  # neighbours whose elevations from the sensor span less come from one ring
_NORMALS_AGREE = np.cos(np.radians(5.0))  # a surface's normal from 6 and from 12 neighbours agree this well


@dataclass
class FrameCheck:
    """What the checks found on one frame; ``reasons`` is empty when the frame is healthy."""

    fitness: float  # share of the registered points within the overlap distance of the previous sweep
    inliers: int  # how many points that is
    correction_m: float  # how far the registration moved the prediction (KISS-ICP's model deviation)
    disagreement_deg: float | None  # rotation between the registration and an IMU or wheel prediction
    reasons: list[str] = field(default_factory=list)

    @property
    def lost(self) -> bool:
        return bool(self.reasons)


def model_deviation(delta: np.ndarray, max_range: float) -> float:
    """KISS-ICP's measure of a motion, in metres: translation plus the arc the rotation sweeps at max range."""
    angle = rotation_angle(delta[:3, :3])
    return float(np.linalg.norm(delta[:3, 3]) + 2 * max_range * np.sin(angle / 2))


class FailureDetector:
    """Judges each registration against the previous sweep (its k-d tree in its sensor frame, and its pose)."""

    def __init__(self, config: RobustnessConfig, voxel_size: float, max_range: float) -> None:
        self.config = config
        self.overlap_m = config.overlap_voxels * voxel_size
        self.max_range = max_range
        self._previous: NeighbourTree | None = None
        self._previous_pose = np.eye(4)

    def remember(self, tree: NeighbourTree, pose: np.ndarray) -> None:
        """Keep a sweep (the k-d tree of its points in its sensor frame, at ``pose``) as the next reference."""
        self._previous, self._previous_pose = tree, pose

    def previous_points_map(self) -> np.ndarray:
        """The reference sweep's points in the map frame."""
        points = self._previous.data if self._previous is not None else np.zeros((0, 3))
        return points @ self._previous_pose[:3, :3].T + self._previous_pose[:3, 3]

    def overlaps(self, points_map: np.ndarray) -> np.ndarray:
        """Per point of ``points_map``: within the overlap distance of the previous sweep."""
        if self._previous is None:
            return np.ones(len(points_map), dtype=bool)
        R, t = self._previous_pose[:3, :3], self._previous_pose[:3, 3]
        distances, _ = self._previous.query((points_map - t) @ R, distance_upper_bound=self.overlap_m)
        return np.isfinite(distances)

    def fitness(self, points_map: np.ndarray) -> tuple[float, int]:
        """Share and count of ``points_map`` within the overlap distance of the previous sweep."""
        if self._previous is None or len(points_map) == 0:
            return 1.0, len(points_map)
        inliers = int(np.count_nonzero(self.overlaps(points_map)))
        return inliers / len(points_map), inliers

    def check(self, source: np.ndarray, pose: np.ndarray, initial: np.ndarray, threshold: float,
              predicted_by_sensor: bool) -> FrameCheck:
        """The checks on ``source`` (sensor frame) registered at ``pose`` from the prediction ``initial``."""
        c = self.config
        fitness, inliers = self.fitness(source @ pose[:3, :3].T + pose[:3, 3])
        correction = invert_pose(initial) @ pose
        deviation = model_deviation(correction, self.max_range)
        disagreement = float(np.degrees(rotation_angle(correction[:3, :3]))) if predicted_by_sensor else None
        check = FrameCheck(fitness, inliers, deviation, disagreement)
        if fitness < c.min_fitness:
            check.reasons.append("low overlap")
        if inliers < c.min_inliers:
            check.reasons.append("few correspondences")
        if deviation > c.max_threshold_jump * threshold:
            check.reasons.append("threshold jump")
        if disagreement is not None and disagreement > c.max_disagreement_deg:
            check.reasons.append("disagrees with the prediction")
        return check


@dataclass
class RobustnessReport:
    """Lost, recovered and degenerate frames of a run (indices), and why frames were judged lost."""

    lost: list[int] = field(default_factory=list)  # judged lost and not recovered
    recovered: list[int] = field(default_factory=list)  # judged lost, then re-registered globally
    searched: list[int] = field(default_factory=list)  # the prediction replaced by the heading search's
    degenerate: list[int] = field(default_factory=list)
    degenerate_axes: Counter = field(default_factory=Counter)  # the dominant axis of each unconstrained direction
    reasons: Counter = field(default_factory=Counter)
    fitness: list[float] = field(default_factory=list)

    def metrics(self) -> dict:
        fitness = np.array(self.fitness) if self.fitness else np.ones(1)
        return {"lost_frames": len(self.lost), "lost_frame_indices": self.lost,
                "recovered_frames": len(self.recovered), "recovered_frame_indices": self.recovered,
                "searched_frames": len(self.searched), "searched_frame_indices": self.searched,
                "lost_reasons": dict(self.reasons), "degenerate_frames": len(self.degenerate),
                "degenerate_frame_indices": self.degenerate, "degenerate_axes": dict(self.degenerate_axes),
                "fitness_min": float(fitness.min()), "fitness_median": float(np.median(fitness))}


def surface_observability(points: np.ndarray, dense: NeighbourTree, radius: float,
                          planarity: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The mean point-to-plane information per point H and the mean squared displacement metric M
    (d = t + w x p, so v^T M v is the mean squared distance a motion v moves the points) of those
    ``points`` (in the sensor frame) whose 12 nearest neighbours in the ``dense`` cloud's tree lie
    within ``radius`` and on a surface: smallest spread below ``planarity`` of the middle one, the
    middle at least a tenth of the largest (not a line), the normals of the 6 and of the 12 nearest
    within 5 degrees (a trunk's curve passes, a corner does not), and from more than one scan ring
    (their elevations differ: one ring bending from a floor up a wall is flat across the ring and its
    "normal" points along the hallway). Sparse far
    neighbourhoods and such arcs give normals that see motions no surface constrains: in a bare
    hallway 1% of such points make sliding along it look observed."""
    distances, neighbours = dense.query(points, k=min(12, dense.n))
    near = dense.data[neighbours]
    spreads, surface_normals = local_surfaces(near)
    elevation = np.arctan2(near[..., 2], np.hypot(near[..., 0], near[..., 1]))
    agree = np.abs(np.einsum("ni,ni->n", local_surfaces(near[:, :6])[1], surface_normals)) > _NORMALS_AGREE
    planar = (spreads[:, 0] < planarity * spreads[:, 1]) & (spreads[:, 1] > 0.1 * spreads[:, 2]) & (
        distances[:, -1] < radius) & (np.ptp(elevation, axis=1) > _ONE_RING_RAD) & agree
    if planar.sum() < 6:
        planar[:] = True
    flat, normals = points[planar], surface_normals[planar]
    J = np.hstack((normals, np.cross(flat, normals)))
    mean = flat.mean(axis=0)
    second = (flat**2).sum() / len(flat) * np.eye(3) - flat.T @ flat / len(flat)
    return J.T @ J / len(flat), np.block([[np.eye(3), -skew(mean)], [skew(mean), second]])


@dataclass
class Degeneracy:
    """The registration's motions ranked by how much of the points' displacement the surfaces see.

    Generalized eigenvectors of the mean point-to-plane information H against the mean displacement
    metric M: a motion v moves the points by sqrt(v^T M v) on average and changes their residuals by
    sqrt(v^T H v), so lambda = v^T H v / v^T M v is the share of a motion the data observe, the same
    for translations and rotations (sliding along a hallway: ~0; turning in it: ~0.5).
    """

    eigenvectors: np.ndarray  # (6, 6) columns, M-orthonormal (a unit vector moves the points 1 m RMS)
    observed: np.ndarray  # (6,) lambda, ascending
    metric: np.ndarray
    unconstrained: np.ndarray  # (6,) bool

    @classmethod
    def of(cls, points: np.ndarray, dense: NeighbourTree, radius: float, threshold: float) -> Degeneracy:
        """Of ``points`` on planar patches (within ``radius``) of the ``dense`` cloud they were sampled from."""
        information, metric = surface_observability(points, dense, radius)
        observed, vectors = _generalized_eigh(information, metric)
        return cls(vectors, observed, metric, observed < threshold)

    @property
    def any(self) -> bool:
        return bool(self.unconstrained.any())

    @property
    def weakest(self) -> float:
        return float(self.observed[0])

    def axes(self) -> list[str]:
        """The dominant axis (x, y, z, roll, pitch, yaw of the sensor) of each unconstrained direction."""
        return [AXES[int(np.argmax(np.abs(v)))] for v in self.eigenvectors[:, self.unconstrained].T]

    def keep_prediction(self, initial: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """``pose`` with the correction from ``initial`` removed along the unconstrained directions
        (solution remapping): there the data say nothing, so the prediction stands."""
        correction = invert_pose(initial) @ pose
        delta = np.concatenate((correction[:3, 3], rotation_vector(correction[:3, :3])))
        free = self.eigenvectors[:, self.unconstrained]
        delta = delta - free @ (free.T @ (self.metric @ delta))
        kept = np.eye(4)
        kept[:3, :3] = rotation_matrix(delta[3:])
        kept[:3, 3] = delta[:3]
        return initial @ kept

    def inflate(self, covariance: np.ndarray, sigma_m: float) -> np.ndarray:
        """``covariance`` (translation, rotation) plus ``sigma_m`` of RMS point displacement along each
        unconstrained direction."""
        free = self.eigenvectors[:, self.unconstrained]
        return covariance + sigma_m**2 * free @ free.T


def _generalized_eigh(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The eigenvalues (ascending) and B-orthonormal eigenvectors of A v = lambda B v, B positive
    definite, as scipy.linalg.eigh(A, B) gives them: through B's Cholesky factor with numpy (importing
    scipy.linalg costs the run's first frame a tenth of a second)."""
    L_inv = np.linalg.inv(np.linalg.cholesky(B))
    values, vectors = np.linalg.eigh(L_inv @ A @ L_inv.T)
    return values, L_inv.T @ vectors
