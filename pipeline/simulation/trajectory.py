"""The robot's true motion: the velocity motion model along a route, or poses from a TUM/KITTI file.

Either way the result is a ``PoseTrack``: poses of base_link in map sampled densely, interpolated
(linear translation, slerp rotation) at any time, so each LiDAR column can be cast from the pose
at its own time. Along a route, the commanded controls come from a pure-pursuit follower and the
executed ones carry the alpha noise; wheel odometry later integrates the commanded ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.geometry import wrap_angle
from pipeline.motion_models import VelocityNoise, sample_executed_controls, velocity_motion
from pipeline.errors import BadConfigError
from pipeline.simulation.world import GroundHeight

TRACK_RATE_HZ = 200.0  # samples of the true trajectory per second
HANDHELD_SPEED_MPS = 1.4  # walking pace
_KITTI_CAMERA_TO_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # base axes in camera axes


@dataclass
class PoseTrack:
    """True poses of base_link in map at ``times_s`` (from the start), interpolable anywhere between."""

    times_s: np.ndarray
    positions: np.ndarray  # (N, 3)
    rotations: Rotation  # N rotations
    commanded: np.ndarray | None = None  # (N-1, 2): commanded v, omega over each sample interval (route mode)

    def __post_init__(self) -> None:
        self._slerp = Slerp(self.times_s, self.rotations)

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation matrices (N, 3, 3) and positions (N, 3) at times ``t`` (clamped to the track)."""
        t = np.clip(np.asarray(t, dtype=np.float64), self.times_s[0], self.times_s[-1])
        positions = np.column_stack([np.interp(t, self.times_s, self.positions[:, i]) for i in range(3)])
        return self._slerp(t).as_matrix(), positions

    def matrices(self, t: np.ndarray) -> np.ndarray:
        """4x4 poses T_map_base at times ``t``."""
        R, p = self.at(t)
        T = np.zeros((len(R), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
        return T


def _terrain_attitude(x: np.ndarray, y: np.ndarray, theta: np.ndarray, ground: GroundHeight) -> Rotation:
    """Yaw theta with the pitch and roll of a vehicle resting on the ground at (x, y)."""
    h = 0.5
    forward = np.column_stack((np.cos(theta), np.sin(theta)))
    left = np.column_stack((-np.sin(theta), np.cos(theta)))
    ahead, behind = ground(x + h * forward[:, 0], y + h * forward[:, 1]), ground(x - h * forward[:, 0], y - h * forward[:, 1])
    slope_f = (ahead - behind) / (2 * h)
    slope_l = (ground(x + h * left[:, 0], y + h * left[:, 1]) - ground(x - h * left[:, 0], y - h * left[:, 1])) / (2 * h)
    return Rotation.from_euler("ZYX", np.column_stack((theta, -np.arctan(slope_f), np.arctan(slope_l))))


def _pursuit_control(pose: np.ndarray, route: np.ndarray, index: int, lookahead: float, speed: float,
                     max_omega: float) -> tuple[float, float, int]:
    """Commanded (v, omega) steering towards the route point ``lookahead`` ahead; the new route index."""
    n = len(route)
    window = (index + np.arange(0, 200)) % n
    nearest = window[int(np.argmin(np.linalg.norm(route[window] - pose[:2], axis=1)))]
    target = nearest
    while np.linalg.norm(route[target] - pose[:2]) < lookahead:
        target = (target + 1) % n
        if target == nearest:
            break
    dx, dy = route[target] - pose[:2]
    alpha = float(wrap_angle(np.arctan2(dy, dx) - pose[2]))
    omega = float(np.clip(2.0 * speed * np.sin(alpha) / max(lookahead, 1e-6), -max_omega, max_omega))
    return speed, omega, int(nearest)


def follow_route(route: np.ndarray, duration_s: float, speed: float, control_rate_hz: float, lookahead: float,
                 noise: VelocityNoise, ground: GroundHeight, rng: np.random.Generator) -> PoseTrack:
    """Drive the route (repeating a closed loop) with the velocity motion model and its noise."""
    loop = route[:-1] if np.allclose(route[0], route[-1]) else route
    heading = np.arctan2(*(loop[1] - loop[0])[::-1])
    pose = np.array([loop[0, 0], loop[0, 1], heading])
    dt_control = 1.0 / control_rate_hz
    substeps = max(1, int(round(TRACK_RATE_HZ / control_rate_hz)))
    dt = dt_control / substeps
    steps = int(np.ceil(duration_s / dt_control))
    samples = [pose.copy()]
    commanded = []
    index = 0
    for _ in range(steps):
        v, omega, index = _pursuit_control(pose, loop, index, lookahead, speed, max_omega=1.5)
        commanded += [(v, omega)] * substeps
        v_exec, omega_exec, gamma = sample_executed_controls(v, omega, noise, rng)
        for _ in range(substeps):
            # gamma, the textbook's final rotation, is spread over the step so the track stays continuous.
            pose = velocity_motion(pose, v_exec, omega_exec, dt, gamma)
            samples.append(pose.copy())
    planar = np.array(samples)
    planar[:, 2] = np.unwrap(planar[:, 2])
    times = np.arange(len(planar)) * dt
    z = ground(planar[:, 0], planar[:, 1])
    rotations = _terrain_attitude(planar[:, 0], planar[:, 1], planar[:, 2], ground)
    return PoseTrack(times, np.column_stack((planar[:, :2], z)), rotations, np.array(commanded))


def _yaw_swings(times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Look-around yaw (rad): swings to alternating sides, 40-60 degrees each, each reached within
    0.8-1.2 s on a minimum-jerk profile (peak rates of about 200 degrees per second)."""
    knots_t, knots_yaw, side = [0.0], [0.0], 1.0
    while knots_t[-1] < times[-1]:
        knots_t.append(knots_t[-1] + rng.uniform(0.8, 1.2))
        knots_yaw.append(side * np.radians(rng.uniform(40.0, 60.0)))
        side = -side
    segment = np.clip(np.searchsorted(knots_t, times, side="right") - 1, 0, len(knots_t) - 2)
    t0, t1 = np.take(knots_t, segment), np.take(knots_t, segment + 1)
    tau = np.clip((times - t0) / (t1 - t0), 0.0, 1.0)
    blend = tau**3 * (10 - 15 * tau + 6 * tau**2)
    return np.take(knots_yaw, segment) + blend * (np.take(knots_yaw, segment + 1) - np.take(knots_yaw, segment))


def carried_by_hand(track: PoseTrack, ground: GroundHeight, rng: np.random.Generator) -> PoseTrack:
    """The route walked with a carried sensor (a handheld or backpack rig, base_link at the carrier's
    feet): the walking direction's yaw plus look-around swings, pitch and roll of up to about 10
    degrees (two incommensurate sways each), and a 3 cm step bob at 1.8 Hz."""
    t = track.times_s
    heading = track.rotations.as_euler("ZYX")[:, 0]
    phases = rng.uniform(0, 2 * np.pi, 5)
    pitch = np.radians(7.0 * np.sin(2 * np.pi * 0.45 * t + phases[0]) + 3.0 * np.sin(2 * np.pi * 1.1 * t + phases[1]))
    roll = np.radians(5.0 * np.sin(2 * np.pi * 0.6 * t + phases[2]) + 2.0 * np.sin(2 * np.pi * 1.7 * t + phases[3]))
    yaw = np.unwrap(heading) + _yaw_swings(t, rng)
    positions = track.positions.copy()
    positions[:, 2] = ground(positions[:, 0], positions[:, 1]) + 0.03 * np.sin(2 * np.pi * 1.8 * t + phases[4])
    return PoseTrack(t, positions, Rotation.from_euler("ZYX", np.column_stack((yaw, pitch, roll))))


def read_trajectory_file(path: Path, fmt: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Times (s from the start) and 4x4 poses of base_link from a TUM or KITTI file.

    KITTI poses are of the left camera (x right, y down, z forward); they are turned into a base
    frame (x forward, y left, z up). KITTI times come from a ``times.txt`` or ``*_times.txt``
    beside the file when there is one, else 10 Hz is assumed.
    """
    if not path.exists():
        raise BadConfigError(f"trajectory file {path} not found")
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as exc:
        raise BadConfigError(f"{path}: not a TUM or KITTI trajectory: {exc}") from exc
    if fmt == "auto":
        fmt = "kitti" if rows.shape[1] == 12 else "tum" if rows.shape[1] == 8 else ""
    if fmt == "tum" and rows.shape[1] == 8:
        times = rows[:, 0] - rows[0, 0]
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, 3] = rows[:, 1:4]
        poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # qx qy qz qw
    elif fmt == "kitti" and rows.shape[1] == 12:
        camera = np.tile(np.eye(4), (len(rows), 1, 1))
        camera[:, :3, :4] = rows.reshape(-1, 3, 4)
        A = np.eye(4)
        A[:3, :3] = _KITTI_CAMERA_TO_BASE
        poses = A @ camera @ A.T
        times = np.arange(len(rows)) * 0.1
        for candidate in (path.with_name(path.stem + "_times.txt"), path.with_name("times.txt")):
            if candidate.exists():
                loaded = np.loadtxt(candidate)
                if len(loaded) == len(rows):
                    times = loaded - loaded[0]
                break
    else:
        raise BadConfigError(f"{path}: {rows.shape[1]} columns per line; TUM has 8, KITTI 12")
    if np.any(np.diff(times) <= 0):
        raise BadConfigError(f"{path}: timestamps are not strictly increasing")
    return times, poses


def track_from_file(path: Path, fmt: str, duration_s: float) -> PoseTrack:
    """A PoseTrack of the file's poses (the first ``duration_s`` seconds), resampled densely."""
    times, poses = read_trajectory_file(path, fmt)
    end = min(duration_s, float(times[-1]))
    keep = times <= end + 1e-9
    times, poses = times[keep], poses[keep]
    if len(times) < 2:
        raise BadConfigError(f"{path}: fewer than two poses within {duration_s} s")
    coarse = PoseTrack(times, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]))
    dense = np.arange(0.0, end, 1.0 / TRACK_RATE_HZ)
    R, p = coarse.at(dense)
    return PoseTrack(dense, p, Rotation.from_matrix(R))
