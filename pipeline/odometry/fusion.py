"""The second opinion on each LiDAR step: the wheel odometry and gyroscope that measured the same
motion, checked against the registration and fused with it by covariance.

A loosely coupled Kalman filter on the sensor's pose against the local map: the measured motion
(the wheels' translation, the gyroscope's or the wheels' rotation) predicts the pose, the
registration measures it, both weighed by their information in the tangent space of the
predicted pose (a right perturbation). A registration farther from the prediction than the
chi-square gate allows for their noise is down-weighted by gate / d^2 (a Huber weight in
Mahalanobis distance, as robust Kalman filters inflate an outlying measurement's covariance), so
one that is confidently wrong, like the short steps of a local map that holds only the first
sweeps' ground rings, is held close to the wheels. The registration's stated noise is also
scaled up by the mean normalized innovation of the last few steps where that exceeds 1
(covariance matching, one-sided and bounded: a registration that keeps disagreeing more than its
noise says is trusted less until it agrees again). Each source's share of the fused information,
and the scale, are reported. Written here: no maintained Python library fuses a scan matcher's
pose with wheel and gyro increments at this grain (robot_localization is a ROS 2 node).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.chi_square import chi2_quantile
from pipeline.geometry import adjoint, invert_pose, rotation_angle, rotation_matrix, rotation_vector
from pipeline.odometry.config import FusionConfig
from pipeline.odometry.prediction import Guess
from pipeline.types import WheelOdometry

_UNKNOWN_VARIANCE = 1e3  # ROS's convention: a variance this large (often 1e6, 1e9) means "not measured"
_AXES = ("x", "y", "z", "roll", "pitch", "yaw")


def stated_twist_variances(samples: list[WheelOdometry]) -> np.ndarray | None:
    """The twist variances (vx vy vz wx wy wz) the latest wheel-odometry message states, with inf
    where it says "not measured", or None where it states none (all zeros, negative, NaN)."""
    for sample in reversed(samples):
        variances = np.diag(sample.twist_covariance).astype(float)
        if np.all(np.isfinite(variances)) and np.all(variances >= 0) and np.any(variances > 0):
            return np.where(variances >= _UNKNOWN_VARIANCE, np.inf, variances)
    return None


def prediction_information(config: FusionConfig, motion_base: np.ndarray, dt_s: float, wheels: bool, gyro: bool,
                           twist_variances: np.ndarray | None) -> np.ndarray:
    """The 6x6 information (x y z, then rotation, of the base) of a predicted step: zero along what
    nothing measured. The wheels' translation from the twist variances their messages state (times
    dt^2), else from ``config``'s share of the distance; the rotation from the gyroscope's rate noise
    times dt, else from the wheels' stated yaw-rate variance or their share of the turn."""
    variance = np.full(6, np.inf)
    distance = float(np.linalg.norm(motion_base[:3, 3]))
    angle = rotation_angle(motion_base[:3, :3])
    if wheels:
        if twist_variances is not None:
            variance[:3] = twist_variances[:3] * dt_s**2
            wheel_rotation = twist_variances[3:] * dt_s**2
        else:
            sigma = config.wheel_translation_fraction * distance + config.wheel_translation_floor_m
            variance[:2] = sigma**2  # planar: wheels say nothing of z, roll or pitch
            sigma_yaw = config.wheel_rotation_fraction * angle + config.wheel_rotation_per_m_rad * distance + 1e-4
            wheel_rotation = np.array([np.inf, np.inf, sigma_yaw**2])
        if not gyro:
            variance[3:] = wheel_rotation
    if gyro:
        variance[3:] = (config.gyro_sigma_rad_per_s * dt_s) ** 2
    variance = np.maximum(variance, 1e-12)  # a stated zero would make the prediction exact
    return np.diag(np.where(np.isfinite(variance), 1.0 / variance, 0.0))


@dataclass
class FusedStep:
    """A fused step: the sensor pose, the information of the step (sensor frame: the registration's,
    weighted, and the prediction's own), the pose's covariance against the local map, the
    registration's Mahalanobis distance from the prediction and the weight it kept."""

    pose: np.ndarray
    information: np.ndarray
    covariance: np.ndarray
    registration_information: np.ndarray  # as weighed: scaled and down-weighted
    nis: float
    dof: int
    weight: float


def _covariance(information: np.ndarray) -> np.ndarray:
    """A covariance from a diagonal information that may be zero on some axes (those get a huge variance)."""
    unknown = np.diag(information) <= 0
    return np.linalg.inv(information + np.diag(np.where(unknown, 1.0 / _UNKNOWN_VARIANCE**2, 0.0)))


def fuse(config: FusionConfig, previous_pose: np.ndarray, previous_covariance: np.ndarray, predicted_pose: np.ndarray,
         registered_pose: np.ndarray, registration_information: np.ndarray, prediction_information_base: np.ndarray,
         T_base_sensor: np.ndarray, registration_scale: float = 1.0) -> FusedStep:
    """The registered pose fused with the predicted one (sensor poses in the odometry frame; the
    registration's information in the sensor frame, the measured step's in the base frame).

    The registration places the sweep against the local map, so it measures the pose itself, not
    the step: its errors do not add up from sweep to sweep, while the wheels' and gyroscope's do.
    The prior is therefore the last fused pose's covariance carried through the measured step plus
    the step's own noise (a Kalman filter on the pose against the map): a bias in the wheels or the
    gyroscope then stays a bounded offset instead of a drift, as it would if each step were fused alone."""
    A = adjoint(T_base_sensor)  # a base-frame perturbation is A times the sensor-frame one
    A_inv = np.linalg.inv(A)
    step_information = A.T @ prediction_information_base @ A
    carried = adjoint(invert_pose(invert_pose(previous_pose) @ predicted_pose))
    prior = carried @ previous_covariance @ carried.T + A_inv @ _covariance(prediction_information_base) @ A_inv.T
    I_p, I_r = np.linalg.inv(0.5 * (prior + prior.T)), registration_information / registration_scale
    offset = invert_pose(predicted_pose) @ registered_pose
    delta = np.concatenate((offset[:3, 3], rotation_vector(offset[:3, :3])))
    nis = _mahalanobis(delta, I_r, I_p)
    dof = int(np.linalg.matrix_rank(prediction_information_base))
    gate = chi2_quantile(config.gate_probability, max(dof, 1))
    weight = 1.0 if nis <= gate else gate / nis
    posterior = weight * I_r + I_p
    fused_delta = np.linalg.solve(posterior, weight * I_r @ delta)
    correction = np.eye(4)
    correction[:3, :3] = rotation_matrix(fused_delta[3:])
    correction[:3, 3] = fused_delta[:3]
    covariance = np.linalg.inv(posterior)
    return FusedStep(predicted_pose @ correction, weight * I_r + step_information, 0.5 * (covariance + covariance.T),
                     weight * I_r, nis, dof, weight)


def _mahalanobis(delta: np.ndarray, I_r: np.ndarray, I_p: np.ndarray) -> float:
    """delta' (Sigma_r + Sigma_p)^-1 delta in information form, where the registration's may be
    rank-deficient: (Sigma_r + Sigma_p)^-1 = I_r - I_r (I_r + I_p)^-1 I_r."""
    S_inv = I_r - I_r @ np.linalg.solve(I_r + I_p, I_r)
    return float(delta @ S_inv @ delta)


@dataclass
class FusionReport:
    """What the fusion did over a run: steps fused and gated, and each source's mean share of the
    information per axis of the base."""

    fused: int = 0
    gated: list[int] = field(default_factory=list)  # frames whose registration disagreed beyond the gate
    nis: list[float] = field(default_factory=list)
    scales: list[float] = field(default_factory=list)  # the registration's noise scale per fused step
    registration_share: list[np.ndarray] = field(default_factory=list)  # per fused step, per axis

    def add(self, index: int, step: FusedStep, scale: float, T_base_sensor: np.ndarray) -> None:
        self.fused += 1
        self.nis.append(step.nis)
        self.scales.append(scale)
        if step.weight < 1.0:
            self.gated.append(index)
        A_inv = np.linalg.inv(adjoint(T_base_sensor))
        base_registration = np.diag(A_inv.T @ step.registration_information @ A_inv)
        base_fused = np.diag(A_inv.T @ np.linalg.inv(step.covariance) @ A_inv)
        self.registration_share.append(np.divide(base_registration, base_fused, out=np.ones(6), where=base_fused > 0))

    def metrics(self) -> dict:
        if not self.fused:
            return {"fused_steps": 0}
        share = np.mean(self.registration_share, axis=0)
        return {"fused_steps": self.fused, "gated_steps": len(self.gated), "gated_frames": self.gated[:100],
                "median_nis": float(np.median(self.nis)),
                "registration_noise_scale": {"mean": float(np.mean(self.scales)), "max": float(np.max(self.scales))},
                "lidar_share": {axis: round(float(s), 4) for axis, s in zip(_AXES, share)},
                "measured_share": {axis: round(float(1 - s), 4) for axis, s in zip(_AXES, share)}}


class StepFusion:
    """The fusion's state over a run: the last pose's covariance against the local map, the recent
    normalized innovations that scale the registration's noise, and the twist variances the wheel
    odometry states."""

    def __init__(self, config: FusionConfig) -> None:
        self.config = config
        self.report = FusionReport()
        # Of the last pose against the local map (sensor frame); the first pose is exact.
        self._covariance: np.ndarray = np.zeros((6, 6))
        self._recent: deque[float] = deque(maxlen=config.innovation_window)
        self._twist_variances: np.ndarray | None = None

    def observe(self, wheel_odometry: list[WheelOdometry]) -> None:
        """The wheel-odometry messages a frame brought (their stated twist covariance)."""
        if wheel_odometry:
            self._twist_variances = stated_twist_variances(wheel_odometry)

    def prior(self, guess: Guess, motion_base: np.ndarray, dt_s: float) -> np.ndarray | None:
        """The measured prediction's information (base frame), or None where nothing measured it."""
        if not (self.config.enabled and guess.measured):
            return None
        return prediction_information(self.config, motion_base, dt_s, guess.wheels, guess.gyro, self._twist_variances)

    def fuse(self, index: int, previous_pose: np.ndarray, predicted_pose: np.ndarray, registered_pose: np.ndarray,
             registration_information: np.ndarray, prior: np.ndarray, T_base_sensor: np.ndarray) -> FusedStep:
        """The registered pose fused with the prediction, the registration's noise scaled by its recent innovations."""
        scale = float(np.clip(np.mean(self._recent), 1.0, self.config.max_noise_scale)) if self._recent else 1.0
        step = fuse(self.config, previous_pose, self._covariance, predicted_pose, registered_pose,
                    registration_information, prior, T_base_sensor, scale)
        self._recent.append(step.nis * scale / step.dof)  # as if the registration's noise were as stated
        self._covariance = step.covariance
        self.report.add(index, step, scale, T_base_sensor)
        return step

    def placed(self, registration_information: np.ndarray) -> None:
        """A frame the registration alone placed: its covariance is the registration's (at most 1e6)."""
        self._covariance = np.linalg.inv(registration_information + 1e-6 * np.eye(6))
