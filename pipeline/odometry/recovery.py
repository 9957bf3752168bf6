"""Global registration for a lost frame: FPFH features matched by RANSAC (Open3D), no initial guess.

Local ICP needs a start within its correspondence distance; a sensor swung 45 degrees between two
frames starts far outside it. FPFH descriptors match surfaces by their local shape wherever they
are, and RANSAC over those matches finds the motion, which ICP then refines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    hypotheses on several threads, so a run may differ from the last (the no-IMU handheld walk: ATE
    0.70% in one run, 5.1% in another). Open3D's fast global registration is repeatable on one pair,
    but the walk still varied with it (KISS-ICP's reductions run on several threads too) and did worse."""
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
