"""Configuration of the odometry stage."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class OdometryConfig(BaseModel):
    """KISS-ICP's knobs, how per-point time is used, and where the initial guess comes from."""

    model_config = ConfigDict(extra="forbid")

    min_range_m: float = Field(1.0, ge=0, description="Points closer to the sensor are dropped (the robot itself)")
    max_range_m: float = Field(100.0, gt=0, description="Points farther from the sensor are dropped")
    voxel_size_m: float | None = Field(None, gt=0, description="Map voxel size; None takes max_range / 100, as KISS-ICP does")
    max_points_per_voxel: int = Field(20, ge=1, description="Points kept per map voxel")
    deskew: bool = Field(True, description="Undistort each sweep with the predicted motion and the per-point times")
    reference_time: Literal["stamp", "start", "end"] = Field(
        "stamp", description="Time each pose refers to: the message stamp, the sweep's first point, or its last point"
    )
    initial_guess: Literal["auto", "wheel_odometry", "constant_velocity"] = Field(
        "auto", description="Prediction of each motion: wheel odometry when the log has it (auto), or constant velocity"
    )
    residual_sigma_m: float | None = Field(
        None, gt=0, description="Point residual standard deviation for the covariance; None takes 0.3 voxel sizes"
    )
    max_iterations: int = Field(500, ge=1, description="ICP iterations at most")
    convergence: float = Field(1e-4, gt=0, description="ICP stops when the update is smaller than this")
