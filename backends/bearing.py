"""Bearings: a point observation's bearing-range covariance, the bearing-only measurement model,
and the triangulation that initializes its landmarks.

A bearing-only sensor (a camera's feature column, a direction finder) sees a landmark m from the
pose x = (px, py, theta) as b = atan2(my - py, mx - px) - theta, and one bearing cannot place it.
Delayed initialization (Bailey, "Constrained initialisation for bearing-only SLAM", 2003) keeps the
pose of the first sighting in the state (an anchor, with its cross-covariances) until a later
sighting sees the landmark from far enough aside; then the two rays are intersected, the landmark's
covariance is propagated through the intersection's Jacobians, and the anchor is dropped.
Written here because no library has these few closed forms (GTSAM's BearingFactor solves a batch,
not a filter's initialization).
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry import wrap_angle


def predict(pose: np.ndarray, landmark: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """h(x, m) (wrapped), H_x (1x3) and H_m (1x2)."""
    dx, dy = landmark[0] - pose[0], landmark[1] - pose[1]
    q = dx * dx + dy * dy
    H_m = np.array([[-dy / q, dx / q]])
    H_x = np.array([[dy / q, -dx / q, -1.0]])
    return float(wrap_angle(np.arctan2(dy, dx) - pose[2])), H_x, H_m


def bearing_range_covariance(z: np.ndarray, R: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Bearing, range and their 2x2 covariance for a robot-frame point z with covariance R."""
    x, y = z
    r2 = x * x + y * y
    r = np.sqrt(r2)
    J = np.array([[-y / r2, x / r2], [x / r, y / r]])
    return float(np.arctan2(y, x)), float(r), J @ R @ J.T


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def parallax(pose_a: np.ndarray, bearing_a: float, pose_b: np.ndarray, bearing_b: float) -> float:
    """The acute angle (radians, 0..pi/2) between the two rays' lines: what makes their intersection
    well placed (rays from opposite sides along one line, 180 degrees apart, place nothing)."""
    return float(np.arcsin(min(1.0, abs(np.sin((pose_b[2] + bearing_b) - (pose_a[2] + bearing_a))))))


def triangulate(pose_a: np.ndarray, bearing_a: float, pose_b: np.ndarray, bearing_b: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The intersection m of the rays from ``pose_a`` and ``pose_b``, its Jacobians with respect to
    pose_a (2x3), pose_b (2x3), bearing_a (2x1) and bearing_b (2x1), and the lesser distance along
    the two rays (negative when they meet behind either pose: no landmark there)."""
    phi_a, phi_b = pose_a[2] + bearing_a, pose_b[2] + bearing_b
    u_a, u_b = np.array([np.cos(phi_a), np.sin(phi_a)]), np.array([np.cos(phi_b), np.sin(phi_b)])
    du_a, du_b = np.array([-u_a[1], u_a[0]]), np.array([-u_b[1], u_b[0]])
    d = pose_b[:2] - pose_a[:2]
    c, n = _cross(u_a, u_b), _cross(d, u_b)
    t = n / c
    m = pose_a[:2] + t * u_a
    dn_dd = np.array([u_b[1], -u_b[0]])  # d cross(d, u_b) / d d
    dt_dpa, dt_dpb = -dn_dd / c, dn_dd / c
    dt_dphi_a = -n * _cross(du_a, u_b) / c**2
    dt_dphi_b = (_cross(d, du_b) * c - n * _cross(u_a, du_b)) / c**2
    dm_dphi_a = (t * du_a + u_a * dt_dphi_a)[:, None]
    dm_dphi_b = (u_a * dt_dphi_b)[:, None]
    J_a = np.hstack((np.eye(2) + np.outer(u_a, dt_dpa), dm_dphi_a))
    J_b = np.hstack((np.outer(u_a, dt_dpb), dm_dphi_b))
    return m, J_a, J_b, dm_dphi_a, dm_dphi_b, min(t, float((m - pose_b[:2]) @ u_b))
