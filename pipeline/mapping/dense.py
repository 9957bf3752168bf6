"""A dense coloured map of an RGB-D log: its keyframes' colour and depth images, kept in the run
folder as they come (``keyframes/*.npz``, not in memory), back-projected at the final poses and
fused into one voxel grid whose points average each voxel's positions and colours (Open3D's voxel
filter).

Point fusion rather than a TSDF: Open3D 0.20's scalable TSDF volumes (legacy and tensor) extract
no surface at all here, even from a flat wall seen five times, and its uniform volume needs the
scene's bounds and gigabytes at 2 cm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.mapping.config import MappingConfig
from pipeline.types import PixelFormat, SensorFrame


@dataclass
class KeyframeImages:
    """The RGB-D keyframes kept for the dense map: (frame number, file) pairs under ``folder``."""

    folder: Path
    kept: list[tuple[int, Path]] = field(default_factory=list)

    def add(self, number: int, frame: SensorFrame, T_base_cam: np.ndarray) -> None:
        """Keep frame ``number``'s colour (RGB) and depth (metres) with its intrinsics and extrinsics."""
        if frame.depth is None or frame.camera_info is None:
            return
        image = frame.data.pixels  # type: ignore[union-attr]  # a camera frame's data is an Image
        encoding = frame.data.encoding  # type: ignore[union-attr]
        if image.ndim == 2:
            rgb = np.repeat(image[:, :, None], 3, axis=2)
        else:
            rgb = image[:, :, ::-1] if encoding is PixelFormat.BGR8 else image
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{number:06d}.npz"
        np.savez_compressed(path, rgb=np.ascontiguousarray(rgb, np.uint8), depth=frame.depth.depth_m(),
                            K=frame.camera_info.K, T_base_cam=T_base_cam)
        self.kept.append((number, path))

    @classmethod
    def read(cls, folder: Path) -> KeyframeImages:
        """The keyframes a run folder kept (``slamkit export`` integrates them again)."""
        return cls(folder, [(int(p.stem), p) for p in sorted(folder.glob("*.npz"))])


def fuse(images: KeyframeImages, poses: dict[int, np.ndarray], config: MappingConfig) -> np.ndarray:
    """The keyframes' depth points at ``poses`` (frame number -> base pose) fused into voxels: (N, 6) x y z r g b."""
    import open3d as o3d  # only a run with a dense map pays for it

    fused = o3d.geometry.PointCloud()
    for count, (number, path) in enumerate(images.kept, start=1):
        if number not in poses:
            continue
        with np.load(path) as kept:
            rgb, depth, K, T_base_cam = kept["rgb"], kept["depth"], kept["K"], kept["T_base_cam"]
        stride = config.dense_stride_px
        z = depth[::stride, ::stride]
        v, u = np.mgrid[0:z.shape[0], 0:z.shape[1]] * stride
        keep = np.isfinite(z) & (z > 0) & (z <= config.dense_max_depth_m)
        z = z[keep].astype(np.float64)
        camera = np.column_stack(((u[keep] - K[0, 2]) / K[0, 0] * z, (v[keep] - K[1, 2]) / K[1, 1] * z, z))
        T = poses[number] @ T_base_cam
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(camera @ T[:3, :3].T + T[:3, 3]))
        cloud.colors = o3d.utility.Vector3dVector(rgb[::stride, ::stride][keep].astype(np.float64) / 255.0)
        fused += cloud
        if count % 10 == 0:  # thinned as it grows: memory bounded by the map, not by the keyframes
            fused = fused.voxel_down_sample(config.dense_voxel_m)
    fused = fused.voxel_down_sample(config.dense_voxel_m)
    return np.hstack((np.asarray(fused.points), 255.0 * np.asarray(fused.colors)))
