"""Configuration of the simulator: world, motion, and each sensor's rate, mounting and noise."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Xyz = tuple[float, float, float]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MotionConfig(_Section):
    """How the robot moves: the velocity motion model along the world's route, or a trajectory file."""

    profile: Literal["vehicle", "handheld"] = Field(
        "vehicle", description="A wheeled robot, or a sensor carried by hand: walking pace, yaw swings of up to +/-60 "
        "degrees within a second, pitch, roll and step bob (no wheel odometry)")
    speed_mps: float | None = Field(
        None, gt=0, description="Cruise speed; None takes the world's (city 6, campus 3, park 3, corridor and hallway 1.2), "
        "1.4 when handheld")
    control_rate_hz: float = Field(10.0, gt=0, description="Rate at which (v, omega) controls are commanded")
    lookahead_m: float | None = Field(
        None, gt=0, description="Pure-pursuit lookahead along the route; None takes the world's (corridor 1.5, else 6)"
    )
    alphas: tuple[float, float, float, float, float, float] = Field(
        (4e-4, 1e-4, 1e-4, 2.5e-3, 1e-5, 1e-4), description="alpha1..alpha6 of the velocity motion model (executed-control noise)"
    )
    trajectory_file: Path | None = Field(
        None, description="TUM or KITTI poses to follow instead of the route (a real motion profile)"
    )
    trajectory_format: Literal["auto", "tum", "kitti"] = Field("auto", description="Format of trajectory_file")


class LidarConfig(_Section):
    """A spinning multi-beam LiDAR; each point is cast from the pose at its own time."""

    enabled: bool = Field(True, description="Simulate the LiDAR")
    topic: str = Field("/lidar/points", description="PointCloud2 topic")
    frame: str = Field("lidar", description="Sensor frame")
    beams: Literal[16, 32, 64, 128] = Field(64, description="Vertical beams")
    columns: int = Field(1024, ge=16, description="Azimuth samples per revolution")
    rate_hz: float = Field(10.0, gt=0, description="Revolutions per second (each sweep lasts one revolution)")
    frame_rate_hz: float | None = Field(
        None, gt=0, description="Sweeps published per second; None publishes every revolution, fewer thins the log to "
        "keyframes as recorded logs often are")
    vertical_fov_deg: tuple[float, float] = Field((-22.5, 22.5), description="Lowest and highest beam elevation")
    min_range_m: float = Field(0.5, ge=0, description="Returns closer than this are dropped")
    max_range_m: float = Field(120.0, gt=0, description="Returns farther than this are dropped")
    range_noise_m: float = Field(0.02, ge=0, description="Standard deviation of the range noise")
    dropout: float = Field(0.01, ge=0, le=1, description="Probability that a return is lost")
    motion_distortion: bool = Field(True, description="Cast each column from the pose at its own time")
    mount_xyz: Xyz = Field((0.0, 0.0, 1.8), description="Position on base_link")


class LaserConfig(_Section):
    """A planar 2D laser scanner."""

    enabled: bool = Field(False, description="Simulate the 2D laser")
    topic: str = Field("/scan", description="LaserScan topic")
    frame: str = Field("laser", description="Sensor frame")
    beams: int = Field(720, ge=8, description="Beams over 360 degrees")
    rate_hz: float = Field(10.0, gt=0, description="Scans per second")
    max_range_m: float = Field(30.0, gt=0, description="Maximum range")
    range_noise_m: float = Field(0.01, ge=0, description="Standard deviation of the range noise")
    mount_xyz: Xyz = Field((0.2, 0.0, 0.4), description="Position on base_link")


class CameraConfig(_Section):
    """A pinhole camera looking forward: RGB-D (colour + 16UC1 depth) or a rectified stereo pair."""

    enabled: bool = Field(False, description="Simulate this camera")
    topic: str = Field("/camera", description="Topic prefix (…/image, …/depth, …/camera_info)")
    frame: str = Field("camera_optical", description="Optical frame (z forward, x right, y down)")
    width: int = Field(640, ge=16, description="Image width in pixels")
    height: int = Field(480, ge=16, description="Image height in pixels")
    fx: float = Field(525.0, gt=0, description="Focal length in pixels (fx = fy)")
    rate_hz: float = Field(5.0, gt=0, description="Frames per second")
    max_depth_m: float = Field(20.0, gt=0, description="Depth beyond this is invalid (0)")
    depth_noise: float = Field(0.0015, ge=0, description="Depth noise standard deviation per squared metre (sigma = k z^2)")
    baseline_m: float = Field(0.5, gt=0, description="Stereo baseline (stereo only)")
    distortion: tuple[float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0), description="The lens's plumb-bob distortion k1 k2 p1 p2 k3: the images are written "
        "raw, with D in their CameraInfo (RGB-D: the depth image registered to the raw colour one)")
    toe_in_deg: float = Field(0.0, ge=0, lt=20, description="Stereo only: each camera turned this far toward the other; "
                              "the images are written unrectified, with the rectifying R and P in each CameraInfo")
    mount_xyz: Xyz = Field((0.3, 0.0, 1.5), description="Position on base_link")


class ImuConfig(_Section):
    enabled: bool = Field(True, description="Simulate the IMU")
    topic: str = Field("/imu", description="Imu topic")
    frame: str = Field("imu_link", description="Sensor frame")
    rate_hz: float = Field(100.0, gt=0, description="Samples per second")
    gyro_noise: float = Field(0.002, ge=0, description="Gyroscope white noise per sample (rad/s)")
    accel_noise: float = Field(0.02, ge=0, description="Accelerometer white noise per sample (m/s^2)")
    gyro_bias: float = Field(0.002, ge=0, description="Standard deviation of the constant gyroscope bias (rad/s)")
    accel_bias: float = Field(0.05, ge=0, description="Standard deviation of the constant accelerometer bias (m/s^2)")
    mount_xyz: Xyz = Field((0.0, 0.0, 0.3), description="Position on base_link")


class OdometryConfig(_Section):
    enabled: bool | None = Field(
        None, description="Publish wheel odometry (integrated commanded controls) and odom->base_link TF; None: a vehicle "
        "has it, a handheld sensor does not")
    topic: str = Field("/odom", description="Odometry topic")
    rate_hz: float = Field(20.0, gt=0, description="Messages per second")


class GroundTruthConfig(_Section):
    topic: str = Field("/ground_truth", description="PoseStamped of base_link in map")
    rate_hz: float = Field(50.0, gt=0, description="Messages per second")


class SimulationConfig(_Section):
    """Everything ``slamkit simulate`` can be told."""

    world: Literal["city", "campus", "park", "corridor", "hallway"] = Field("city", description="World to build")
    duration_s: float = Field(60.0, gt=0, description="Seconds to simulate (at most the trajectory file's length)")
    seed: int = Field(0, description="Seed of the world and of every noise; the same seed gives the same bytes")
    start_time_ns: int = Field(1_700_000_000_000_000_000, ge=0, description="Stamp of the first message")
    motion: MotionConfig = Field(default_factory=MotionConfig, description="Robot motion")
    lidar: LidarConfig = Field(default_factory=LidarConfig, description="3D LiDAR")
    laser: LaserConfig = Field(default_factory=LaserConfig, description="2D laser scanner")
    rgbd: CameraConfig = Field(default_factory=CameraConfig, description="RGB-D camera")
    stereo: CameraConfig = Field(
        default_factory=lambda: CameraConfig(topic="/stereo", frame="stereo_left_optical", fx=500.0, max_depth_m=80.0),
        description="Rectified stereo pair (left and right mono images)",
    )
    imu: ImuConfig = Field(default_factory=ImuConfig, description="IMU")
    odometry: OdometryConfig = Field(default_factory=OdometryConfig, description="Wheel odometry")
    ground_truth: GroundTruthConfig = Field(default_factory=GroundTruthConfig, description="Ground truth")

    @model_validator(mode="after")
    def _consistent(self) -> SimulationConfig:
        lidar = self.lidar
        if lidar.frame_rate_hz is not None and lidar.frame_rate_hz > lidar.rate_hz:
            raise ValueError(f"lidar.frame_rate_hz {lidar.frame_rate_hz} exceeds lidar.rate_hz {lidar.rate_hz}: a sweep "
                             "cannot be published more often than the sensor turns")
        return self

    @property
    def wheel_odometry(self) -> bool:
        """Whether wheel odometry is written: as configured, else only for a vehicle."""
        enabled = self.odometry.enabled
        return self.motion.profile == "vehicle" if enabled is None else enabled
