"""Registration without a usable prediction: a search over the sensor's rotation, and for a lost
frame FPFH features matched by RANSAC (Open3D), no initial guess.

Local ICP needs a start within its correspondence distance; a sensor swung 45 degrees between two
frames starts far outside it. The heading search scores rotations of the last pose by the sweep's
overlap; FPFH descriptors match surfaces by their local shape wherever they are, and RANSAC over
those matches finds the motion. ICP refines either.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.geometry import rotation_matrix


@dataclass
class GlobalMatch:
    """A global registration's result: T_target_source and the share of source points it explains."""

    T: np.ndarray
    fitness: float
    correspondences: int


def _features(points: np.ndarray, voxel_m: float):  # noqa: ANN202  (Open3D types)
    import open3d as o3d  # only here: recovery is rare, and importing Open3D costs half a second

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_m)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_m, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_m, max_nn=100))
    return cloud, fpfh


def global_registration(source: np.ndarray, target: np.ndarray, voxel_m: float, iterations: int = 100_000,
                        seed: int = 0) -> GlobalMatch:
    """T_target_source from FPFH correspondences (mutual nearest in feature space) and RANSAC on
    three-point samples, pruned by edge-length and distance checks. Seeded, but Open3D draws the
    hypotheses on several threads, so a run may differ from the last (the no-IMU handheld walk, before
    the heading search re-predicted its frames: ATE 0.70% in one run, 5.1% in another). Open3D's fast
    global registration is repeatable on one pair, but the walk still varied with it (KISS-ICP's
    reductions run on several threads too) and did worse."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    source_cloud, source_features = _features(source, voxel_m)
    target_cloud, target_features = _features(target, voxel_m)
    distance = 1.5 * voxel_m
    result = registration.registration_ransac_based_on_feature_matching(
        source_cloud, target_cloud, source_features, target_features, True, distance,
        registration.TransformationEstimationPointToPoint(False), 3,
        [registration.CorrespondenceCheckerBasedOnEdgeLength(0.9), registration.CorrespondenceCheckerBasedOnDistance(distance)],
        registration.RANSACConvergenceCriteria(iterations, 0.999))
    return GlobalMatch(np.asarray(result.transformation).copy(), float(result.fitness), len(result.correspondence_set))


def heading_search(source: np.ndarray, overlap: Callable[[np.ndarray], np.ndarray], center: np.ndarray,
                   sample: int = 500) -> tuple[np.ndarray, float]:
    """The pose ``center`` turned by the rotation at which the sweep overlaps the previous one most,
    and that overlap (the share of a strided sample of ``source``): every 5 degrees of heading about
    the sensor's up axis, then pitch and roll within 15 degrees every 2.5, then the heading again
    within 5 degrees every 1.

    A sensor swung by hand turns mostly about its vertical, by up to 96 degrees between keyframes
    2 Hz apart on the simulated walk (pitch and roll up to 15), where the constant-velocity
    prediction doubles the error of each swing that reverses. ``overlap`` maps (K, 3) map-frame
    points to a boolean per point; each stage is one k-d tree query for all its rotations.
    Deterministic, unlike RANSAC, and cheaper: 0.03 s on the real scan pair turned 45 degrees, a third
    of RANSAC's there."""
    points = source if len(source) <= sample else source[:: len(source) // sample]
    T, share = center, 0.0
    for axis, angles_deg in ((2, np.arange(-180.0, 180.0, 5.0)), (1, np.arange(-15.0, 15.1, 2.5)),
                             (0, np.arange(-15.0, 15.1, 2.5)), (2, np.arange(-5.0, 5.1, 1.0))):
        T, share = _best_turn(points, overlap, T, rotation_matrix(np.radians(angles_deg)[:, None] * np.eye(3)[axis]))
    return T, share


def _best_turn(points: np.ndarray, overlap: Callable[[np.ndarray], np.ndarray], center: np.ndarray,
               turns: np.ndarray) -> tuple[np.ndarray, float]:
    """``center`` turned (in the sensor frame) by the one of ``turns`` (A, 3, 3) that overlaps most."""
    rotations = center[:3, :3] @ turns
    moved = np.einsum("aij,nj->ani", rotations, points) + center[:3, 3]
    shares = overlap(moved.reshape(-1, 3)).reshape(len(turns), -1).mean(axis=1)
    best = int(np.argmax(shares))
    T = center.copy()
    T[:3, :3] = rotations[best]
    return T, float(shares[best])
