"""The measurement model of a point landmark seen in the robot frame, and its inverse.

A landmark m = (mx, my) seen from the pose x = (px, py, theta) is z = R(theta)^T (m - p). The
filters need h and its Jacobians H_x (2x3) and H_m (2x2); initializing a landmark needs the inverse
m = p + R(theta) z and its Jacobians G_x (2x3) and G_z (2x2). Cartesian rather than range-bearing
because every extractor of slamkit reports points with a 2x2 covariance (a range-bearing sensor's
covariance is propagated into x, y once, at the extractor).
"""

from __future__ import annotations

import numpy as np


def predict(pose: np.ndarray, landmark: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h(x, m), H_x and H_m for one landmark."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = landmark[0] - pose[0], landmark[1] - pose[1]
    zx, zy = c * dx + s * dy, -s * dx + c * dy
    H_x = np.array([[-c, -s, zy], [s, -c, -zx]])
    H_m = np.array([[c, s], [-s, c]])
    return np.array([zx, zy]), H_x, H_m


def observe_many(pose: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h for N landmarks at (xs, ys) at once, as its two coordinates (N,) and (N,): the association's
    gate and the probation's view test need no Jacobians (the gate writes S out itself)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xs - pose[0], ys - pose[1]
    return c * dx + s * dy, -s * dx + c * dy


def inverse(pose: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """m = g(x, z) and its Jacobians G_x (2x3) and G_z (2x2): where a new landmark is."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rx, ry = c * z[0] - s * z[1], s * z[0] + c * z[1]
    G_x = np.array([[1.0, 0.0, -ry], [0.0, 1.0, rx]])
    G_z = np.array([[c, -s], [s, c]])
    return np.array([pose[0] + rx, pose[1] + ry]), G_x, G_z
