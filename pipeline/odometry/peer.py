"""KISS-ICP as its own pipeline runs it (the library's KissICP with its defaults), for side-by-side
comparisons with slamkit's odometry on the same frames: constant-velocity prediction, deskew from
per-point time, nothing else."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from pipeline.geometry import invert_pose
from pipeline.types import PointCloud, SensorFrame


def plain_kiss_icp(frames: Iterable[SensorFrame], voxel_size_m: float | None = None, max_range_m: float = 100.0,
                   min_range_m: float = 1.0) -> np.ndarray:
    """T_odom_base (N, 4, 4) of each frame by KISS-ICP alone, in the base frame as slamkit reports it."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.max_range, config.data.min_range = max_range_m, min_range_m
    config.mapping.voxel_size = voxel_size_m or max_range_m / 100.0  # what KISS-ICP's own loader sets
    odometry, poses = None, []
    for frame in frames:
        cloud = frame.data
        if not isinstance(cloud, PointCloud):
            raise TypeError(f"frame {frame.index}: KISS-ICP needs point clouds, got {type(cloud).__name__}")
        if odometry is None:
            config.data.deskew = cloud.times is not None  # as its pipeline does when the loader has timestamps
            odometry = KissICP(config)
        times = cloud.times if cloud.times is not None and config.data.deskew else np.zeros(len(cloud))
        odometry.register_frame(cloud.points_xyz, times)
        T_bs = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
        poses.append(T_bs @ odometry.last_pose @ invert_pose(T_bs))
    return np.stack(poses)
