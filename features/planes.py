"""Planes of 3D point clouds: ground, walls and facades.

Open3D's RANSAC (``segment_plane``) finds the planes one after another on a voxel-thinned cloud;
each is then refitted to its inliers by total least squares, which gives the plane's covariance
(the inverse Hessian of the point-to-plane distances in a minimal parametrization) that RANSAC does
not. A vertical plane is observed as its trace on the ground plane, like a 2D line: not a point
landmark, so the estimators do not take it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from features.base import ExtractorDefaults
from pipeline.errors import BadDataError
from pipeline.types import LandmarkObservation, PointCloud, SensorFrame, SensorKind


class PlaneConfig(BaseModel):
    """Plane segmentation of 3D clouds."""

    model_config = ConfigDict(extra="forbid")

    max_range_m: float = Field(40.0, gt=0, description="Only points nearer than this are searched")
    voxel_m: float = Field(0.5, gt=0, description="The cloud is thinned to one point per voxel of this size first")
    max_planes: int = Field(8, ge=1, description="Most planes per frame")
    distance_threshold_m: float = Field(0.1, gt=0, description="RANSAC inlier distance to a plane")
    min_points: int = Field(80, ge=3, description="Fewest (thinned) points of a plane")
    ransac_iterations: int = Field(150, ge=10, description="RANSAC iterations per plane")
    point_sigma_m: float = Field(0.03, gt=0, description="Standard deviation of a point's distance to its plane")
    max_wall_tilt_deg: float = Field(10.0, ge=0, description="A plane this close to vertical is a wall (observed in 2D)")


@dataclass(frozen=True)
class Plane:
    """n·x = d in the base frame (|n| = 1, d ≥ 0); ``covariance`` is that of (a, b, d), a and b the
    small rotations of n about the two axes ``tangents`` (2, 3) orthogonal to it."""

    normal: np.ndarray
    offset: float
    covariance: np.ndarray
    tangents: np.ndarray
    points: int
    centroid: np.ndarray

    def tilt_deg(self) -> float:
        """Angle between the plane and the vertical."""
        return float(np.degrees(np.arcsin(min(abs(self.normal[2]), 1.0))))


def fit_plane(points: np.ndarray, point_sigma: float) -> Plane:
    """The total-least-squares plane through ``points`` and its covariance."""
    centroid = points.mean(axis=0)
    centred = points - centroid
    _, vectors = np.linalg.eigh(centred.T @ centred)
    normal = vectors[:, 0]
    offset = float(normal @ centroid)
    if offset < 0:
        normal, offset = -normal, -offset
    tangents = np.array([vectors[:, 1], vectors[:, 2]])
    # d(n·x - d)/d(a, b, d) with n perturbed by a t1 + b t2: (t1·x, t2·x, -1)
    J = np.column_stack((points @ tangents[0], points @ tangents[1], -np.ones(len(points))))
    covariance = np.linalg.inv(J.T @ J) * point_sigma ** 2
    return Plane(normal, offset, covariance, tangents, len(points), centroid)


def segment_planes(points: np.ndarray, config: PlaneConfig) -> list[Plane]:
    """Planes of a cloud (base frame), largest first."""
    import open3d as o3d  # here, not at the top: every command reads this module's config, open3d takes 0.6 s to load
    near = points[np.hypot(points[:, 0], points[:, 1]) <= config.max_range_m]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near.astype(np.float64)))
    cloud = cloud.voxel_down_sample(config.voxel_m)
    planes = []
    o3d.utility.random.seed(0)  # the same planes from the same cloud, run after run
    for _ in range(config.max_planes):
        if len(cloud.points) < config.min_points:
            break
        _, inliers = cloud.segment_plane(config.distance_threshold_m, 3, config.ransac_iterations)
        if len(inliers) < config.min_points:
            break
        planes.append(fit_plane(np.asarray(cloud.points)[inliers], config.point_sigma_m))
        cloud = cloud.select_by_index(inliers, invert=True)
    return planes


class PlaneExtractor(ExtractorDefaults):
    """Planes of 3D clouds; observations are the walls' traces on the ground plane (foot points)."""

    name = "planes"
    kinds = (SensorKind.LIDAR,)
    point_landmarks = False

    def __init__(self, config: PlaneConfig) -> None:
        self.config = config

    def planes(self, frame: SensorFrame) -> list[Plane]:
        cloud = frame.data
        if not isinstance(cloud, PointCloud):
            raise BadDataError(f"{frame.topic} frame {frame.index}: planes are found in point clouds")
        T = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
        points = cloud.points_xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        return segment_planes(points[np.isfinite(points).all(axis=1)], self.config)

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        observations = []
        for plane in self.planes(frame):
            if plane.tilt_deg() > self.config.max_wall_tilt_deg:
                continue
            horizontal = plane.normal[:2] / np.linalg.norm(plane.normal[:2])
            rho = plane.offset / np.linalg.norm(plane.normal[:2])
            # The foot point rho n of the trace: its covariance from the plane's, to first order,
            # through the in-plane rotation (the tangent nearest the horizontal) and the offset.
            along = np.array([-horizontal[1], horizontal[0]])
            spin = np.abs(plane.tangents[:, :2] @ along).argmax()
            sign = np.sign(plane.tangents[spin, :2] @ along)
            variance_angle = plane.covariance[spin, spin]
            J = np.array([rho * along * sign, horizontal]).T  # d(foot)/d(angle, d)
            block = np.array([[variance_angle, plane.covariance[spin, 2]],
                              [plane.covariance[spin, 2], plane.covariance[2, 2]]])
            observations.append(LandmarkObservation(rho * horizontal, J @ block @ J.T + np.eye(2) * 1e-6))
        return observations
