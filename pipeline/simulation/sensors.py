"""Simulated sensors ray-cast in a world with Open3D's RaycastingScene, all vectorized.

Each function takes the true track, a time and the sensor's config and returns what the sensor
would publish: a PointCloud2-ready structured array, a LaserScan, images, IMU samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from pipeline.simulation.config import CameraConfig, ImuConfig, LaserConfig, LidarConfig
from pipeline.simulation.trajectory import PoseTrack
from pipeline.simulation.world import World

R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical axes in base axes
GRAVITY = np.array([0.0, 0.0, -9.81])
LIDAR_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4"),
                        ("ring", "<u2")])
# Per-material LiDAR reflectivity and camera colour (B, G, R).
_REFLECTIVITY = np.array([0.2, 0.5, 0.8, 0.3, 0.25, 0.9, 0.5, 0.4], np.float32)
_COLOUR_BGR = np.array([[70, 110, 90], [150, 160, 190], [200, 200, 200], [40, 70, 100], [40, 140, 60],
                        [60, 60, 200], [180, 190, 200], [220, 220, 220]], np.float32)


class Scene:
    """The world's mesh in a RaycastingScene, with each triangle's material."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(world.vertices), o3d.core.Tensor(world.triangles))
        self._materials = world.materials

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance to the first hit (inf for none), its material and its unit normal, per ray."""
        rays = np.concatenate((origins, directions), axis=-1).astype(np.float32).reshape(-1, 6)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        ids = hit["primitive_ids"].numpy()
        found = np.isfinite(t)
        material = np.zeros(len(t), np.uint8)
        material[found] = self._materials[ids[found]]
        return t, material, hit["primitive_normals"].numpy()

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from points to the nearest surface (for tests of the geometry)."""
        return self._scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def mount(xyz: tuple[float, float, float], R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = xyz
    return T


@dataclass
class LidarPattern:
    """Unit beam directions in the sensor frame and each column's time offset within the sweep."""

    directions: np.ndarray  # (beams, columns, 3)
    column_offsets_s: np.ndarray  # (columns,)

    @classmethod
    def of(cls, config: LidarConfig) -> LidarPattern:
        elevation = np.deg2rad(np.linspace(*config.vertical_fov_deg, config.beams))
        # The sweep starts behind the sensor and turns counter-clockwise.
        azimuth = -np.pi + 2 * np.pi * np.arange(config.columns) / config.columns
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        directions = np.stack((np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
        return cls(directions, np.arange(config.columns) / config.columns / config.rate_hz)


def lidar_sweep(scene: Scene, track: PoseTrack, t0: float, config: LidarConfig, pattern: LidarPattern,
                T_base_lidar: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One organized sweep (beams x columns, NaN where no return) starting at ``t0`` s."""
    times = t0 + (pattern.column_offsets_s if config.motion_distortion else np.zeros_like(pattern.column_offsets_s))
    R_base, p_base = track.at(times)
    R = R_base @ T_base_lidar[:3, :3]  # (columns, 3, 3) sensor attitude per column
    origins = p_base + R_base @ T_base_lidar[:3, 3]
    # Rotate each column's beams by that column's attitude: one batched (beams x 3) @ (3 x 3) per column.
    world_dirs = np.matmul(pattern.directions.transpose(1, 0, 2), R.transpose(0, 2, 1)).transpose(1, 0, 2)
    t, material, normals = scene.cast(np.broadcast_to(origins, world_dirs.shape), world_dirs)
    ranges = t + config.range_noise_m * rng.standard_normal(t.shape)
    lost = (rng.uniform(size=t.shape) < config.dropout) | ~np.isfinite(t) | (ranges < config.min_range_m) | (
        ranges > config.max_range_m)
    ranges[lost] = np.nan
    local = pattern.directions.reshape(-1, 3) * ranges[:, None]
    cosine = np.abs((normals * world_dirs.reshape(-1, 3)).sum(axis=1))
    points = np.zeros(len(ranges), LIDAR_DTYPE)
    points["x"], points["y"], points["z"] = local.T
    points["intensity"] = np.round(255 * _REFLECTIVITY[material] * cosine)
    column_ns = np.round(pattern.column_offsets_s * 1e9).astype(np.uint32)
    points["t"] = np.broadcast_to(column_ns, (config.beams, config.columns)).ravel()
    points["ring"] = np.repeat(np.arange(config.beams, dtype=np.uint16), config.columns)
    return points


def laser_scan_ranges(scene: Scene, track: PoseTrack, t0: float, config: LaserConfig, T_base_laser: np.ndarray,
                      rng: np.random.Generator) -> np.ndarray:
    """Ranges of one 360-degree planar scan from -pi, each beam cast at its own time (inf: no return)."""
    angles = -np.pi + 2 * np.pi * np.arange(config.beams) / config.beams
    times = t0 + np.arange(config.beams) / config.beams / config.rate_hz
    R_base, p_base = track.at(times)
    R = R_base @ T_base_laser[:3, :3]
    origins = p_base + R_base @ T_base_laser[:3, 3]
    local = np.column_stack((np.cos(angles), np.sin(angles), np.zeros_like(angles)))
    t, _, _ = scene.cast(origins, np.einsum("nij,nj->ni", R, local))
    ranges = t + config.range_noise_m * rng.standard_normal(t.shape)
    ranges[~np.isfinite(t) | (ranges > config.max_range_m)] = np.inf
    return ranges.astype(np.float32)


def pixel_rays(config: CameraConfig) -> np.ndarray:
    """Unit ray of every pixel centre in the optical frame, (H, W, 3)."""
    u, v = np.meshgrid(np.arange(config.width) + 0.5, np.arange(config.height) + 0.5)
    rays = np.stack(((u - config.width / 2) / config.fx, (v - config.height / 2) / config.fx, np.ones_like(u)), axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def camera_matrix(config: CameraConfig) -> np.ndarray:
    return np.array([[config.fx, 0, config.width / 2], [0, config.fx, config.height / 2], [0, 0, 1.0]])


def _texture(points: np.ndarray, material: np.ndarray) -> np.ndarray:
    """Blocky value noise of the world position at two scales: corners and blobs for ORB and SIFT."""
    value = np.zeros(len(points))
    for scale, weight in ((2.0, 0.6), (7.0, 0.4)):
        cells = np.floor(points * scale).astype(np.int64)
        hashed = ((cells[:, 0] * 73856093) ^ (cells[:, 1] * 19349663) ^ (cells[:, 2] * 83492791)
                  ^ (material.astype(np.int64) * 2654435761))
        value += weight * ((hashed & 0xFFFF) / 65535.0)
    return value


def render(scene: Scene, T_map_optical: np.ndarray, rays: np.ndarray, max_depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Colour (H, W, 3 BGR uint8) and z-depth in metres (NaN where nothing is within max depth)."""
    shape = rays.shape[:2]
    directions = rays.reshape(-1, 3) @ T_map_optical[:3, :3].T
    origins = np.broadcast_to(T_map_optical[:3, 3], directions.shape)
    t, material, normals = scene.cast(origins, directions)
    found = np.isfinite(t)
    hits = origins + directions * np.where(found, t, 0.0)[:, None]
    shade = 0.35 + 0.65 * np.abs(normals @ np.array([0.3, 0.2, 0.93]))
    colour = _COLOUR_BGR[material] * (0.35 + 0.65 * _texture(hits, material))[:, None] * shade[:, None]
    colour[~found] = (235, 206, 135)  # sky
    depth = t * rays.reshape(-1, 3)[:, 2]
    depth[~found | (depth > max_depth_m)] = np.nan
    return np.clip(colour, 0, 255).astype(np.uint8).reshape(*shape, 3), depth.reshape(shape)


def imu_samples(track: PoseTrack, times: np.ndarray, config: ImuConfig, T_base_imu: np.ndarray,
                gyro_bias: np.ndarray, accel_bias: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Angular velocity and specific force in the IMU frame at ``times`` (central differences of the track)."""
    h = 0.01
    lever = T_base_imu[:3, 3]
    times = np.clip(times, h, track.duration_s - h)  # central differences stay inside the track
    R, p = track.at(times)
    R_prev, p_prev = track.at(times - h)
    R_next, p_next = track.at(times + h)
    omega_base = Rotation.from_matrix(np.einsum("nji,njk->nik", R_prev, R_next)).as_rotvec() / (2 * h)
    # The IMU sits at ``lever`` on the base, so it also feels the centripetal and tangential terms.
    imu_at = lambda R_, p_: p_ + R_ @ lever  # noqa: E731
    accel_map = (imu_at(R_next, p_next) - 2 * imu_at(R, p) + imu_at(R_prev, p_prev)) / (h * h)
    force_base = np.einsum("nji,nj->ni", R, accel_map - GRAVITY)
    R_imu = T_base_imu[:3, :3]
    gyro = omega_base @ R_imu + gyro_bias + config.gyro_noise * rng.standard_normal(omega_base.shape)
    accel = force_base @ R_imu + accel_bias + config.accel_noise * rng.standard_normal(force_base.shape)
    return gyro, accel
