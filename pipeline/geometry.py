"""Rigid-body helpers on 4x4 poses: building them from ROS parts, inverting, interpolating."""

from __future__ import annotations

import numpy as np

from pipeline.errors import BadDataError


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


def pose_from_translation_quat(translation_xyz: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """A 4x4 pose from a translation and a (possibly unnormalised) w, x, y, z quaternion; the zero
    quaternion (ROS's "no orientation") is the identity."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    T = np.eye(4)
    largest = float(np.abs(q).max())
    if not np.isfinite(largest):
        raise BadDataError(f"quaternion {q.tolist()} has NaN or Inf entries")
    if largest > 0:  # scaled first: a quaternion of 1e-200 or 1e200 entries squares to 0 or inf
        T[:3, :3] = _quaternion_matrix(q / largest)
    T[:3, 3] = translation_xyz
    return T


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation of a nonzero w, x, y, z quaternion (normalized here): the textbook formula, which
    spares a log's first message the import of scipy.spatial (a quarter of a second)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by the 4x4 pose T."""
    return points @ T[:3, :3].T + T[:3, 3]


def planar_pose(x: float, y: float, theta: float) -> np.ndarray:
    """The 4x4 pose of a planar (x, y, theta)."""
    T = np.eye(4)
    c, s = np.cos(theta), np.sin(theta)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def planar_from_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, theta) of a 4x4 pose (or of each of (N, 4, 4)), theta being its yaw."""
    planar = np.empty(T.shape[:-2] + (3,))
    planar[..., 0], planar[..., 1], planar[..., 2] = T[..., 0, 3], T[..., 1, 3], np.arctan2(T[..., 1, 0], T[..., 0, 0])
    return planar


def planar_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The planar poses ``b`` (x, y, theta) expressed in the frames of ``a``: a^-1 (+) b, for one
    pose (3,) or many (N, 3)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack((c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])), axis=-1)


def with_planar_state(T: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """The 4x4 pose ``T`` moved to (x, y) and turned to ``yaw`` about the vertical, keeping its
    height, roll and pitch: a planar estimator's pose in the 3D frame of the odometry it corrects."""
    turn = planar_pose(0.0, 0.0, yaw - float(np.arctan2(T[1, 0], T[0, 0])))[:3, :3]
    out = T.copy()
    out[:3, :3] = turn @ T[:3, :3]
    out[:2, 3] = x, y
    return out


def planar_transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) of the frame at planar ``pose`` in the frame the pose is given in."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + pose[:2]


_PLANAR_ROWS, _PLANAR_COLUMNS = np.array([[0], [1], [5]]), np.array([0, 1, 5])  # x, y, yaw of (x y z roll pitch yaw)


def planar_covariance(covariance: np.ndarray) -> np.ndarray:
    """The (x, y, yaw) 3x3 block of a 6x6 (x, y, z, roll, pitch, yaw) covariance."""
    return covariance[_PLANAR_ROWS, _PLANAR_COLUMNS]


def _shepperd_formulas() -> tuple[np.ndarray, np.ndarray]:
    """Shepperd's four formulas for a quaternion (w, x, y, z, unnormalized) from a rotation matrix,
    each linear in the matrix's nine entries: (4 formulas, 4 components, 9 entries) and the constants."""
    A, b = np.zeros((4, 4, 9)), np.zeros((4, 4))
    entry = {(i, j): 3 * i + j for i in range(3) for j in range(3)}
    b[0, 0] = 1.0  # from the trace: w = 1 + trace, (x, y, z) = the antisymmetric part
    A[0, 0, [0, 4, 8]] = 1.0
    for axis, (j, i) in enumerate(((2, 1), (0, 2), (1, 0))):
        A[0, 1 + axis, entry[j, i]], A[0, 1 + axis, entry[i, j]] = 1.0, -1.0
    for i in range(3):  # from the diagonal entry i
        j, k = (i + 1) % 3, (i + 2) % 3
        b[1 + i, 1 + i] = 1.0
        A[1 + i, 1 + i, [0, 4, 8]] = -1.0
        A[1 + i, 1 + i, entry[i, i]] += 2.0
        A[1 + i, 0, entry[k, j]], A[1 + i, 0, entry[j, k]] = 1.0, -1.0
        A[1 + i, 1 + j, [entry[j, i], entry[i, j]]] = 1.0
        A[1 + i, 1 + k, [entry[k, i], entry[i, k]]] = 1.0
    return A, b


_SHEPPERD = _shepperd_formulas()
_DECISION = np.zeros((9, 4))  # the trace and the three diagonal entries, which pick the formula
_DECISION[[0, 4, 8], 0], _DECISION[[0, 4, 8], [1, 2, 3]] = 1.0, 1.0


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """The w, x, y, z unit quaternion of a rotation matrix (or of each of (N, 3, 3)), with w >= 0.

    Shepperd's method, as scipy's ``Rotation.from_matrix`` uses for a rotation matrix (the largest of
    the trace and the diagonal picks the stable formula), written as one product because the TUM
    rows of every frame are written a matrix at a time and scipy's call costs several times this
    (16 s of a 65,000-frame landmark run went there)."""
    R = np.asarray(R, dtype=float)
    entries = R.reshape(-1, 9)
    A, b = _SHEPPERD
    formula = np.argmax(entries @ _DECISION, axis=1)
    q = np.einsum("nqk,nk->nq", A[formula], entries) + b[formula]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0) / np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(R.shape[:-2] + (4,))


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix [v]x: skew(v) @ w == np.cross(v, w); of each of (..., 3) too."""
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def adjoint(T: np.ndarray) -> np.ndarray:
    """The adjoint of T in (translation, rotation) order: Ad_T xi is the twist of T exp(xi) T^-1."""
    R = T[:3, :3]
    return np.block([[R, skew(T[:3, 3]) @ R], [np.zeros((3, 3)), R]])


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """T with its rotation projected back onto SO(3) (the nearest rotation, by SVD): a chain of poses
    that each start from the last one's inverse (taken as a transpose) amplifies rounding otherwise."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def invert_pose(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid transform, without a general matrix inverse."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, fraction: float) -> np.ndarray:
    """Pose at ``fraction`` in [0, 1] between T0 and T1: linear in translation, slerp in rotation
    (the relative rotation raised to the fraction: the same geodesic as scipy's Slerp)."""
    R0 = T0[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R0 @ rotation_power(R0.T @ T1[:3, :3], fraction)
    out[:3, 3] = (1.0 - fraction) * T0[:3, 3] + fraction * T1[:3, 3]
    return out


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """The motion ``s`` times as large as T (rotation vector and translation scaled; s may be
    negative or above 1): a constant-velocity motion over a different duration."""
    out = np.eye(4)
    out[:3, :3] = rotation_power(T[:3, :3], s)
    out[:3, 3] = T[:3, 3] * s
    return out


def rotation_power(R: np.ndarray, s: float) -> np.ndarray:
    """R^s: the rotation about R's axis by s times its angle (in [0, pi]), as scipy's
    ``Rotation.from_rotvec(s * rotvec)`` gives it."""
    return rotation_matrix(s * rotation_vector(R))


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, the angle in [0, pi]) of a rotation matrix, or of each
    of (..., 3, 3), through its quaternion (w >= 0), which stays exact near 0 and pi. Written out, as
    ``rotation_matrix``, because the LiDAR odometry runs them from its first frame on, and importing
    scipy.spatial for its ``Rotation`` costs 0.2-0.3 s of start-up."""
    q = quat_wxyz_from_matrix(R)
    sin_half = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    half = np.arctan2(sin_half, q[..., :1])
    factor = np.where(sin_half > 1e-12, 2 * half / np.maximum(sin_half, 1e-300), 2.0)  # 2 h / sin(h) -> 2
    return factor * q[..., 1:]


def rotation_angle(R: np.ndarray) -> float:
    """The angle of a rotation matrix, in [0, pi] radians."""
    return float(np.linalg.norm(rotation_vector(R)))


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector, or of each of (..., 3) (Rodrigues' formula, its
    coefficients by their Taylor series below 1e-4 rad)."""
    v = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    K = skew(v)
    return np.eye(3) + a * K + b * (K @ K)


def local_surfaces(neighbourhoods: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The spreads (N, 3, ascending eigenvalues of the scatter) and normals (N, 3, the eigenvector of
    the smallest) of N point neighbourhoods (N, k, 3).

    Closed form on the scatter's six entries (trigonometric eigenvalues of a symmetric 3x3, the normal
    as the longest cross product of two rows of scatter - smallest * I), written out because numpy's
    batched eigh calls LAPACK once per matrix: on a frame's few thousand neighbourhoods this is
    several times faster. Accurate to ~1e-15 of the largest spread.
    """
    # einsum's sums over the neighbours: numpy's mean and sum over a middle axis took 2.5x as long.
    centroids = np.einsum("nkj->nj", neighbourhoods) / neighbourhoods.shape[1]
    x, y, z = np.moveaxis(neighbourhoods - centroids[:, None, :], 2, 0)
    xx, yy, zz = (np.einsum("nk,nk->n", a, a) for a in (x, y, z))
    xy, xz, yz = np.einsum("nk,nk->n", x, y), np.einsum("nk,nk->n", x, z), np.einsum("nk,nk->n", y, z)
    q = (xx + yy + zz) / 3.0
    a, b, c = xx - q, yy - q, zz - q
    p = np.sqrt((a * a + b * b + c * c + 2 * (xy * xy + xz * xz + yz * yz)) / 6.0)
    det = a * (b * c - yz * yz) - xy * (xy * c - yz * xz) + xz * (xy * yz - b * xz)
    r = np.clip(det / (2 * np.where(p > 0, p, 1.0) ** 3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    largest = q + 2 * p * np.cos(phi)
    smallest = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    spreads = np.column_stack((smallest, 3 * q - largest - smallest, largest))
    # The rows of scatter - smallest * I are (u, xy, xz), (xy, v, yz), (xz, yz, w); their pairwise cross
    # products, written out (np.cross on (N, 3) rows cost as much as the rest of this function).
    u, v, w = xx - smallest, yy - smallest, zz - smallest
    candidates = np.stack((
        np.column_stack((xy * yz - xz * v, xz * xy - u * yz, u * v - xy * xy)),
        np.column_stack((xy * w - xz * yz, xz * xz - u * w, u * yz - xy * xz)),
        np.column_stack((v * w - yz * yz, yz * xz - xy * w, xy * yz - v * xz))), axis=1)
    lengths = np.einsum("nci,nci->nc", candidates, candidates)
    best = np.argmax(lengths, axis=1)
    index = np.arange(len(xx))
    normals = candidates[index, best] / np.sqrt(np.maximum(lengths[index, best], 1e-300))[:, None]
    return spreads, normals
