"""What the run folder's maps are made of (``--set mapping.KEY=VALUE``)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class MappingConfig(BaseModel):
    """Point-cloud map and occupancy grid options."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="Keep each frame's points to build the point-cloud map and the occupancy grid")
    frame_voxel_m: float = Field(0.2, gt=0, description="Voxel size each frame is thinned to when it is kept")
    map_voxel_m: float = Field(0.2, gt=0, description="Voxel size of the exported point-cloud map")
    grid_resolution_m: float = Field(0.1, gt=0, description="Cell size of the occupancy grid")
    grid_min_height_m: float = Field(0.3, description="Points of a 3D scan at least this high above the base are obstacles")
    grid_max_height_m: float = Field(2.0, description="... and at most this high")
    grid_max_cells: int = Field(25_000_000, gt=0, description="Largest grid (cells); a bigger extent coarsens the resolution")
    dense: bool = Field(True, description="RGB-D logs: keep the keyframes' images (run folder's keyframes/) and fuse "
                        "their points at the final poses into a dense coloured map, dense_map.ply")
    dense_voxel_m: float = Field(0.02, gt=0, description="Voxel size of the dense map (colours averaged per voxel)")
    dense_stride_px: int = Field(2, ge=1, description="Every n-th pixel of each keyframe's depth image is fused")
    dense_max_depth_m: float = Field(4.0, gt=0, description="Depths farther than this are left out of the dense map "
                                     "(a Kinect's error at 4 m is already about 3 cm)")
