"""Motion models of the probabilistic-robotics textbooks, on planar poses (x, y, theta).

The velocity motion model moves a robot along a circular arc given a translational velocity v and
a rotational velocity omega, then turns it in place by a final rotation gamma (Thrun, Burgard and
Fox, Probabilistic Robotics, table 5.3). The noise of the executed controls grows with the
controls themselves: variances alpha1 v^2 + alpha2 omega^2 for v, alpha3 v^2 + alpha4 omega^2 for
omega, alpha5 v^2 + alpha6 omega^2 for gamma. The odometry motion model (table 5.5) reads the
motion between two odometry poses as a rotation, a translation and a second rotation, with
variances alpha1 rot1^2 + alpha2 trans^2, alpha3 trans^2 + alpha4 (rot1^2 + rot2^2),
alpha1 rot2^2 + alpha2 trans^2.

Besides sampling, each model gives the EKF's closed-form prediction: the mean, the Jacobian G of
the motion with respect to the pose, V with respect to the controls, the control noise M, and
the predicted covariance G Sigma G^T + V M V^T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import wrap_angle

_STRAIGHT = 1e-9  # |omega| below this moves along a straight line (the arc's limit)


@dataclass(frozen=True)
class VelocityNoise:
    """alpha1..alpha6 of the velocity motion model (variances per squared control)."""

    alpha1: float = 0.0
    alpha2: float = 0.0
    alpha3: float = 0.0
    alpha4: float = 0.0
    alpha5: float = 0.0
    alpha6: float = 0.0

    def variances(self, v: float, omega: float) -> np.ndarray:
        """Variances of the executed v, omega and gamma for commanded v, omega."""
        v2, w2 = v * v, omega * omega
        return np.array([self.alpha1 * v2 + self.alpha2 * w2, self.alpha3 * v2 + self.alpha4 * w2,
                         self.alpha5 * v2 + self.alpha6 * w2])

    def stddevs(self, v: float, omega: float) -> tuple[float, float, float]:
        sv, sw, sg = np.sqrt(self.variances(v, omega))
        return float(sv), float(sw), float(sg)


def velocity_motion(pose: np.ndarray, v: float, omega: float, dt: float, gamma: float = 0.0) -> np.ndarray:
    """The pose after moving ``dt`` seconds along the arc of (v, omega), then turning by gamma * dt."""
    x, y, theta = pose
    if abs(omega) < _STRAIGHT:
        x_new, y_new = x + v * dt * np.cos(theta), y + v * dt * np.sin(theta)
    else:
        r = v / omega
        x_new = x - r * np.sin(theta) + r * np.sin(theta + omega * dt)
        y_new = y + r * np.cos(theta) - r * np.cos(theta + omega * dt)
    return np.array([x_new, y_new, float(wrap_angle(theta + omega * dt + gamma * dt))])


def sample_executed_controls(
    v: float, omega: float, noise: VelocityNoise, rng: np.random.Generator
) -> tuple[float, float, float]:
    """Executed (v, omega, gamma) drawn around the commanded (v, omega) with the alpha noise."""
    sv, sw, sg = noise.stddevs(v, omega)
    return v + sv * rng.standard_normal(), omega + sw * rng.standard_normal(), sg * rng.standard_normal()


def sample_velocity_motion(pose: np.ndarray, v: float, omega: float, dt: float, noise: VelocityNoise,
                           rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` poses drawn from p(x_t | u_t, x_{t-1}) of the velocity model, vectorized: (count, 3)."""
    sv, sw, sg = noise.stddevs(v, omega)
    v_hat = v + sv * rng.standard_normal(count)
    w_hat = omega + sw * rng.standard_normal(count)
    g_hat = sg * rng.standard_normal(count)
    x, y, theta = pose
    straight = np.abs(w_hat) < _STRAIGHT
    w_safe = np.where(straight, 1.0, w_hat)
    r = v_hat / w_safe
    arc_x = -r * np.sin(theta) + r * np.sin(theta + w_hat * dt)
    arc_y = r * np.cos(theta) - r * np.cos(theta + w_hat * dt)
    out = np.empty((count, 3))
    out[:, 0] = x + np.where(straight, v_hat * dt * np.cos(theta), arc_x)
    out[:, 1] = y + np.where(straight, v_hat * dt * np.sin(theta), arc_y)
    out[:, 2] = wrap_angle(theta + w_hat * dt + g_hat * dt)
    return out


@dataclass(frozen=True)
class Prediction:
    """An EKF prediction step: mean, covariance, and the Jacobians and noise that made it."""

    mean: np.ndarray  # (3,)
    covariance: np.ndarray  # (3, 3)
    G: np.ndarray  # d mean / d pose
    V: np.ndarray  # d mean / d controls
    M: np.ndarray  # control noise covariance


def velocity_jacobians(pose: np.ndarray, v: float, omega: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """G (3x3, with respect to x, y, theta) and V (3x3, with respect to v, omega, gamma) of the arc."""
    theta = pose[2]
    G = np.eye(3)
    V = np.zeros((3, 3))
    V[2, 1], V[2, 2] = dt, dt
    s0, c0 = np.sin(theta), np.cos(theta)
    if abs(omega) < _STRAIGHT:
        G[0, 2], G[1, 2] = -v * dt * s0, v * dt * c0
        V[0, 0], V[1, 0] = dt * c0, dt * s0
        V[0, 1], V[1, 1] = -0.5 * v * dt * dt * s0, 0.5 * v * dt * dt * c0  # the arc's limit at omega -> 0
        return G, V
    s1, c1 = np.sin(theta + omega * dt), np.cos(theta + omega * dt)
    G[0, 2] = v / omega * (-c0 + c1)
    G[1, 2] = v / omega * (-s0 + s1)
    V[0, 0], V[1, 0] = (-s0 + s1) / omega, (c0 - c1) / omega
    V[0, 1] = v * (s0 - s1) / omega**2 + v * c1 * dt / omega
    V[1, 1] = -v * (c0 - c1) / omega**2 + v * s1 * dt / omega
    return G, V


def predict_velocity(pose: np.ndarray, covariance: np.ndarray, v: float, omega: float, dt: float,
                     noise: VelocityNoise) -> Prediction:
    """The EKF prediction of the velocity model: mean and G Sigma G^T + V M V^T."""
    G, V = velocity_jacobians(pose, v, omega, dt)
    M = np.diag(noise.variances(v, omega))
    mean = velocity_motion(pose, v, omega, dt)
    cov = G @ covariance @ G.T + V @ M @ V.T
    return Prediction(mean, 0.5 * (cov + cov.T), G, V, M)


@dataclass(frozen=True)
class OdometryNoise:
    """alpha1..alpha4 of the odometry motion model."""

    alpha1: float = 0.0
    alpha2: float = 0.0
    alpha3: float = 0.0
    alpha4: float = 0.0

    def variances(self, rot1: float, trans: float, rot2: float) -> np.ndarray:
        return np.array([
            self.alpha1 * rot1**2 + self.alpha2 * trans**2,
            self.alpha3 * trans**2 + self.alpha4 * (rot1**2 + rot2**2),
            self.alpha1 * rot2**2 + self.alpha2 * trans**2,
        ])


def odometry_control(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(delta rot1, delta trans, delta rot2) between two odometry poses."""
    dx, dy = current[0] - previous[0], current[1] - previous[1]
    trans = float(np.hypot(dx, dy))
    rot1 = float(wrap_angle(np.arctan2(dy, dx) - previous[2])) if trans > 1e-12 else 0.0
    rot2 = float(wrap_angle(current[2] - previous[2] - rot1))
    return np.array([rot1, trans, rot2])


def odometry_motion(pose: np.ndarray, control: np.ndarray) -> np.ndarray:
    """The pose after turning by rot1, moving trans, turning by rot2."""
    rot1, trans, rot2 = control
    heading = pose[2] + rot1
    return np.array([pose[0] + trans * np.cos(heading), pose[1] + trans * np.sin(heading),
                     float(wrap_angle(heading + rot2))])


def sample_odometry_motion(pose: np.ndarray, control: np.ndarray, noise: OdometryNoise,
                           rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` poses drawn from the odometry motion model, vectorized: (count, 3)."""
    std = np.sqrt(noise.variances(*control))
    noisy = control + std * rng.standard_normal((count, 3))
    heading = pose[2] + noisy[:, 0]
    return np.column_stack((pose[0] + noisy[:, 1] * np.cos(heading), pose[1] + noisy[:, 1] * np.sin(heading),
                            wrap_angle(heading + noisy[:, 2])))


def odometry_jacobians(pose: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G (with respect to the pose) and V (with respect to rot1, trans, rot2) of the odometry model."""
    rot1, trans, _ = control
    heading = pose[2] + rot1
    s, c = np.sin(heading), np.cos(heading)
    G = np.array([[1.0, 0.0, -trans * s], [0.0, 1.0, trans * c], [0.0, 0.0, 1.0]])
    V = np.array([[-trans * s, c, 0.0], [trans * c, s, 0.0], [1.0, 0.0, 1.0]])
    return G, V


def predict_odometry(pose: np.ndarray, covariance: np.ndarray, control: np.ndarray, noise: OdometryNoise) -> Prediction:
    """The EKF prediction of the odometry model."""
    G, V = odometry_jacobians(pose, control)
    M = np.diag(noise.variances(*control))
    cov = G @ covariance @ G.T + V @ M @ V.T
    return Prediction(odometry_motion(pose, control), 0.5 * (cov + cov.T), G, V, M)


def dead_reckon(pose: np.ndarray, covariance: np.ndarray, controls: list[tuple[float, float]], dt: float,
                noise: VelocityNoise) -> tuple[np.ndarray, np.ndarray]:
    """Prediction only: means (N+1, 3) and covariances (N+1, 3, 3) over (v, omega) controls."""
    means, covs = [np.asarray(pose, float)], [np.asarray(covariance, float)]
    for v, omega in controls:
        step = predict_velocity(means[-1], covs[-1], v, omega, dt, noise)
        means.append(step.mean)
        covs.append(step.covariance)
    return np.array(means), np.array(covs)


def compose_motion(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The pose after a relative motion (dx, dy, dtheta) given in the pose's own frame: x (+) u."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * delta[0] - s * delta[1], pose[1] + s * delta[0] + c * delta[1],
                     float(wrap_angle(pose[2] + delta[2]))])


def compose_jacobians(pose: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G (with respect to the pose) and V (with respect to dx, dy, dtheta) of x (+) u: the model of
    scan-matching odometry, whose steps come with their own covariance in the previous base frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    G = np.array([[1.0, 0.0, -s * delta[0] - c * delta[1]], [0.0, 1.0, c * delta[0] - s * delta[1]], [0.0, 0.0, 1.0]])
    V = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return G, V
