"""Motion models of the probabilistic-robotics textbooks, on planar poses (x, y, theta).

The velocity motion model moves a robot along a circular arc given a translational velocity v and
a rotational velocity omega, then turns it in place by a final rotation gamma (Thrun, Burgard and
Fox, Probabilistic Robotics, table 5.3). The noise of the executed controls grows with the
controls themselves: variances alpha1 v^2 + alpha2 omega^2 for v, alpha3 v^2 + alpha4 omega^2 for
omega, alpha5 v^2 + alpha6 omega^2 for gamma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_STRAIGHT = 1e-9  # |omega| below this moves along a straight line (the arc's limit)


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class VelocityNoise:
    """alpha1..alpha6 of the velocity motion model (variances per squared control)."""

    alpha1: float = 0.0
    alpha2: float = 0.0
    alpha3: float = 0.0
    alpha4: float = 0.0
    alpha5: float = 0.0
    alpha6: float = 0.0

    def stddevs(self, v: float, omega: float) -> tuple[float, float, float]:
        """Standard deviations of the executed v, omega and gamma for commanded v, omega."""
        v2, w2 = v * v, omega * omega
        return (
            float(np.sqrt(self.alpha1 * v2 + self.alpha2 * w2)),
            float(np.sqrt(self.alpha3 * v2 + self.alpha4 * w2)),
            float(np.sqrt(self.alpha5 * v2 + self.alpha6 * w2)),
        )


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
