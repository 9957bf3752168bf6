"""The systematic heading errors of wheel odometry, as parameters the EKF estimates with the pose.

Borenstein and Feng (1996, UMBmark) name the two that dominate a vehicle's dead reckoning: unequal
wheel diameters turn the robot a little for every metre driven (type A), and a wrong effective
wheelbase scales every turn (type B). Both are constant for a drive, unknown, and make the heading
drift without bound, which the control covariance (zero-mean noise) cannot describe. The step's
heading becomes dtheta' = dtheta + a * dx + b * dtheta; with (a, b) in the filter's state, landmarks
seen again teach the filter the bias and every later step is corrected. Known limit: b's regressor
is the measured turn, whose own noise also enters the heading innovation, so the EKF's b comes out
low, by up to var(turn noise) / E[turn^2] (errors in variables: 0.019 for 0.2 degrees of noise on
1.4-degree turns, where a simulated figure of eight measured 0.006 on average, -1.2 sigma;
negligible where the turns are large against their noise).
"""

from __future__ import annotations

import numpy as np


def corrected_step(u: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The step (dx, dy, dtheta) with the heading bias (a rad per metre driven, b per radian turned)
    added, and its Jacobian with respect to the bias (3 x 2)."""
    a, b = bias
    corrected = np.array([u[0], u[1], u[2] + a * u[0] + b * u[2]])
    J = np.zeros((3, 2))
    J[2] = u[0], u[2]
    return corrected, J


def random_walk(u: np.ndarray, per_root_metre: tuple[float, float]) -> np.ndarray:
    """The bias's own drift over a step (2 x 2): a variance per metre driven for each parameter
    (tyres wear, the load shifts), so that the filter keeps learning."""
    return np.diag(np.square(per_root_metre)) * abs(float(u[0]))
