"""Configuration of the odometry stage."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class LaserMatcherConfig(BaseModel):
    """The 2D scan matcher: point-to-line ICP against a map of recent keyframes."""

    model_config = ConfigDict(extra="forbid")

    max_correspondence_m: float = Field(0.5, gt=0, description="Farthest a point may be from its matched line (first pass)")
    huber_m: float = Field(0.05, gt=0, description="Residuals beyond this weigh less (Huber kernel)")
    max_iterations: int = Field(30, ge=1, description="ICP iterations at most")
    keyframe_distance_m: float = Field(0.3, gt=0, description="Travel after which a scan becomes a keyframe")
    keyframe_angle_deg: float = Field(10.0, gt=0, description="Turn after which a scan becomes a keyframe")
    map_keyframes: int = Field(10, ge=1, description="Keyframes merged into the local map")
    map_resolution_m: float = Field(0.05, gt=0, description="Grid the local map is thinned to")
    max_range_m: float = Field(40.0, gt=0, description="Returns farther than this are not matched")


class OdometryConfig(BaseModel):
    """KISS-ICP's knobs for 3D clouds (per-point time, initial guess), and the 2D scan matcher's."""

    model_config = ConfigDict(extra="forbid")

    min_range_m: float = Field(1.0, ge=0, description="Points closer to the sensor are dropped (the robot itself)")
    max_range_m: float = Field(100.0, gt=0, description="Points farther from the sensor are dropped")
    voxel_size_m: float | None = Field(None, gt=0, description="Map voxel size; None takes max_range / 100, as KISS-ICP does")
    max_points_per_voxel: int = Field(20, ge=1, description="Points kept per map voxel")
    deskew: bool = Field(True, description="Undistort each sweep with the predicted motion and the per-point times")
    reference_time: Literal["stamp", "start", "end"] = Field(
        "stamp", description="Time each pose refers to: the message stamp, the sweep's first point, or its last point"
    )
    initial_guess: Literal["auto", "wheel_odometry", "imu", "constant_velocity"] = Field(
        "auto", description="Prediction of each motion: wheel odometry, else the gyroscope's rotation (auto), or constant velocity"
    )
    residual_sigma_m: float | None = Field(
        None, gt=0, description="Point residual standard deviation for the covariance; None takes 1.2 voxel sizes"
    )
    max_iterations: int = Field(500, ge=1, description="ICP iterations at most")
    convergence: float = Field(1e-4, gt=0, description="ICP stops when the update is smaller than this")
    laser: LaserMatcherConfig = Field(default_factory=LaserMatcherConfig, description="2D laser scan matching")
