"""The shared vocabulary of slamkit: small checked dataclasses that every stage speaks.

Conventions (see DESIGN.md): time is an ``int`` of nanoseconds (``stamp_ns``); a pose is a 4x4
float64 matrix ``T_a_b`` mapping points of frame ``b`` into frame ``a``; quaternions are named
``quat_wxyz``; SI units everywhere. Every type checks shapes and dtypes when built, so bad data
fails here with the field's name instead of deep inside an estimator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from pipeline.errors import BadDataError


def _as_array(owner: str, name: str, value: Any, dtype: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Convert ``value`` to an array of ``dtype`` and check its shape (None matches any size)."""
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise BadDataError(f"{owner}.{name}: cannot be read as {np.dtype(dtype).name}: {exc}") from exc
    if array.shape == shape:  # the usual case, decided without the loop below (a step builds five of these)
        return array
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        wanted = "x".join("N" if s is None else str(s) for s in shape)
        raise BadDataError(f"{owner}.{name}: expected shape ({wanted}), got {array.shape}")
    return array


def _optional_array(owner: str, name: str, value: Any, dtype: Any, length: int) -> np.ndarray | None:
    """Like ``_as_array`` for an optional per-point attribute that must have ``length`` entries."""
    if value is None:
        return None
    return _as_array(owner, name, value, dtype, (length,))


def check_pose(owner: str, name: str, value: Any) -> np.ndarray:
    """Check that ``value`` is a 4x4 homogeneous transform and return it as float64."""
    T = _as_array(owner, name, value, np.float64, (4, 4))
    if not np.isfinite(T.sum()):  # one reduction: NaN or Inf anywhere makes the sum non-finite
        raise BadDataError(f"{owner}.{name}: pose has NaN or Inf entries")
    last = T[3].tolist()  # Python floats: four numpy scalar reads cost more than the conversion
    if abs(last[0]) + abs(last[1]) + abs(last[2]) + abs(last[3] - 1.0) > 1e-8:
        raise BadDataError(f"{owner}.{name}: last row must be [0 0 0 1], got {last}")
    return T


def _check_stamp(owner: str, stamp_ns: Any) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise BadDataError(f"{owner}.stamp_ns: expected int nanoseconds, got {type(stamp_ns).__name__}")
    return int(stamp_ns)


@dataclass(frozen=True)
class PointCloud:
    """A 3D scan in its sensor frame; ``times`` are seconds from the scan's start, per point."""

    stamp_ns: int
    frame_id: str
    points_xyz: np.ndarray
    times: np.ndarray | None = None
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    dropped_invalid: int = 0  # NaN/Inf points removed while decoding
    start_ns: int | None = None  # absolute time of times == 0 (the sweep's first point)
    viewpoint: np.ndarray | None = None  # the sensor's position in the cloud's frame where that is not its origin

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("PointCloud", self.stamp_ns))
        pts = _as_array("PointCloud", "points_xyz", self.points_xyz, np.float64, (None, 3))
        object.__setattr__(self, "points_xyz", pts)
        n = len(pts)
        object.__setattr__(self, "times", _optional_array("PointCloud", "times", self.times, np.float64, n))
        object.__setattr__(
            self, "intensity", _optional_array("PointCloud", "intensity", self.intensity, np.float32, n)
        )
        object.__setattr__(self, "ring", _optional_array("PointCloud", "ring", self.ring, np.uint16, n))

    def __len__(self) -> int:
        return len(self.points_xyz)


@dataclass(frozen=True)
class LaserScan:
    """A planar range scan; beam ``i`` points at ``angle_min + i * angle_increment`` radians."""

    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray | None = None
    time_increment: float = 0.0  # seconds between beams
    scan_time: float = 0.0  # seconds between scans

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("LaserScan", self.stamp_ns))
        ranges = _as_array("LaserScan", "ranges", self.ranges, np.float32, (None,))
        object.__setattr__(self, "ranges", ranges)
        intens = self.intensities
        if intens is not None and len(intens) == 0:
            intens = None
        object.__setattr__(
            self, "intensities", _optional_array("LaserScan", "intensities", intens, np.float32, len(ranges))
        )

    @property
    def angles(self) -> np.ndarray:
        """Bearing of every beam in radians."""
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges), dtype=np.float64)

    @property
    def valid(self) -> np.ndarray:
        """Mask of beams with a finite range inside [range_min, range_max]."""
        r = self.ranges
        return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)

    def points_xy(self) -> np.ndarray:
        """Valid returns as an (N, 2) array of x, y in the scanner frame."""
        mask = self.valid
        r = self.ranges[mask].astype(np.float64)
        a = self.angles[mask]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


class PixelFormat(str, Enum):
    """Pixel encodings slamkit decodes (the ROS ``sensor_msgs/Image`` names)."""

    MONO8 = "mono8"
    RGB8 = "rgb8"
    BGR8 = "bgr8"
    DEPTH_16UC1 = "16UC1"  # depth in Image.depth_units_per_m (millimetres by default)
    DEPTH_32FC1 = "32FC1"  # depth in metres


_PIXEL_LAYOUT: dict[PixelFormat, tuple[Any, int]] = {
    PixelFormat.MONO8: (np.uint8, 1),
    PixelFormat.RGB8: (np.uint8, 3),
    PixelFormat.BGR8: (np.uint8, 3),
    PixelFormat.DEPTH_16UC1: (np.uint16, 1),
    PixelFormat.DEPTH_32FC1: (np.float32, 1),
}


@dataclass(frozen=True)
class Image:
    """A camera image: (H, W) for one channel, (H, W, 3) for colour, in the named pixel format."""

    stamp_ns: int
    frame_id: str
    encoding: PixelFormat
    pixels: np.ndarray
    depth_units_per_m: float = 1000.0  # a 16UC1 depth image's units: ROS's millimetres, TUM's folders 5000

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("Image", self.stamp_ns))
        if not self.depth_units_per_m > 0:
            raise BadDataError(f"Image.depth_units_per_m: must be positive, got {self.depth_units_per_m}")
        encoding = PixelFormat(self.encoding)
        object.__setattr__(self, "encoding", encoding)
        dtype, channels = _PIXEL_LAYOUT[encoding]
        shape: tuple[int | None, ...] = (None, None) if channels == 1 else (None, None, channels)
        object.__setattr__(self, "pixels", _as_array("Image", "pixels", self.pixels, dtype, shape))

    @property
    def is_depth(self) -> bool:
        return self.encoding in (PixelFormat.DEPTH_16UC1, PixelFormat.DEPTH_32FC1)

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32, NaN where the sensor gave no depth (0 or non-finite)."""
        if not self.is_depth:
            raise BadDataError(f"Image.depth_m: image is {self.encoding.value}, not a depth image")
        depth = self.pixels.astype(np.float32)
        if self.encoding is PixelFormat.DEPTH_16UC1:
            depth *= np.float32(1.0 / self.depth_units_per_m)
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole intrinsics: K (3x3), distortion D, projection P (3x4), image size, and R (3x3), the
    rotation from the raw camera into the rectified one (identity for a lone or rectified camera)."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    P: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("CameraInfo", self.stamp_ns))
        object.__setattr__(self, "K", _as_array("CameraInfo", "K", self.K, np.float64, (3, 3)))
        object.__setattr__(self, "D", _as_array("CameraInfo", "D", self.D, np.float64, (None,)))
        object.__setattr__(self, "P", _as_array("CameraInfo", "P", self.P, np.float64, (3, 4)))
        object.__setattr__(self, "R", _as_array("CameraInfo", "R", self.R, np.float64, (3, 3)))

    @property
    def stereo_baseline_m(self) -> float:
        """Baseline of a rectified right camera from P (Tx = -fx * B); 0 for a left/mono camera."""
        fx = self.P[0, 0]
        return float(-self.P[0, 3] / fx) if fx else 0.0


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading in its sensor frame: rad/s, m/s^2, and the orientation if the IMU gives one."""

    stamp_ns: int
    frame_id: str
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray
    quat_wxyz: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("ImuSample", self.stamp_ns))
        object.__setattr__(
            self, "angular_velocity", _as_array("ImuSample", "angular_velocity", self.angular_velocity, np.float64, (3,))
        )
        object.__setattr__(
            self,
            "linear_acceleration",
            _as_array("ImuSample", "linear_acceleration", self.linear_acceleration, np.float64, (3,)),
        )
        if self.quat_wxyz is not None:
            object.__setattr__(self, "quat_wxyz", _as_array("ImuSample", "quat_wxyz", self.quat_wxyz, np.float64, (4,)))


@dataclass(frozen=True)
class WheelOdometry:
    """A wheel-odometry reading: the pose of ``child_frame`` in ``frame_id`` and its twist."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    T_odom_base: np.ndarray
    twist_linear: np.ndarray  # m/s in the child frame
    twist_angular: np.ndarray  # rad/s in the child frame
    pose_covariance: np.ndarray  # 6x6, order x y z roll pitch yaw (ROS convention)
    twist_covariance: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("WheelOdometry", self.stamp_ns))
        object.__setattr__(self, "T_odom_base", check_pose("WheelOdometry", "T_odom_base", self.T_odom_base))
        for name, shape in (
            ("twist_linear", (3,)),
            ("twist_angular", (3,)),
            ("pose_covariance", (6, 6)),
            ("twist_covariance", (6, 6)),
        ):
            object.__setattr__(self, name, _as_array("WheelOdometry", name, getattr(self, name), np.float64, shape))


@dataclass(frozen=True)
class TransformStamped:
    """``T_parent_child`` at a time: maps points of ``child_frame`` into ``parent_frame``."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    T_parent_child: np.ndarray
    static: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("TransformStamped", self.stamp_ns))
        object.__setattr__(
            self, "T_parent_child", check_pose("TransformStamped", "T_parent_child", self.T_parent_child)
        )


@dataclass(frozen=True)
class PoseStamped:
    """The pose of a body in ``frame_id`` (``T_frame_body``), with an optional 6x6 covariance."""

    stamp_ns: int
    frame_id: str
    T: np.ndarray
    covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("PoseStamped", self.stamp_ns))
        object.__setattr__(self, "T", check_pose("PoseStamped", "T", self.T))
        if self.covariance is not None:
            object.__setattr__(
                self, "covariance", _as_array("PoseStamped", "covariance", self.covariance, np.float64, (6, 6))
            )


@dataclass(frozen=True)
class Trajectory:
    """A time-ordered sequence of poses of one body in one frame."""

    stamps_ns: np.ndarray  # (N,) int64, strictly increasing
    poses: np.ndarray  # (N, 4, 4) float64
    frame_id: str = "map"

    def __post_init__(self) -> None:
        stamps = _as_array("Trajectory", "stamps_ns", self.stamps_ns, np.int64, (None,))
        poses = _as_array("Trajectory", "poses", self.poses, np.float64, (len(stamps), 4, 4))
        if len(stamps) > 1 and np.any(np.diff(stamps) <= 0):
            bad = int(np.argmax(np.diff(stamps) <= 0)) + 1
            raise BadDataError(f"Trajectory.stamps_ns: not strictly increasing at index {bad}")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "poses", poses)

    @classmethod
    def from_poses(cls, poses: list[PoseStamped], frame_id: str | None = None) -> Trajectory:
        """Build from PoseStamped in time order (the frame is taken from the first pose)."""
        if not poses:
            return cls(np.zeros(0, np.int64), np.zeros((0, 4, 4)), frame_id or "map")
        return cls(
            np.array([p.stamp_ns for p in poses], dtype=np.int64),
            np.stack([p.T for p in poses]),
            frame_id or poses[0].frame_id,
        )

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def positions_xyz(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def path_length_m(self) -> float:
        """Distance travelled along the positions."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions_xyz, axis=0), axis=1).sum())


@dataclass(frozen=True)
class OdometryStep:
    """One odometry result: the pose, the control u_t since the previous step, and its covariance.

    ``T_odom_base`` is the base's pose in the odometry frame (the base at the first frame) at
    ``stamp_ns``; ``T_delta`` is u_t, the base's motion since the previous step, expressed in the
    previous base frame; ``covariance`` is the 6x6 covariance of u_t in the order x, y, z, roll,
    pitch, yaw (a perturbation on the right of T_delta).
    """

    index: int
    stamp_ns: int
    T_odom_base: np.ndarray
    T_delta: np.ndarray
    covariance: np.ndarray
    deskewed: bool = False
    guess: str = "constant_velocity"  # where the initial guess came from: wheel_odometry, imu, ...

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _check_stamp("OdometryStep", self.stamp_ns))
        object.__setattr__(self, "T_odom_base", check_pose("OdometryStep", "T_odom_base", self.T_odom_base))
        object.__setattr__(self, "T_delta", check_pose("OdometryStep", "T_delta", self.T_delta))
        object.__setattr__(self, "covariance", _as_array("OdometryStep", "covariance", self.covariance, np.float64, (6, 6)))


class SensorKind(str, Enum):
    """The primary sensor a frame is built around."""

    LIDAR = "lidar"
    SCAN = "scan"
    CAMERA = "camera"
    LANDMARKS = "landmarks"  # a log of controls and landmark observations (features already extracted)


@dataclass
class SensorFrame:
    """One primary sensor message with everything the later stages need about that instant.

    ``imu`` and ``wheel_odometry`` hold the samples received since the previous frame (up to and
    including this frame's stamp); ``T_base_sensor`` is the sensor's extrinsics from TF (None when
    TF does not connect the sensor frame to the base frame); ``ground_truth`` is the ground-truth
    pose of the base at the frame's stamp, when the log has one, and ``sweep_truth`` the same at the
    sweep's first and last points where those are other instants (odometry may report its pose there).
    """

    index: int
    stamp_ns: int
    topic: str
    kind: SensorKind
    data: PointCloud | LaserScan | Image
    imu: list[ImuSample] = field(default_factory=list)
    wheel_odometry: list[WheelOdometry] = field(default_factory=list)
    T_base_sensor: np.ndarray | None = None
    ground_truth: PoseStamped | None = None
    camera_info: CameraInfo | None = None
    depth: Image | None = None
    T_base_imu: np.ndarray | None = None  # the IMU's extrinsics from TF, when the frame has IMU samples
    stereo_right: Image | None = None  # the right image of a rectified pair whose left image is ``data``
    stereo_right_info: CameraInfo | None = None  # its CameraInfo (P gives the baseline)
    sweep_truth: tuple[PoseStamped, ...] = ()

    def truth_at(self, stamp_ns: int) -> PoseStamped | None:
        """The ground truth at ``stamp_ns``: the stamp's, or the sweep's first or last point's (None: not known)."""
        return next((t for t in (self.ground_truth, *self.sweep_truth) if t is not None and t.stamp_ns == stamp_ns),
                    None)

    def __post_init__(self) -> None:
        self.stamp_ns = _check_stamp("SensorFrame", self.stamp_ns)
        self.kind = SensorKind(self.kind)
        if self.T_base_sensor is not None:
            self.T_base_sensor = check_pose("SensorFrame", "T_base_sensor", self.T_base_sensor)
        if self.T_base_imu is not None:
            self.T_base_imu = check_pose("SensorFrame", "T_base_imu", self.T_base_imu)


@dataclass(frozen=True)
class LandmarkObservation:
    """A landmark seen from the base: ``z`` its (x, y) in the base frame (metres), ``R`` their 2x2
    covariance.

    ``signature`` is an optional scalar that tells landmarks apart (a trunk's radius, ...) with its
    variance, ``descriptor`` an optional appearance vector (ORB, SIFT); ``landmark_id`` is the log's
    id when it has one: the correspondence when it is known, or the truth an unknown-correspondence
    run is scored against.
    """

    z: np.ndarray
    R: np.ndarray
    signature: float | None = None
    signature_variance: float = 0.0
    landmark_id: int | None = None
    descriptor: np.ndarray | None = None

    def __post_init__(self) -> None:
        z = _as_array("LandmarkObservation", "z", self.z, np.float64, (2,))
        R = _as_array("LandmarkObservation", "R", self.R, np.float64, (2, 2))
        if not np.isfinite(z.sum() + R.sum()):
            raise BadDataError("LandmarkObservation: z or R has NaN or Inf entries")
        (a, b), (c, d) = R.tolist()
        if abs(b - c) > 1e-9 * (abs(a) + abs(d)) or a <= 0 or a * d - b * c <= 0:  # 2x2: SPD iff a > 0, det > 0
            raise BadDataError(f"LandmarkObservation.R: must be symmetric positive definite, got {R.tolist()}")
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "R", R)


@dataclass(frozen=True)
class LandmarkFrame:
    """One step of a landmark log: the control that reached this pose and what was seen from it.

    ``control`` is an OdometryStep (its T_delta is u_t, its covariance that of u_t); ``scanned`` is
    False when the sensor did not fire at this pose, so no landmark was expected to be seen.
    ``ground_truth`` is the base's planar pose when the log has one.
    """

    index: int
    stamp_ns: int
    control: OdometryStep
    observations: tuple[LandmarkObservation, ...] = ()
    scanned: bool = True
    ground_truth: np.ndarray | None = None


@dataclass
class PoseRecord:
    """One pose of an estimate: planar (x, y, yaw) with its 3x3 covariance, and the full pose ``T``
    where the estimator has one (the 3D graph)."""

    stamp_ns: int
    pose: np.ndarray
    covariance: np.ndarray
    T: np.ndarray | None = None


@dataclass(frozen=True)
class VisualKeyframe:
    """A camera keyframe as the visual odometry made it, for a bundle-adjusting estimator.

    ``point_ids`` name the map points the keyframe observed (the odometry's own association), at
    ``pixels`` (N, 2, undistorted) with position sigma ``sigma_px``; ``depth`` (N,) is the keypoint's
    own depth (RGB-D or stereo; NaN where it has none) with sigma ``depth_sigma``. ``points_odom``
    (N, 3) are the points' positions in the odometry frame as the odometry knows them,
    ``descriptors`` their descriptors (``norm`` an OpenCV norm) and ``colours`` (N, 3) RGB bytes.
    ``T_base_cam`` is the camera in the base, ``K`` its intrinsics, ``baseline_m`` a stereo pair's
    baseline (None for RGB-D).
    """

    frame_index: int
    T_odom_cam: np.ndarray
    T_base_cam: np.ndarray
    K: np.ndarray
    baseline_m: float | None
    point_ids: np.ndarray
    pixels: np.ndarray
    sigma_px: np.ndarray
    depth: np.ndarray
    depth_sigma: np.ndarray
    points_odom: np.ndarray
    descriptors: np.ndarray
    norm: int
    colours: np.ndarray


@dataclass(frozen=True)
class EstimatorInput:
    """What an estimator is given for one frame, whatever the backend: the control, the landmark
    observations (in the base frame), and the frame's points in the base frame where it has them.

    ``scanned`` is False when the sensor did not fire at this pose (no landmark was expected).
    """

    index: int
    stamp_ns: int
    control: OdometryStep
    observations: tuple[LandmarkObservation, ...] = ()
    points_base: np.ndarray | None = None
    scanned: bool = True
    keyframe: VisualKeyframe | None = None  # a camera frame the visual odometry made a keyframe


@dataclass
class Estimate:
    """What an estimator produced: the path with its covariances, the map, and what it decided.

    ``associations`` are the (frame, landmark id, observation) pairs the map was built from;
    ``decisions`` say what became of every observation given, by (frame, index in the frame's
    observations, landmark id or None), so evaluation can score the association against labels the
    estimator never saw; ``nis`` holds the normalized innovation squared of each correction.
    """

    trajectory: list[PoseRecord]
    landmarks: list[dict] = field(default_factory=list)
    associations: list[tuple[int, int, LandmarkObservation]] = field(default_factory=list)
    decisions: list[tuple[int, int, int | None]] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    nis_dof: int = 2
    loop_closures: list[tuple[int, int, np.ndarray, np.ndarray]] = field(default_factory=list)  # (old, new, T, 6x6 cov)
    metrics: dict = field(default_factory=dict)
    sparse_points: np.ndarray | None = None  # (N, 3) a visual map's points in the map frame
    sparse_colours: np.ndarray | None = None  # (N, 3) their RGB bytes
