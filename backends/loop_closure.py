"""Loop closure for LiDAR logs: place candidates from Scan Context and from the estimate, verified
by ICP.

Scan Context (Kim and Kim, IROS 2018) bins a sweep around the sensor into rings and sectors and
keeps the highest point per bin; its ring means do not change with heading (a fast first search),
and the best column shift between two descriptors gives the heading between the places. Neither
Open3D nor KISS-ICP has a place descriptor, so it is written here (vectorized: every shift at once).
Candidates also come from landmarks seen again (the keyframe that first saw them) and from the
current estimate (an old keyframe near where the robot now thinks it is). Each candidate is verified
by Open3D's point-to-plane ICP from the candidate's guess and kept only when enough of the sweep
overlaps the old one and the residual is small.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from backends.config import LoopClosureConfig
from pipeline.geometry import adjoint, invert_pose, planar_pose


def scan_context(points: np.ndarray, config: LoopClosureConfig) -> np.ndarray:
    """The (rings, sectors) descriptor of a cloud in its base frame: the height of the highest point
    per bin above the sweep's lowest, 0 where a bin is empty."""
    r = np.hypot(points[:, 0], points[:, 1])
    keep = (r < config.max_range_m) & (r > 0.5)
    p, r = points[keep], r[keep]
    ring = np.minimum((r / config.max_range_m * config.rings).astype(np.int64), config.rings - 1)
    angle = np.arctan2(p[:, 1], p[:, 0]) + np.pi
    sector = np.minimum((angle / (2 * np.pi) * config.sectors).astype(np.int64), config.sectors - 1)
    height = p[:, 2] - (p[:, 2].min() if len(p) else 0.0) + 1e-3  # > 0 so a filled bin is never "empty"
    descriptor = np.zeros(config.rings * config.sectors)
    np.maximum.at(descriptor, ring * config.sectors + sector, height)
    return descriptor.reshape(config.rings, config.sectors)


def descriptor_distance(query: np.ndarray, candidate: np.ndarray) -> tuple[float, int]:
    """Scan Context distance (1 - the mean cosine of the columns both fill) at the best column shift,
    and that shift (sectors the candidate's sweep is turned by)."""
    sectors = query.shape[1]
    shifted = np.stack([np.roll(candidate, s, axis=1) for s in range(sectors)])  # (shift, ring, sector)
    dot = (shifted * query).sum(axis=1)
    norms = np.linalg.norm(shifted, axis=1) * np.linalg.norm(query, axis=0)
    both = norms > 0
    cosine = np.where(both, dot / np.where(both, norms, 1.0), 0.0)
    counts = both.sum(axis=1)
    distance = 1.0 - cosine.sum(axis=1) / np.maximum(counts, 1)
    distance[counts == 0] = 2.0
    best = int(distance.argmin())
    return float(distance[best]), best


@dataclass(frozen=True)
class LoopClosure:
    """``T_old_new``: the new keyframe's base in the old one's; ``covariance`` 6x6 in x, y, z, roll,
    pitch, yaw (a perturbation on the right); how it was found and how well ICP matched."""

    old: int
    new: int
    T_old_new: np.ndarray
    covariance: np.ndarray
    source: str  # "descriptor", "landmark" or "proximity"
    fitness: float
    rmse_m: float


def _cloud(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=20))
    return cloud


class LoopDetector:
    """Keeps the keyframes' descriptors and clouds; ``detect`` finds and verifies closures for a new one."""

    def __init__(self, config: LoopClosureConfig) -> None:
        self.config = config
        self.frames: list[int] = []  # the graph's frame index of each keyframe
        self.stamps: list[int] = []
        self.descriptors: list[np.ndarray] = []
        self.ring_keys: list[np.ndarray] = []
        self.clouds: list[o3d.geometry.PointCloud] = []
        self.travelled: list[float] = []
        self.candidates_tested = 0
        self.rejected = 0
        self.inconsistent = 0

    def __getstate__(self) -> dict:
        """Picklable state: Open3D's clouds as their points and normals."""
        state = dict(self.__dict__)
        state["clouds"] = [(np.asarray(c.points), np.asarray(c.normals)) for c in self.clouds]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.clouds = []
        for points, normals in state["clouds"]:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            cloud.normals = o3d.utility.Vector3dVector(normals)
            self.clouds.append(cloud)

    def add(self, frame: int, stamp_ns: int, points_base: np.ndarray, travelled_m: float) -> None:
        """Make a frame a keyframe (its deskewed points in its base frame, the path length so far)."""
        descriptor = scan_context(points_base, self.config)
        self.frames.append(frame)
        self.travelled.append(travelled_m)
        self.stamps.append(stamp_ns)
        self.descriptors.append(descriptor)
        self.ring_keys.append(descriptor.mean(axis=1))
        self.clouds.append(_cloud(points_base, self.config.voxel_m))

    def detect(self, positions: np.ndarray, T_world: list[np.ndarray], hints: AbstractSet[int] = frozenset()
               ) -> list[LoopClosure]:
        """Closures between the newest keyframe and old ones; ``positions`` (K, 2) and ``T_world``
        are the keyframes' current estimates, ``hints`` old keyframes that saw a landmark the newest
        sees again."""
        cfg = self.config
        new = len(self.frames) - 1
        old = np.flatnonzero(np.array(self.stamps[:new]) <= self.stamps[new] - cfg.min_separation_s * 1e9)
        if len(old) == 0:
            return []
        reach = cfg.search_radius_m + cfg.max_drift_fraction * (self.travelled[new] - np.array(self.travelled)[old])
        apart = np.linalg.norm(positions[old] - positions[new], axis=1)
        plausible = apart <= reach + 4 * cfg.max_correspondence_m  # beyond this no verified match could be consistent
        guesses: dict[int, tuple[np.ndarray, str]] = {}
        keys = np.array([self.ring_keys[i] for i in old])
        _, nearest = cKDTree(keys).query(self.ring_keys[new], k=min(cfg.ring_key_candidates, len(old)))
        scored = []
        for j in np.atleast_1d(nearest):
            if not plausible[j]:
                continue
            distance, shift = descriptor_distance(self.descriptors[new], self.descriptors[old[j]])
            if distance <= cfg.descriptor_threshold:
                scored.append((distance, int(old[j]), shift))
        for _, i, shift in sorted(scored)[:cfg.max_verified]:
            # the old sweep turned by `shift` sectors matches the new one: the new base is turned
            # by -shift sectors in the old base's frame
            guesses[i] = (planar_pose(0.0, 0.0, -2 * np.pi * shift / cfg.sectors), "descriptor")
        old_set = set(old.tolist())
        for i in sorted(hints):
            if len(guesses) < cfg.max_verified and i in old_set:
                guesses.setdefault(i, (invert_pose(T_world[i]) @ T_world[new], "landmark"))
        if cfg.search_radius_m > 0 and len(guesses) < cfg.max_verified:
            near = old[apart <= cfg.search_radius_m]
            for i in near[np.argsort(np.linalg.norm(positions[near] - positions[new], axis=1))]:
                if len(guesses) >= cfg.max_verified:
                    break
                guesses.setdefault(int(i), (invert_pose(T_world[i]) @ T_world[new], "proximity"))
        closures = [self._verify(i, new, guess, source) for i, (guess, source) in guesses.items()]
        return [c for c, i in zip(closures, guesses) if c is not None and self._consistent(c, i, new, T_world)]

    def _consistent(self, closure: LoopClosure, old: int, new: int, T_world: list[np.ndarray]) -> bool:
        """Whether the closure agrees with the estimate within what drift can explain."""
        estimated = invert_pose(T_world[old]) @ T_world[new]
        gap = np.linalg.norm(estimated[:3, 3] - closure.T_old_new[:3, 3])
        bound = self.config.search_radius_m + self.config.max_drift_fraction * (self.travelled[new] - self.travelled[old])
        if gap > bound:
            self.inconsistent += 1
            return False
        return True

    def _verify(self, old: int, new: int, guess: np.ndarray, source: str) -> LoopClosure | None:
        cfg = self.config
        self.candidates_tested += 1
        registration = o3d.pipelines.registration
        # Coarse to fine: a place descriptor gives the heading but not the offset (keyframes lie up
        # to half their spacing apart, the estimate's guess is off by the drift), so wide
        # correspondences first pull the clouds together, then the gate's own distance decides.
        T = guess
        for scale in (4.0, 2.0):
            T = registration.registration_icp(
                self.clouds[new], self.clouds[old], scale * cfg.max_correspondence_m, T,
                registration.TransformationEstimationPointToPlane(),
                registration.ICPConvergenceCriteria(max_iteration=20)).transformation
        result = registration.registration_icp(
            self.clouds[new], self.clouds[old], cfg.max_correspondence_m, T,
            registration.TransformationEstimationPointToPlane(), registration.ICPConvergenceCriteria(max_iteration=50))
        if result.fitness < cfg.min_fitness or result.inlier_rmse > cfg.max_rmse_m:
            self.rejected += 1
            return None
        T = np.asarray(result.transformation).copy()
        information = registration.get_information_matrix_from_point_clouds(
            self.clouds[new], self.clouds[old], cfg.max_correspondence_m, T)
        # Open3D orders the information (roll, pitch, yaw, x, y, z) of a left perturbation of T
        # in the old frame; re-express as a right perturbation in x, y, z, roll, pitch, yaw.
        covariance_left = np.linalg.inv(np.asarray(information) + np.eye(6) * 1e-6) * cfg.point_sigma_m ** 2
        order = np.array([3, 4, 5, 0, 1, 2])
        covariance_left = covariance_left[np.ix_(order, order)]
        adjoint_inverse = adjoint(invert_pose(T))
        covariance = adjoint_inverse @ covariance_left @ adjoint_inverse.T
        return LoopClosure(self.frames[old], self.frames[new], T, covariance, source, float(result.fitness),
                           float(result.inlier_rmse))


