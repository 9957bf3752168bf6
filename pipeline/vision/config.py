"""The keypoint detectors' options, apart from ``pipeline.vision.keypoints``: the run's config reads
them without importing OpenCV (a fifth of a second of every command's start-up)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class VisualConfig(BaseModel):
    """One keypoint detector (ORB or SIFT) and how its keypoints get depth."""

    model_config = ConfigDict(extra="forbid")

    max_features: int = Field(3000, ge=10, description="Most keypoints detected per image")
    min_depth_m: float = Field(0.3, gt=0, description="Nearer depths are not used (the sensor's blind zone)")
    max_depth_m: float = Field(8.0, gt=0, description="RGB-D: farther depths are not used (their noise grows with z squared)")
    min_disparity_px: float = Field(2.0, gt=0, description="Stereo: smaller disparities (farther points) are not used")
    depth_edge_tolerance: float = Field(
        0.02, gt=0, description="A keypoint's depth must agree with its 3x3 neighbourhood's median within this "
        "fraction of itself (keypoints on a depth edge get the background's depth)")
    pixel_sigma: float = Field(1.0, gt=0, description="Standard deviation of a keypoint's position at the finest "
                               "pyramid level, pixels (scaled by its level)")
    depth_sigma_m: tuple[float, float] = Field(
        (0.0012, 0.0019), description="RGB-D depth noise sigma(z) = a + b (z - 0.4)^2, metres (Nguyen et al. 2012, Kinect)")
    disparity_sigma_px: float = Field(0.5, gt=0, description="Standard deviation of a stereo disparity, pixels")
    max_row_offset_px: float = Field(2.0, ge=0, description="Stereo: a right keypoint may lie this far off the left's row")
    max_disparity_px: float = Field(160.0, gt=0, description="Stereo: the largest disparity searched")
    match_ratio: float = Field(0.8, gt=0, le=1, description="Lowe's ratio: best match distance below this times the second")
    weak_texture_share: float = Field(
        0.25, ge=0, le=1, description="ORB: an image yielding fewer keypoints than this share of max_features is "
        "searched again at weak_fast_threshold (a blurred or weakly textured image)")
    weak_fast_threshold: int = Field(7, ge=1, description="ORB: FAST's contrast threshold for that second search "
                                     "(20 the first time)")
