"""The point-cloud map: every kept frame placed at its final pose, voxel-downsampled, as PLY and PCD."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import open3d as o3d

from pipeline.mapping.scan_store import ScanStore


def assemble(store: ScanStore, poses: dict[int, np.ndarray], voxel_m: float) -> np.ndarray:
    """World points (M, 3) of the kept frames that have a final pose, one per voxel."""
    parts = [s.points.astype(np.float64) @ poses[s.index][:3, :3].T + poses[s.index][:3, 3]
             for s in store.scans if s.index in poses]
    if not parts:
        return np.zeros((0, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    return np.asarray(cloud.voxel_down_sample(voxel_m).points)


def write_point_cloud(path: Path, points: np.ndarray) -> Path:
    """PLY or PCD (by the suffix) through Open3D, written to a temporary name and renamed."""
    temporary = path.with_name(f".{path.stem}.tmp{path.suffix}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if not o3d.io.write_point_cloud(str(temporary), cloud, write_ascii=False, compressed=False):
        raise OSError(f"{path}: Open3D could not write the point cloud")
    os.replace(temporary, path)
    return path
