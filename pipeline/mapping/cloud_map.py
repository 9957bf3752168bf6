"""The point-cloud map: every kept frame placed at its final pose, voxel-downsampled, as PLY and PCD."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import open3d as o3d

from pipeline.mapping.scan_store import ScanStore


def assemble(store: ScanStore, poses: dict[int, np.ndarray], voxel_m: float, batch_points: int = 2_000_000) -> np.ndarray:
    """World points (M, 3) of the kept frames that have a final pose, one per voxel: thinned as they
    are gathered, so memory follows the map, not the log."""
    cloud = o3d.geometry.PointCloud()
    parts: list[np.ndarray] = []
    held = 0
    for scan in store:
        if scan.index not in poses:
            continue
        T = poses[scan.index]
        parts.append(scan.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3])
        held += len(scan.points)
        if held >= batch_points:
            cloud = _thinned(cloud, parts, voxel_m)
            parts, held = [], 0
    cloud = _thinned(cloud, parts, voxel_m)
    return np.asarray(cloud.points).reshape(-1, 3)


def _thinned(cloud: o3d.geometry.PointCloud, parts: list[np.ndarray], voxel_m: float) -> o3d.geometry.PointCloud:
    """The map so far with ``parts`` added, one point per voxel."""
    if not parts:
        return cloud
    cloud += o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    return cloud.voxel_down_sample(voxel_m)


def write_point_cloud(path: Path, points: np.ndarray) -> Path:
    """PLY or PCD (by the suffix) through Open3D, written to a temporary name and renamed."""
    temporary = path.with_name(f".{path.stem}.tmp{path.suffix}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if not o3d.io.write_point_cloud(str(temporary), cloud, write_ascii=False, compressed=False):
        raise OSError(f"{path}: Open3D could not write the point cloud")
    os.replace(temporary, path)
    return path
