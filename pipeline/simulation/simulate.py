"""``simulate(config, out)``: write a ROS 2 MCAP log of a simulated drive with exact ground truth.

Every message is written in log-time order. The landmark list is stored as an MCAP attachment
``landmarks.json`` (media type ``application/json``) of this schema, ``slamkit.landmarks/1``::

    {"schema": "slamkit.landmarks/1", "frame_id": "map", "world": "park",
     "landmarks": [{"id": 0, "kind": "trunk", "position": [x, y, z], "radius": 0.3}, ...]}

where ``position`` is the base centre of a pole or trunk on the ground, or a building/wall corner
at ground level, in metres in the map frame. A metadata record ``slamkit.simulation`` holds the
resolved config as JSON under ``config``.
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.motion_models import VelocityNoise, velocity_motion
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_pose
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.simulation.config import (CameraConfig, GroundTruthConfig, ImuConfig, LaserConfig, LidarConfig,
                                       SimulationConfig)
from pipeline.simulation.sensors import (
    R_BASE_OPTICAL,
    LidarPattern,
    Scene,
    camera_matrix,
    imu_samples,
    laser_scan_ranges,
    lidar_sweep,
    mount,
    pixel_rays,
    render,
)
from pipeline.simulation.trajectory import (
    HANDHELD_SPEED_MPS,
    TRACK_RATE_HZ,
    PoseTrack,
    carried_by_hand,
    follow_route,
    track_from_file,
)
from pipeline.simulation.world import BUILDERS, DEFAULT_LOOKAHEAD_M, DEFAULT_SPEED_MPS, World, ground_following
from pipeline.types import CameraInfo, Image, ImuSample, LaserScan, PixelFormat, PoseStamped, TransformStamped, WheelOdometry

LANDMARK_SCHEMA = "slamkit.landmarks/1"


@dataclass
class SimulationResult:
    """What a simulation wrote: the log, the world, the true track and message counts per topic."""

    path: Path
    world: World
    track: PoseTrack
    messages: dict[str, int] = field(default_factory=dict)

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.track.positions, axis=0), axis=1).sum())


def build_world_and_track(config: SimulationConfig) -> tuple[World, PoseTrack]:
    """The world and the true track: along the world's own route, or a trajectory file's."""
    builder = BUILDERS[config.world]
    motion = config.motion
    if motion.trajectory_file is not None:
        track = track_from_file(Path(motion.trajectory_file), motion.trajectory_format, config.duration_s)
        world = builder(config.seed, route=track.positions[:: int(TRACK_RATE_HZ // 2), :2],
                        ground=ground_following(track.positions))
        return world, track
    world = builder(config.seed)
    handheld = motion.profile == "handheld"
    speed = motion.speed_mps or (HANDHELD_SPEED_MPS if handheld else DEFAULT_SPEED_MPS[config.world])
    noise = VelocityNoise(*motion.alphas)
    lookahead = motion.lookahead_m or DEFAULT_LOOKAHEAD_M[config.world]
    track = follow_route(world.route_xy, config.duration_s, speed, motion.control_rate_hz, lookahead, noise,
                         world.ground_height, np.random.default_rng([config.seed, 10]))
    if handheld:
        track = carried_by_hand(track, world.ground_height, np.random.default_rng([config.seed, 11]))
    return world, track


def wheel_odometry(track: PoseTrack, config: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    """Planar poses (x, y, theta) in odom, on the track's time grid, starting at the origin.

    Along a route these integrate the commanded controls, whose gap to the executed ones is the
    motion noise; along a file's trajectory they integrate its planar steps with 2% / 5% noise.
    """
    dt = 1.0 / TRACK_RATE_HZ
    n = len(track.times_s)
    poses = np.zeros((n, 3))
    if track.commanded is not None:
        for i, (v, omega) in enumerate(track.commanded):
            poses[i + 1] = velocity_motion(poses[i], v, omega, dt)
        return poses
    R, p = track.at(track.times_s)
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    for i in range(n - 1):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        dx, dy = p[i + 1, :2] - p[i, :2]
        forward, left = c * dx + s * dy, -s * dx + c * dy
        dtheta = (yaw[i + 1] - yaw[i]) * (1 + 0.05 * rng.standard_normal())
        scale = 1 + 0.02 * rng.standard_normal()
        cth, sth = np.cos(poses[i, 2]), np.sin(poses[i, 2])
        poses[i + 1] = poses[i] + (scale * (cth * forward - sth * left), scale * (sth * forward + cth * left), dtheta)
    return poses


def _times(rate_hz: float, duration_s: float, span_s: float = 0.0) -> np.ndarray:
    """Sample times of a sensor at ``rate_hz`` whose ``span_s``-long sample ends within the duration."""
    return np.arange(0.0, duration_s - span_s + 1e-9, 1.0 / rate_hz)


Events = Iterator[tuple[float, Callable[[], None]]]  # one sensor's (log time in s, write it) in time order


@dataclass
class _Log:
    """What every sensor's events write with: the writer, the scene and track, the log's clock, the
    extrinsics, and the count of messages per topic."""

    w: Ros2LogWriter
    scene: Scene
    track: PoseTrack
    duration: float
    t0_ns: int
    T_base: dict[str, np.ndarray]
    result: SimulationResult

    def ns(self, t: float) -> int:
        return self.t0_ns + int(round(t * 1e9))

    def count(self, topic: str) -> None:
        self.result.messages[topic] = self.result.messages.get(topic, 0) + 1


def simulate(config: SimulationConfig, out: str | Path, progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Simulate ``config`` into the MCAP file ``out``; ``progress`` gets the simulated seconds."""
    out = Path(out)
    if out.exists() and out.is_dir():
        raise BadConfigError(f"--out {out} is a directory; give a file name such as {out / 'log.mcap'}")
    world, track = build_world_and_track(config)
    result = SimulationResult(out, world, track)
    with Ros2LogWriter(out) as w:
        statics = _static_transforms(config, config.start_time_ns)
        w.write_tf(statics, static=True)
        log = _Log(w, Scene(world), track, min(config.duration_s, track.duration_s), config.start_time_ns,
                   {t.child_frame: t.T_parent_child for t in statics}, result)
        log.count("/tf_static")
        # Merge every sensor's events by log time; ties keep the order of the emitters.
        emitters = _emitters(config, log)
        merged = heapq.merge(*[((t, order, emit) for t, emit in events) for order, events in enumerate(emitters)],
                             key=lambda item: (item[0], item[1]))
        for t, _, emit in merged:
            emit()
            if progress is not None:
                progress(t)
        w.add_attachment("landmarks.json", "application/json", landmarks_json(world).encode(), config.start_time_ns)
        w.add_metadata("slamkit.simulation", {"config": config.model_dump_json(), "world": world.name,
                                              "landmarks": str(len(world.landmarks))})
    return result


def _emitters(config: SimulationConfig, log: _Log) -> list[Events]:
    """Each enabled sensor's events, in a fixed order (it breaks ties of log time); one random stream
    per sensor, so enabling one does not change another's noise."""
    def rng(k: int) -> np.random.Generator:
        return np.random.default_rng([config.seed, 100 + k])

    emitters: list[Events] = []
    if config.lidar.enabled:
        emitters.append(_lidar_events(log, config.lidar, rng(1)))
    if config.laser.enabled:
        emitters.append(_laser_events(log, config.laser, rng(2)))
    for camera, stereo, k in ((config.rgbd, False, 3), (config.stereo, True, 4)):
        if camera.enabled:
            emitters.append(_camera_events(log, camera, stereo, rng(k)))
    if config.imu.enabled:
        emitters.append(_imu_events(log, config.imu, rng(5)))
    if config.wheel_odometry:
        emitters.append(_odometry_events(log, config, rng(6)))
    emitters.append(_truth_events(log, config.ground_truth))
    return emitters


def _lidar_events(log: _Log, lidar: LidarConfig, rng: np.random.Generator) -> Events:
    """A sweep per turn (or per ``frame_rate_hz``), logged when its last point is."""
    pattern = LidarPattern.of(lidar)
    for t in _times(lidar.frame_rate_hz or lidar.rate_hz, log.duration, 1.0 / lidar.rate_hz):
        def emit(t: float = t) -> None:
            points = lidar_sweep(log.scene, log.track, t, lidar, pattern, log.T_base[lidar.frame], rng)
            log.w.write_pointcloud(lidar.topic, points, log.ns(t), lidar.frame, log_time_ns=log.ns(t + 1.0 / lidar.rate_hz),
                                   height=lidar.beams)
            log.count(lidar.topic)
        yield t + 1.0 / lidar.rate_hz, emit


def _laser_events(log: _Log, laser: LaserConfig, rng: np.random.Generator) -> Events:
    """A planar scan per turn, with its beams' time increment."""
    for t in _times(laser.rate_hz, log.duration, 1.0 / laser.rate_hz):
        def emit(t: float = t) -> None:
            ranges = laser_scan_ranges(log.scene, log.track, t, laser, log.T_base[laser.frame], rng)
            scan = LaserScan(log.ns(t), laser.frame, -np.pi, 2 * np.pi / laser.beams, 0.1, laser.max_range_m,
                             ranges, time_increment=1.0 / laser.beams / laser.rate_hz, scan_time=1.0 / laser.rate_hz)
            log.w.write_scan(laser.topic, scan)
            log.count(laser.topic)
        yield t + 1.0 / laser.rate_hz, emit


def _imu_events(log: _Log, imu: ImuConfig, rng: np.random.Generator) -> Events:
    """Gyroscope and accelerometer samples with their constant biases (drawn first) and noise."""
    gyro_bias, accel_bias = imu.gyro_bias * rng.standard_normal(3), imu.accel_bias * rng.standard_normal(3)
    imu_times = _times(imu.rate_hz, log.duration)
    gyro, accel = imu_samples(log.track, imu_times, imu, log.T_base[imu.frame], gyro_bias, accel_bias, rng)
    for i, t in enumerate(imu_times):
        def emit(i: int = i, t: float = t) -> None:
            log.w.write_imu(imu.topic, ImuSample(log.ns(t), imu.frame, gyro[i], accel[i]))
            log.count(imu.topic)
        yield t, emit


def _odometry_events(log: _Log, config: SimulationConfig, rng: np.random.Generator) -> Events:
    """Wheel odometry (planar, with its twist) and the odom -> base_link transform."""
    odometry = config.odometry
    planar = wheel_odometry(log.track, config, rng)
    commanded = log.track.commanded
    for t in _times(odometry.rate_hz, log.duration):
        def emit(t: float = t) -> None:
            i = int(round(t * TRACK_RATE_HZ))
            T = planar_pose(*planar[min(i, len(planar) - 1)])
            v, omega = (0.0, 0.0) if commanded is None else commanded[min(i, len(commanded) - 1)]
            cov = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.01])  # planar: z, roll, pitch unknown
            log.w.write_odometry(odometry.topic, WheelOdometry(log.ns(t), "odom", "base_link", T, np.array([v, 0, 0]),
                                                               np.array([0, 0, omega]), cov, cov))
            log.w.write_tf([TransformStamped(log.ns(t), "odom", "base_link", T)])
            log.count(odometry.topic)
            log.count("/tf")
        yield t, emit


def _truth_events(log: _Log, truth: GroundTruthConfig) -> Events:
    """The base's true pose in the map."""
    for t in _times(truth.rate_hz, log.duration):
        def emit(t: float = t) -> None:
            log.w.write_pose(truth.topic, PoseStamped(log.ns(t), "map", log.track.matrices(np.array([t]))[0]))
            log.count(truth.topic)
        yield t, emit


def landmarks_json(world: World) -> str:
    """The landmark list in the ``slamkit.landmarks/1`` schema."""
    return json.dumps({
        "schema": LANDMARK_SCHEMA,
        "frame_id": "map",
        "world": world.name,
        "landmarks": [{"id": lm.id, "kind": lm.kind, "position": list(lm.position_xyz), "radius": lm.radius_m}
                      for lm in world.landmarks],
    })


def _static_transforms(config: SimulationConfig, t0_ns: int) -> list[TransformStamped]:
    statics = [
        TransformStamped(t0_ns, "base_link", config.lidar.frame, mount(config.lidar.mount_xyz), static=True),
        TransformStamped(t0_ns, "base_link", config.laser.frame, mount(config.laser.mount_xyz), static=True),
        TransformStamped(t0_ns, "base_link", config.imu.frame, mount(config.imu.mount_xyz), static=True),
        TransformStamped(t0_ns, "base_link", config.rgbd.frame, mount(config.rgbd.mount_xyz, R_BASE_OPTICAL), static=True),
    ]
    left = mount(config.stereo.mount_xyz, R_BASE_OPTICAL)
    right = left.copy()
    right[:3, 3] += R_BASE_OPTICAL[:, 0] * config.stereo.baseline_m  # along the left camera's x axis
    left[:3, :3] = left[:3, :3] @ _raw_to_rectified(config.stereo, 0)
    right[:3, :3] = right[:3, :3] @ _raw_to_rectified(config.stereo, 1)
    statics.append(TransformStamped(t0_ns, "base_link", config.stereo.frame, left, static=True))
    statics.append(TransformStamped(t0_ns, "base_link", _right_frame(config.stereo), right, static=True))
    return statics


def _right_frame(camera: CameraConfig) -> str:
    return camera.frame.replace("left", "right") if "left" in camera.frame else camera.frame + "_right"


def _raw_to_rectified(camera: CameraConfig, index: int) -> np.ndarray:
    """R of a stereo camera's CameraInfo (raw optical frame to rectified): the left camera (index 0)
    turned toward +x by the toe-in, the right one toward -x."""
    angle = np.radians(camera.toe_in_deg) * (1.0 if index == 0 else -1.0)
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _raw_pixel_rays(camera: CameraConfig, K: np.ndarray) -> np.ndarray:
    """Unit ray of every pixel centre of a raw image through the lens's distortion, (H, W, 3) in
    the raw optical frame: the images are cast as the lens sees them, not warped from ideal ones."""
    u, v = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    pixels = np.stack((u, v), axis=-1).reshape(-1, 1, 2)
    normalized = cv2.undistortPoints(pixels, K, np.array(camera.distortion)).reshape(-1, 2)
    rays = np.column_stack((normalized, np.ones(len(normalized)))).reshape(camera.height, camera.width, 3)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _camera_events(log: _Log, camera: CameraConfig, stereo: bool, rng: np.random.Generator) -> Events:
    """RGB-D (colour, 16UC1 depth, camera info) or stereo (left and right mono, camera infos)."""
    K = camera_matrix(camera)
    rays = _raw_pixel_rays(camera, K) if any(camera.distortion) else pixel_rays(camera)
    D = np.array(camera.distortion)
    views = [(camera.frame, "")]
    if stereo:
        views = [(camera.frame, "/left"), (_right_frame(camera), "/right")]
    for t in _times(camera.rate_hz, log.duration):
        def emit(t: float = t) -> None:
            T_map_base = log.track.matrices(np.array([t]))[0]
            for index, (frame, suffix) in enumerate(views):
                colour, depth = render(log.scene, T_map_base @ log.T_base[frame], rays, camera.max_depth_m)
                P = np.hstack((K, np.array([[-camera.fx * camera.baseline_m * index], [0.0], [0.0]])))
                R = _raw_to_rectified(camera, index) if stereo else np.eye(3)
                info = CameraInfo(log.ns(t), frame, camera.width, camera.height, K, D, "plumb_bob", P, R)
                prefix = f"{camera.topic}{suffix}"
                log.w.write_camera_info(f"{prefix}/camera_info", info)
                if stereo:
                    mono = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
                    log.w.write_image(f"{prefix}/image", Image(log.ns(t), frame, PixelFormat.MONO8, mono))
                else:
                    log.w.write_image(f"{prefix}/image", Image(log.ns(t), frame, PixelFormat.BGR8, colour))
                    noisy = depth + camera.depth_noise * depth**2 * rng.standard_normal(depth.shape)
                    millimetres = np.where(np.isfinite(noisy), np.round(noisy * 1000), 0).clip(0, 65535).astype(np.uint16)
                    log.w.write_image(f"{prefix}/depth", Image(log.ns(t), frame, PixelFormat.DEPTH_16UC1, millimetres))
                    log.count(f"{prefix}/depth")
                log.count(f"{prefix}/image")
        yield t, emit
