"""Rigid-body helpers on 4x4 poses: building them from ROS parts, inverting, interpolating."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def pose_from_translation_quat(translation_xyz: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """A 4x4 pose from a translation and a (possibly unnormalised) w, x, y, z quaternion."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    T = np.eye(4)
    if np.linalg.norm(q) > 0:
        T[:3, :3] = Rotation.from_quat(q, scalar_first=True).as_matrix()
    T[:3, 3] = translation_xyz
    return T


def planar_pose(x: float, y: float, theta: float) -> np.ndarray:
    """The 4x4 pose of a planar (x, y, theta)."""
    T = np.eye(4)
    c, s = np.cos(theta), np.sin(theta)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def planar_from_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, theta) of a 4x4 pose, theta being its yaw."""
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """The w, x, y, z unit quaternion of a rotation matrix (or of each of (N, 3, 3)), with w >= 0."""
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix [v]x: skew(v) @ w == np.cross(v, w)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """The adjoint of T in (translation, rotation) order: Ad_T xi is the twist of T exp(xi) T^-1."""
    R = T[:3, :3]
    return np.block([[R, skew(T[:3, 3]) @ R], [np.zeros((3, 3)), R]])


def invert_pose(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid transform, without a general matrix inverse."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, fraction: float) -> np.ndarray:
    """Pose at ``fraction`` in [0, 1] between T0 and T1: linear in translation, slerp in rotation."""
    rotations = Rotation.from_matrix(np.stack((T0[:3, :3], T1[:3, :3])))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rotations)(fraction).as_matrix()
    out[:3, 3] = (1.0 - fraction) * T0[:3, 3] + fraction * T1[:3, 3]
    return out


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """The motion ``s`` times as large as T (rotation vector and translation scaled; s may be
    negative or above 1): a constant-velocity motion over a different duration."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(T[:3, :3]).as_rotvec() * s).as_matrix()
    out[:3, 3] = T[:3, 3] * s
    return out
