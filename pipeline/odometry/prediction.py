"""The first step of each LiDAR registration: predict the sweep's motion, and say where the guess came from.

Wheel odometry gives the translation (else constant velocity), the gyroscope the rotation (else
wheel odometry, else constant velocity). A gyroscope's rotation over 0.1 s errs by a fraction of a
milliradian, wheel odometry's by several (the city log: 0.4 against 3.3 mrad per registered step).
"""

from __future__ import annotations

import bisect
import logging
from collections import deque
from enum import StrEnum

import numpy as np

from pipeline.geometry import interpolate_pose, invert_pose, rotation_matrix, scale_motion
from pipeline.types import ImuSample, SensorFrame, WheelOdometry

log = logging.getLogger(__name__)
_STALE_NS = 250_000_000  # samples farther than this from a sweep do not predict it


class Guess(StrEnum):
    """Where a step's predicted motion came from (``OdometryStep.guess``)."""

    NONE = "none"  # the first sweeps, before there is a velocity
    CONSTANT_VELOCITY = "constant_velocity"
    WHEEL_ODOMETRY = "wheel_odometry"
    IMU = "imu"  # the gyroscope's rotation with constant velocity's translation
    WHEEL_ODOMETRY_IMU = "wheel_odometry+imu"

    @property
    def measured(self) -> bool:
        """A sensor measured this motion (the failure checks compare the registration with it)."""
        return self in (Guess.WHEEL_ODOMETRY, Guess.IMU, Guess.WHEEL_ODOMETRY_IMU)

    @property
    def gyro(self) -> bool:
        """The gyroscope measured the rotation (the sweep is deskewed by it point by point)."""
        return self in (Guess.IMU, Guess.WHEEL_ODOMETRY_IMU)

    @property
    def wheels(self) -> bool:
        return self in (Guess.WHEEL_ODOMETRY, Guess.WHEEL_ODOMETRY_IMU)


def twist_motion(linear: np.ndarray, angular: np.ndarray, dt: float) -> np.ndarray:
    """The motion over ``dt`` seconds at a constant body twist (first order in dt)."""
    T = np.eye(4)
    T[:3, :3] = rotation_matrix(angular * dt)
    T[:3, 3] = linear * dt
    return T


class OdometryHistory:
    """Recent wheel-odometry poses, interpolated at any time in between."""

    def __init__(self, keep: int = 400) -> None:
        self.stamps: deque[int] = deque(maxlen=keep)
        self.poses: deque[np.ndarray] = deque(maxlen=keep)
        self.twist: tuple[np.ndarray, np.ndarray] | None = None  # the latest (linear, angular) velocity

    def add(self, samples: list[WheelOdometry]) -> None:
        for s in samples:
            if not self.stamps or s.stamp_ns > self.stamps[-1]:
                self.stamps.append(s.stamp_ns)
                self.poses.append(s.T_odom_base)
                self.twist = (s.twist_linear, s.twist_angular)

    def at(self, stamp_ns: int, tolerance_ns: int = _STALE_NS) -> np.ndarray | None:
        stamps = list(self.stamps)
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.poses[i]
        if 0 < i < len(stamps):
            return interpolate_pose(self.poses[i - 1], self.poses[i], (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1]))
        if stamps and i == len(stamps) and stamp_ns - stamps[-1] <= tolerance_ns and self.twist is not None:
            # Just past the last sample: carry on at its measured velocity.
            return self.poses[-1] @ twist_motion(*self.twist, (stamp_ns - stamps[-1]) / 1e9)
        return None

    def delta(self, start_ns: int, end_ns: int) -> np.ndarray | None:
        a, b = self.at(start_ns), self.at(end_ns)
        return None if a is None or b is None else invert_pose(a) @ b


class GyroHistory:
    """Recent gyroscope rates, integrated into the rotation between two times."""

    def __init__(self, keep: int = 2000) -> None:
        self.stamps: deque[int] = deque(maxlen=keep)
        self.rates: deque[np.ndarray] = deque(maxlen=keep)
        self.T_base_imu = np.eye(4)
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None  # stamps and rates as arrays, until the next add

    def add(self, samples: list[ImuSample], T_base_imu: np.ndarray | None) -> None:
        if T_base_imu is not None:
            self.T_base_imu = T_base_imu
        for s in samples:
            if not self.stamps or s.stamp_ns > self.stamps[-1]:
                self.stamps.append(s.stamp_ns)
                self.rates.append(s.angular_velocity)
                self._arrays = None

    def rotation(self, start_ns: int, end_ns: int, stale_ns: int = _STALE_NS) -> np.ndarray | None:
        """The base's rotation from ``start_ns`` to ``end_ns`` (rates held between samples and
        after the last one), or None without samples near the interval."""
        rotations = self.rotations(start_ns, np.array([end_ns]), stale_ns)
        return None if rotations is None else rotations[0]

    def rotations(self, start_ns: int, times_ns: np.ndarray, stale_ns: int = _STALE_NS) -> np.ndarray | None:
        """The base's rotations (N, 3, 3) from ``start_ns`` to each of the sorted ``times_ns``, or None
        without samples near the interval: each rate is held until the next sample."""
        end_ns = int(times_ns[-1])
        if not self.stamps or self.stamps[-1] < start_ns - stale_ns or end_ns <= start_ns:
            return None
        if self._arrays is None:  # a frame asks several times (prediction, deskew, stamp), between two adds
            self._arrays = (np.array(self.stamps), np.array(self.rates))
        stamps, all_rates = self._arrays
        inside = stamps[(stamps > start_ns) & (stamps < end_ns)]
        edges = np.concatenate(([start_ns], inside))
        held = np.maximum(np.searchsorted(stamps, edges, side="right") - 1, 0)  # the rate in force from each edge
        rates = all_rates[held]
        at_edges = np.empty((len(edges), 3, 3))
        at_edges[0] = np.eye(3)
        for i, turn in enumerate(rotation_matrix(rates[:-1] * (np.diff(edges) / 1e9)[:, None])):
            at_edges[i + 1] = at_edges[i] @ turn
        segment = np.clip(np.searchsorted(edges, times_ns, side="right") - 1, 0, len(edges) - 1)
        since_edge = (np.asarray(times_ns) - edges[segment]) / 1e9
        cumulative = at_edges[segment] @ rotation_matrix(rates[segment] * since_edge[:, None])
        R_bi = self.T_base_imu[:3, :3]
        return R_bi @ cumulative @ R_bi.T


class Predictor:
    """The sensor's motion from the last sweep's end to this one's, from what measured it, and the
    last registered motion it falls back on; ``advance`` tells it what the registration found."""

    def __init__(self, choice: str) -> None:
        self.choice = choice  # odometry.initial_guess: auto, wheel_odometry, imu or constant_velocity
        self.wheels = OdometryHistory()
        self.gyro = GyroHistory()
        self.last_delta = np.eye(4)  # the last registered sensor motion (rest after a lost frame)
        self.last_end_ns: int | None = None
        self.period_ns: int | None = None  # between the last two sweep ends
        self.velocity: tuple[np.ndarray, int] | None = None  # the latest sensor motion and its duration (ns)

    def add(self, frame: SensorFrame) -> None:
        """The wheel odometry and IMU samples the frame brought."""
        self.wheels.add(frame.wheel_odometry)
        self.gyro.add(frame.imu, frame.T_base_imu)

    def since(self, start_ns: int) -> int:
        """Where the motion being predicted starts: the last sweep's end, or this sweep's start."""
        return self.last_end_ns if self.last_end_ns is not None else start_ns

    def predict(self, start_ns: int, end_ns: int, T_base_sensor: np.ndarray, index: int) -> tuple[np.ndarray, Guess]:
        """The predicted sensor motion and its source (none before two sweeps give a velocity)."""
        since = self.since(start_ns)
        delta_base = self.wheels.delta(since, end_ns) if self.choice in ("auto", "wheel_odometry") and self.wheels.stamps \
            else None
        R_base = self.gyro.rotation(since, end_ns) if self.choice in ("auto", "imu") else None
        if delta_base is None and R_base is None:
            if self.choice == "wheel_odometry" and index > 0:
                log.debug("frame %d: no wheel odometry around the sweep; predicting with constant velocity", index)
            if self.last_end_ns is None or self.period_ns is None:
                return np.eye(4), Guess.NONE
            return scale_motion(self.last_delta, (end_ns - self.last_end_ns) / self.period_ns), Guess.CONSTANT_VELOCITY
        if delta_base is not None:
            motion_base = delta_base.copy()
        else:  # the gyroscope's rotation with constant velocity's translation (none at the start)
            motion_base = np.eye(4)
            if self.last_end_ns is not None and self.period_ns:
                motion_base = T_base_sensor @ scale_motion(self.last_delta, (end_ns - self.last_end_ns) / self.period_ns) \
                    @ invert_pose(T_base_sensor)
        if R_base is not None:
            motion_base[:3, :3] = R_base
        guess = Guess.WHEEL_ODOMETRY_IMU if delta_base is not None and R_base is not None else \
            Guess.WHEEL_ODOMETRY if delta_base is not None else Guess.IMU
        return invert_pose(T_base_sensor) @ motion_base @ T_base_sensor, guess

    def over_sweep(self, predicted: np.ndarray, start_ns: int, end_ns: int, index: int) -> np.ndarray:
        """The predicted motion over the sweep itself (first to last point), for deskewing it."""
        since = self.since(start_ns)
        return scale_motion(predicted, (end_ns - start_ns) / max(end_ns - since, 1)) if index else predicted

    def motion_to(self, reference_ns: int, end_ns: int, guess: Guess, T_base_sensor: np.ndarray) -> np.ndarray:
        """The sensor's motion from the sweep's end back to ``reference_ns``: the last registered motion
        at constant velocity, with the gyroscope's rotation and the wheel odometry's translation where
        they measured this sweep. A registered step's rotation errs by milliradians (3.3 mrad on the
        city), which moves every landmark at 20 m by centimetres; the gyroscope's by a tenth of that;
        wheel odometry's rotation errs more than a registration's (5.7 mrad), so it is not used."""
        T_bs = T_base_sensor
        motion = np.eye(4) if self.velocity is None else \
            T_bs @ scale_motion(self.velocity[0], (reference_ns - end_ns) / self.velocity[1]) @ invert_pose(T_bs)
        if guess.wheels:
            delta_base = self.wheels.delta(end_ns, reference_ns)
            if delta_base is not None:
                motion[:3, 3] = delta_base[:3, 3]
        if guess.gyro:
            R_base = self.gyro.rotation(min(reference_ns, end_ns), max(reference_ns, end_ns))
            if R_base is not None:
                motion[:3, :3] = R_base.T if reference_ns < end_ns else R_base
        return invert_pose(T_bs) @ motion @ T_bs

    def advance(self, previous: np.ndarray, pose: np.ndarray, registered: bool, start_ns: int, end_ns: int,
                guess: Guess, predicted: np.ndarray) -> None:
        """The sweep ended at ``pose`` (``previous``: the last sweep's); ``registered`` is False after a
        lost or recovered frame, whose motion was unpredictable: the motion model restarts from rest."""
        if self.last_end_ns is not None:
            self.period_ns = end_ns - self.last_end_ns
            self.velocity = (invert_pose(previous) @ pose, self.period_ns)
        elif guess.measured and end_ns > start_ns:
            self.velocity = (predicted, end_ns - start_ns)  # the first sweep's own motion
        self.last_delta = invert_pose(previous) @ pose if registered else np.eye(4)
        self.last_end_ns = end_ns
