"""A dense coloured map of an RGB-D log: its keyframes' colour and depth images, kept in the run
folder as they come (``keyframes/``: colour and depth PNGs, not in memory), back-projected at the final poses and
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
        """Keep frame ``number``'s colour and depth (millimetres) as PNGs, with its intrinsics and extrinsics:
        OpenCV's PNG at its fastest level takes 35 ms a 640 x 480 pair, numpy's compressed npz 55-230."""
        import cv2  # a camera run has it loaded already

        if frame.depth is None or frame.camera_info is None:
            return
        image = frame.data.pixels  # type: ignore[union-attr]  # a camera frame's data is an Image
        encoding = frame.data.encoding  # type: ignore[union-attr]
        if image.ndim == 2:
            bgr = np.repeat(image[:, :, None], 3, axis=2)
        else:
            bgr = image[:, :, ::-1] if encoding is PixelFormat.RGB8 else image
        depth = frame.depth.depth_m()
        millimetres = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).clip(0, 65535).astype(np.uint16)
        self.folder.mkdir(parents=True, exist_ok=True)
        fastest = [cv2.IMWRITE_PNG_COMPRESSION, 1]
        stem = self.folder / f"{number:06d}"
        cv2.imwrite(f"{stem}_colour.png", np.ascontiguousarray(bgr, np.uint8), fastest)
        cv2.imwrite(f"{stem}_depth.png", millimetres, fastest)
        path = stem.with_suffix(".npz")
        np.savez(path, K=frame.camera_info.K, T_base_cam=T_base_cam)
        self.kept.append((number, path))

    @classmethod
    def read(cls, folder: Path) -> KeyframeImages:
        """The keyframes a run folder kept (``slamkit export`` fuses them again)."""
        return cls(folder, [(int(p.stem), p) for p in sorted(folder.glob("*.npz"))])


def fuse(images: KeyframeImages, poses: dict[int, np.ndarray], config: MappingConfig) -> np.ndarray:
    """The keyframes' depth points at ``poses`` (frame number -> base pose) fused into voxels: (N, 6) x y z r g b."""
    import cv2
    import open3d as o3d  # only a run with a dense map pays for it

    fused = o3d.geometry.PointCloud()
    for count, (number, path) in enumerate(images.kept, start=1):
        if number not in poses:
            continue
        with np.load(path) as kept:
            K, T_base_cam = kept["K"], kept["T_base_cam"]
        rgb = cv2.imread(str(path.with_name(f"{path.stem}_colour.png")), cv2.IMREAD_COLOR)[:, :, ::-1]
        depth = cv2.imread(str(path.with_name(f"{path.stem}_depth.png")), cv2.IMREAD_UNCHANGED) / 1000.0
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
