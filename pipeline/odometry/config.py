"""Configuration of the odometry stage."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.vision.config import VisualConfig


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
    max_range_m: float = Field(40.0, gt=0, allow_inf_nan=False, description="Returns farther than this are not matched")
    max_prediction_m: float = Field(
        5.0, gt=0, description="A wheel-odometry step longer than this between two scans is a corrupt pose: the last "
        "step is predicted instead (counted as odometry.implausible_wheel_steps)")
    covariance_scale: float = Field(
        10.0, gt=0, description="Multiply each step's sigma^2 H^-1 by this: it counts every return as an independent "
        "measurement, but neighbouring returns on one wall err together and the local map errs too (10 puts the EKF's "
        "NEES in its 95% band on 95% of the simulated corridor's steps; docs/backends.md)")


class RobustnessConfig(BaseModel):
    """Failure detection, recovery and degeneracy handling around each 3D registration."""

    model_config = ConfigDict(extra="forbid")

    detect_failures: bool = Field(True, description="Check every frame and report the ones judged lost")
    overlap_voxels: float = Field(1.0, gt=0, description="A registered point overlaps the previous sweep within this many voxels")
    min_fitness: float = Field(0.5, ge=0, le=1, description="A frame whose share of overlapping points is lower is lost")
    min_inliers: int = Field(100, ge=0, description="A frame with fewer overlapping points is lost")
    max_threshold_jump: float = Field(
        10.0, gt=0, description="A frame whose registration moved the prediction more than this many adaptive thresholds is lost")
    max_disagreement_deg: float = Field(
        5.0, gt=0, description="A frame whose rotation differs more from an IMU or wheel prediction is lost")
    heading_search: bool = Field(
        True, description="When a prediction no sensor measured leaves the sweep overlapping the previous one less than "
        "min_fitness, start ICP from the rotation of the last pose that overlaps most instead: 72 headings, then "
        "pitch and roll within 15 degrees (a sensor swung by hand)")
    continuous_time: bool = Field(
        True, description="Fit the poses at a searched sweep's first and last point together to the map (CT-ICP), "
        "and deskew the sweep by them: nothing measured how a sensor swung by hand turned within the sweep")
    recover: bool = Field(True, description="Re-register a lost frame globally (FPFH + RANSAC) against the previous sweep")
    recovery_voxel_m: float | None = Field(None, gt=0, description="Voxel of the global registration; None takes the map voxel")
    degeneracy_threshold: float = Field(
        0.006, gt=0, lt=1, description="A motion whose displacement of the points the surfaces observe less than this "
        "share of (in the frame, or in the median of the last five) is unconstrained (sliding along a bare hallway: "
        "median 0.002, at most 0.008; the least observed motion on a city street 0.008, on a walk across the campus "
        "0.022, in a park of trunks 0.03)")
    degenerate_sigma_m: float = Field(
        0.5, gt=0, description="Standard deviation (RMS displacement of the points) given to a step along an unconstrained "
        "motion; a lost frame's step gets it in translation and a tenth of it in radians")


class FusionConfig(BaseModel):
    """How each LiDAR step is checked against, and fused with, the wheel odometry and gyroscope that measured it."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="Fuse each registered step with the measured prediction by covariance "
                          "(where the log has wheel odometry or an IMU)")
    gate_probability: float = Field(
        0.99, gt=0, lt=1, description="A registration farther from the prediction than this chi-square quantile of "
        "their stated noise is down-weighted by gate / distance^2")
    wheel_translation_fraction: float = Field(
        0.05, ge=0, description="Wheels' translation standard deviation as a share of the distance, where their "
        "messages state no twist covariance")
    wheel_translation_floor_m: float = Field(0.005, gt=0, description="Added to that, per step (m)")
    wheel_rotation_fraction: float = Field(
        0.05, ge=0, description="Wheels' yaw standard deviation as a share of the turn, where no covariance is stated")
    wheel_rotation_per_m_rad: float = Field(0.01, ge=0, description="Added to that per metre driven (rad)")
    gyro_sigma_rad_per_s: float = Field(
        0.005, gt=0, description="Error of the gyroscope's rate over a step (rad/s): its noise and an uncorrected "
        "bias; times the step's duration gives its rotation's standard deviation")
    innovation_window: int = Field(
        5, ge=1, description="Fused steps whose mean normalized innovation, where above 1, scales the registration's "
        "stated noise up")
    max_noise_scale: float = Field(
        10.0, ge=1, description="The most the registration's noise is scaled up: with wheels that are wrong, a scale "
        "without bound would hand the pose to them; bounded, their bias stays a bounded offset")


class VisualOdometryConfig(BaseModel):
    """Camera odometry: ORB or SIFT keypoints with depth tracked against a local map of keyframes' points."""

    model_config = ConfigDict(extra="forbid")

    detector: Literal["orb", "sift"] = Field("orb", description="Keypoints tracked: ORB (fast, binary) or SIFT")
    keypoints: VisualConfig = Field(default_factory=lambda: VisualConfig(max_features=2000),
                                    description="Detection and depth of the keypoints")
    local_keyframes: int = Field(6, ge=1, description="Keyframes whose points form the local map tracked against")
    search_radii_px: tuple[float, ...] = Field(
        (15.0, 50.0), min_length=1, description="Guided search: a map point's match is sought this many pixels around "
        "where the predicted pose projects it, each radius tried in turn while too few are found; then the whole "
        "local map is matched")
    refine_radius_px: float = Field(
        4.0, gt=0, description="After the first refinement, the final matches are sought this many keypoint sigmas "
        "around where the refined pose projects each point")
    match_ratio: float = Field(0.8, gt=0, le=1, description="Lowe's ratio among a point's candidate keypoints")
    ransac_px: float = Field(3.0, gt=0, description="PnP RANSAC's inlier threshold, pixels")
    depth_residual_sigma_scale: float = Field(
        3.0, gt=0, description="A tracked keypoint's depth error counts in this many of the depth noise model's sigmas: "
        "keypoints sit on corners and edges, where depth errs most, and the map point is compared with has its own "
        "error (1 pulls the real ch5 RGB-D frames' steps 2-7 cm off; 3 to 10 keep them within 1-4 cm)")
    huber_sigmas: float = Field(1.5, gt=0, description="Residuals beyond this many sigmas weigh less (Huber kernel)")
    min_inliers: int = Field(25, ge=6, description="A frame with fewer inliers has lost tracking")
    keyframe_tracked_ratio: float = Field(
        0.6, gt=0, le=1, description="A frame tracking fewer points than this share of what the last keyframe's first "
        "tracked frame did becomes a keyframe")
    keyframe_parallax: float = Field(
        0.08, gt=0, description="A frame this far from the last keyframe, as a share of the scene's median depth, "
        "becomes a keyframe")
    keyframe_angle_deg: float = Field(10.0, gt=0, description="A frame turned this far from the last keyframe becomes one")
    relocalization_keyframes: int = Field(
        40, ge=1, description="Keyframes kept to relocalize a frame that lost tracking against (newest first)")
    rejoin_keyframes: int = Field(
        3, ge=0, description="After a tracking loss, each new keyframe is matched against this many of the newest "
        "keyframes from before it; where one takes it, the odometry is back in its first frame")
    covariance_scale: float = Field(
        4.0, gt=0, description="Multiply each pose's (J^T J)^-1 by this: the map points' own errors are not in it")
    dense_fallback: bool = Field(
        True, description="RGB-D: a frame keypoints cannot track is aligned against the last frame by all its pixels "
        "(Open3D's RGB-D odometry: photometric and geometric terms) before it is called lost")
    dense_max_jump_m: float = Field(
        0.25, gt=0, description="A dense alignment whose translation is farther than this from the constant-velocity "
        "prediction is refused (a change of speed of 3.75 m/s between frames at 15 Hz)")
    max_gyro_disagreement_deg: float = Field(
        2.0, gt=0, description="A dense alignment that turned farther than this from the gyroscope's rotation since the "
        "last frame is refused (where the log has an IMU)")
    lost_sigma_m: float = Field(
        0.5, gt=0, description="Standard deviation given to a lost frame's step (a tenth of it in radians)")
    cloud_stride_px: int = Field(8, ge=1, description="Every n-th pixel of a depth image goes to the point-cloud map")


class OdometryConfig(BaseModel):
    """KISS-ICP's knobs for 3D clouds (per-point time, initial guess), and the 2D scan matcher's."""

    model_config = ConfigDict(extra="forbid")

    profile: Literal["robust", "lean"] = Field(
        "robust", description="LiDAR odometry: robust (checks, recovery, gyro and wheel prediction, step covariance) or "
        "lean (KISS-ICP's own pipeline step and nothing else: poses only, for --backend none)")
    min_range_m: float = Field(1.0, ge=0, allow_inf_nan=False,
                               description="Points closer to the sensor are dropped (the robot itself)")
    max_range_m: float = Field(100.0, gt=0, allow_inf_nan=False, description="Points farther from the sensor are dropped")
    voxel_size_m: float | None = Field(None, gt=0, description="Map voxel size; None takes max_range / 100, as KISS-ICP does")
    max_points_per_voxel: int = Field(20, ge=1, description="Points kept per map voxel")
    deskew: bool = Field(True, description="Undistort each sweep with the predicted motion and the per-point times")
    reference_time: Literal["stamp", "start", "end"] = Field(
        "end", description="Time each pose refers to: the sweep's last point, where the registration measured it (KISS-"
        "ICP's), or the message stamp or the sweep's first point, reached from there by the measured motion, whose "
        "error the step covariance does not carry")
    initial_guess: Literal["auto", "wheel_odometry", "imu", "constant_velocity"] = Field(
        "auto", description="Prediction of each motion: wheel odometry, else the gyroscope's rotation (auto), or constant "
            "velocity"
    )
    residual_sigma_m: float | None = Field(
        None, gt=0, description="Point residual standard deviation for the covariance; None takes residual_sigma_voxels "
        "(gyro_residual_sigma_voxels for a sweep the gyroscope deskewed) voxel sizes")
    residual_sigma_voxels: float = Field(
        1.2, gt=0, description="Residual standard deviation of a sweep, in voxel sizes: the information counts every "
        "point as independent, which they are not; 1.2 makes the yaw standard deviation match the steps' real errors "
        "on the simulated park (docs/odometry.md)")
    gyro_residual_sigma_voxels: float = Field(
        0.36, gt=0, description="The same for a sweep the gyroscope predicted and deskewed, which registers far better: "
        "0.36 puts the park's EKF NEES in its 95% band for 94% of frames (docs/odometry.md)")
    max_iterations: int = Field(500, ge=1, description="ICP iterations at most")
    convergence: float = Field(1e-4, gt=0, description="ICP stops when the update is smaller than this")
    robustness: RobustnessConfig = Field(default_factory=RobustnessConfig, description="Lost frames, recovery, degeneracy")
    fusion: FusionConfig = Field(default_factory=FusionConfig, description="Wheel odometry and IMU fused with each step")
    laser: LaserMatcherConfig = Field(default_factory=LaserMatcherConfig, description="2D laser scan matching")
    visual: VisualOdometryConfig = Field(default_factory=VisualOdometryConfig, description="Camera odometry")

    @model_validator(mode="after")
    def _ranges_leave_points(self) -> OdometryConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m}): "
                             "no point would be left")
        return self
