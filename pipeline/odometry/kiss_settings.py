"""KISS-ICP's config from slamkit's: one place for both odometry profiles, and light to import, so
the lean profile does not load the robust one's modules (scipy.spatial among them)."""

from __future__ import annotations

from kiss_icp.config import KISSConfig

from pipeline.odometry.config import OdometryConfig


def kiss_config(config: OdometryConfig) -> KISSConfig:
    """KISS-ICP's config from slamkit's (the voxel size max_range / 100 unless given, as KISS-ICP does)."""
    kiss = KISSConfig()
    kiss.data.min_range, kiss.data.max_range = config.min_range_m, config.max_range_m
    kiss.mapping.voxel_size = config.voxel_size_m or config.max_range_m / 100.0
    kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
    kiss.registration.max_num_iterations = config.max_iterations
    kiss.registration.convergence_criterion = config.convergence
    return kiss
