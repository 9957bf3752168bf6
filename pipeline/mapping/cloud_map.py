"""The point-cloud map: every kept frame placed at its final pose, voxel-downsampled, as PLY and PCD."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import BadDataError
from pipeline.outputs import atomic_write_bytes
from pipeline.mapping.scan_store import ScanStore


_KEY_BITS = 21  # voxel index bits per axis in a packed key: +/- a million voxels (200 km at 0.2 m)


def assemble(store: ScanStore, poses: dict[int, np.ndarray], voxel_m: float, batch_points: int = 1_000_000) -> np.ndarray:
    """World points (M, 3) of the kept frames that have a final pose: the first point in each voxel.

    Gathered in batches against the sorted packed voxel keys of the map so far (8 bytes a voxel), so
    memory follows the map, not the log; a hash map of the voxels (KISS-ICP's or Open3D's voxelization)
    held a long drive's map at ten times that, and Open3D's took 11 times as long on 4 million points.
    """
    points = [np.zeros((0, 3))]
    keys = np.zeros(0, np.int64)  # sorted
    parts: list[np.ndarray] = []
    held = 0
    for scan in store:
        if scan.index in poses:
            T = poses[scan.index]
            parts.append(scan.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3])
            held += len(scan.points)
        if held >= batch_points:
            keys = _add_batch(np.concatenate(parts), voxel_m, keys, points)
            parts, held = [], 0
    if parts:
        _add_batch(np.concatenate(parts), voxel_m, keys, points)
    return np.concatenate(points)


def _add_batch(batch: np.ndarray, voxel_m: float, keys: np.ndarray, points: list[np.ndarray]) -> np.ndarray:
    """Append to ``points`` the batch's first point in each voxel the map lacks; the map's keys after it."""
    cells = np.floor(batch / voxel_m).astype(np.int64) + (1 << (_KEY_BITS - 1))
    if cells.size and (cells.min() < 0 or cells.max() >= 1 << _KEY_BITS):
        raise BadDataError(f"the point-cloud map spans more than {voxel_m * (1 << _KEY_BITS) / 1000:.0f} km at "
                           f"{voxel_m} m voxels; set a larger mapping.map_voxel_m")
    batch_keys = (cells[:, 0] << (2 * _KEY_BITS)) | (cells[:, 1] << _KEY_BITS) | cells[:, 2]
    unique, first = np.unique(batch_keys, return_index=True)
    position = np.searchsorted(keys, unique)
    known = (position < len(keys)) & (keys[np.minimum(position, len(keys) - 1)] == unique) if len(keys) else \
        np.zeros(len(unique), bool)
    new = ~known
    points.append(batch[np.sort(first[new])])
    return np.insert(keys, position[new], unique[new])


def write_point_cloud(path: Path, points: np.ndarray) -> Path:
    """Binary PLY (float64 x y z) or PCD v0.7 (float32 x y z) by the suffix, in the layouts Open3D writes.

    Written here, not through Open3D: a header and one array are all either format needs, and importing
    Open3D to write them took 0.6 s of every run's outputs (a third of their fixed cost).
    """
    n = len(points)
    if path.suffix == ".ply":
        header = ("ply\nformat binary_little_endian 1.0\ncomment slamkit point-cloud map\n"
                  f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\nend_header\n")
        body = np.ascontiguousarray(points, dtype="<f8").tobytes()
    elif path.suffix == ".pcd":
        header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                  f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
        body = np.ascontiguousarray(points, dtype="<f4").tobytes()
    else:
        raise ValueError(f"{path}: a point-cloud map is written as .ply or .pcd")
    return atomic_write_bytes(path, header.encode() + body)
