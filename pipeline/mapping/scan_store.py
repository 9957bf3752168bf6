"""Each frame's points, thinned and in its base frame, kept until the final poses are known."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from kiss_icp.voxelization import voxel_down_sample


@dataclass
class KeptScan:
    index: int
    points: np.ndarray  # (N, 3) float32, base frame at the frame's reported pose
    origin: np.ndarray  # (3,) the sensor's position in the base frame (where the rays start)
    planar: bool  # a 2D laser scan: every point is an obstacle hit


@dataclass
class ScanStore:
    """Thinned frames by index (float32 and one voxel per point keep a long log in memory)."""

    voxel_m: float
    scans: list[KeptScan] = field(default_factory=list)

    def add(self, index: int, points_base: np.ndarray, origin: np.ndarray, planar: bool) -> None:
        if len(points_base) == 0:
            return
        thinned = voxel_down_sample(np.ascontiguousarray(points_base, dtype=np.float64), self.voxel_m)
        self.scans.append(KeptScan(index, thinned.astype(np.float32), np.asarray(origin, dtype=np.float64), planar))

    @property
    def point_count(self) -> int:
        return sum(len(s.points) for s in self.scans)
