"""Configuration of the log source stage."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SourceConfig(BaseModel):
    """Which topics play which part, and how strictly the log is read."""

    model_config = ConfigDict(extra="forbid")

    primary_topic: str | None = Field(
        None, description="Topic of the primary sensor (PointCloud2, LaserScan or Image); chosen automatically when only one fits"
    )
    ground_truth_topic: str = Field(
        "/ground_truth", description="Topic of the ground-truth pose of the base (PoseStamped, PoseWithCovarianceStamped or "
            "Odometry)"
    )
    imu_topic: str | None = Field(None, description="IMU topic; chosen automatically when the log has exactly one")
    odometry_topic: str | None = Field(
        None, description="Wheel-odometry topic (nav_msgs/Odometry); chosen automatically when the log has exactly one"
    )
    depth_topic: str | None = Field(
        None, description="Depth image topic paired with a camera primary; chosen automatically when the log has exactly one"
    )
    camera_info_topic: str | None = Field(
        None, description="CameraInfo topic of the primary camera; chosen automatically when the log has exactly one"
    )
    stereo_right_topic: str | None = Field(
        None, description="Right image of a rectified stereo pair whose left image is the primary; found beside it "
        "(.../left/... -> .../right/...) when not given")
    depth_units_per_m: float | None = Field(
        None, gt=0, description="Units per metre of 16-bit depth images; None: 1000 (ROS's millimetres), 5000 in a TUM "
        "RGB-D folder")
    camera_intrinsics: tuple[float, float, float, float] | None = Field(
        None, description="fx, fy, cx, cy of the camera, in place of the log's CameraInfo; None: the log's, a TUM "
        "folder's by its name (freiburg1/2/3), a KITTI folder's from calib.txt")
    camera_distortion: tuple[float, ...] | None = Field(
        None, description="k1, k2, p1, p2[, k3] of the camera with camera_intrinsics (plumb bob); None: none")
    carmen_stamp: Literal["ipc", "logger"] = Field(
        "ipc", description="Which time stamps a CARMEN scan: ipc (the sensor's, as the Freiburg .relations files use) or "
        "logger (seconds since logging began, as the SLAM-corrected logs use)")
    landmark_noise: Literal["load2d", "cartesian"] = Field(
        "load2d", description="A landmark log's LANDMARK covariance: load2d reads an isotropic one as GTSAM's load2D does "
        "(bearing variance c11/10, range variance c11), any other as x-y; cartesian reads every one as x-y")
    base_frame: str = Field("base_link", description="Robot body frame the sensor extrinsics are given in")
    skip_corrupt: bool = Field(False, description="Skip corrupt chunks and undecodable messages (counted) instead of stopping")
    validate_crcs: bool = Field(True, description="Check each chunk's CRC while reading")
    tf_cache_s: float = Field(30.0, gt=0, description="Seconds of /tf history kept for lookups")
    sync_window_s: float = Field(
        0.1, ge=0, description="Seconds a frame waits (in log time) for samples stamped up to it, and the tolerance for pairing"
    )
    start_s: float = Field(0.0, ge=0, allow_inf_nan=False,
                           description="Seconds after the first frame where the run starts (`run --start`)")
    duration_s: float | None = Field(None, gt=0, allow_inf_nan=False,
                                     description="Seconds of frames the run takes from its start (`run --duration`)")
    max_frames: int | None = Field(None, gt=0, description="At most this many frames (`run --max-frames`)")
    every: int = Field(1, ge=1, description="Keep every K-th frame, the samples of those between joining the next one "
                                            "kept (`run --every`): keyframe thinning")
