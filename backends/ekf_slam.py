"""The EKF-SLAM filter: a planar pose and N point landmarks in one Gaussian.

The state is (x, y, theta, c1..cC, m1x, m1y, ..., mNx, mNy) with its covariance P: the pose, the
motion model's calibration parameters when it estimates any (a systematic odometry error, see
``backends.odometry_bias``; none by default), the landmarks, followed by the anchors of
bearing-only landmarks not yet initialized (each a copy of the pose it was first seen from, see
``backends.bearing``), one contiguous array
(reallocated when a landmark is added or removed, which is rarer than an update and costs the same
O(N^2); a strided view into a larger buffer made every update twice as slow). Every operation touches
only the rows and columns it must: a prediction changes the pose block and the pose-landmark
cross-covariances (O(N)); a correction builds P H^T from the pose and landmark columns (n x 2) and
applies the Joseph form as one rank-6 update of P (O(N^2)), never a full (2N+3)^2 Jacobian product
(``benchmarks/ekf.py`` measures both). Landmark signatures are filtered outside P: a signature is
measured directly and depends on nothing else, so in the joint filter its cross-covariances stay
exactly zero, and a scalar Kalman filter per landmark is the same estimate.
"""

from __future__ import annotations

import numpy as np

from backends import bearing, point_landmark
from pipeline.geometry import wrap_angle

_SYMMETRIZE_EVERY = 64  # updates between two symmetrizing passes


class EkfSlam:
    """The filter's state and its three operations: predict, correct, add (and remove) landmarks."""

    def __init__(self, pose: np.ndarray | None = None, pose_covariance: np.ndarray | None = None,
                 first_estimates: bool = True, calibration: np.ndarray | None = None,
                 calibration_covariance: np.ndarray | None = None) -> None:
        pose = np.zeros(3) if pose is None else np.asarray(pose, dtype=float)
        pose_covariance = np.zeros((3, 3)) if pose_covariance is None else np.asarray(pose_covariance, dtype=float)
        calibration = np.zeros(0) if calibration is None else np.asarray(calibration, dtype=float)
        c = len(calibration)
        self._x = np.concatenate((pose, calibration))
        self._P = np.zeros((3 + c, 3 + c))
        self._P[:3, :3] = pose_covariance
        if c:
            self._P[3:, 3:] = calibration_covariance
        self.base = 3 + c  # the first landmark's row
        self._scratch = np.empty_like(self._P)  # the update's n x n product, kept to avoid a fresh allocation each time
        self.n_landmarks = 0
        self.n_anchors = 0  # past poses kept for bearing-only landmarks awaiting their second ray
        self.first_estimates = first_estimates
        self._first = self._x.copy()  # each landmark's mean when it was added (its first estimate)
        self._pose_prior = self._x[:3].copy()  # the pose as last predicted, before the corrections
        self._updates = 0

    @property
    def size(self) -> int:
        return self.base + 2 * self.n_landmarks + 3 * self.n_anchors

    @property
    def _landmarks_end(self) -> int:
        return self.base + 2 * self.n_landmarks

    def row(self, j: int) -> int:
        """The state row of landmark ``j``'s x."""
        return self.base + 2 * j

    @property
    def x(self) -> np.ndarray:
        """The state mean (the filter's own array)."""
        return self._x

    @property
    def P(self) -> np.ndarray:
        """The state covariance (the filter's own array)."""
        return self._P

    @property
    def pose(self) -> np.ndarray:
        return self._x[:3].copy()

    @property
    def pose_covariance(self) -> np.ndarray:
        return self._P[:3, :3].copy()

    @property
    def calibration(self) -> np.ndarray:
        """The motion model's calibration parameters (empty when it estimates none)."""
        return self._x[3:self.base].copy()

    @property
    def calibration_covariance(self) -> np.ndarray:
        return self._P[3:self.base, 3:self.base].copy()

    def landmarks(self) -> np.ndarray:
        """Landmark means, (N, 2)."""
        return self._x[self.base:self._landmarks_end].reshape(-1, 2).copy()

    def landmark_covariances(self) -> np.ndarray:
        """The 2x2 marginal covariance of each landmark, (N, 2, 2)."""
        rows = self.base + 2 * np.arange(self.n_landmarks)
        P = self._P
        return np.stack((np.stack((P[rows, rows], P[rows, rows + 1]), -1),
                         np.stack((P[rows + 1, rows], P[rows + 1, rows + 1]), -1)), -2)

    def predict(self, pose: np.ndarray, G: np.ndarray, V: np.ndarray, M: np.ndarray,
                G_calibration: np.ndarray | None = None, calibration_noise: np.ndarray | None = None) -> None:
        """Move the pose to a motion model's mean ``pose`` with Jacobians G, V and control noise M.

        With calibration parameters in the state, ``G_calibration`` (3 x C) is the motion's Jacobian
        with respect to them and ``calibration_noise`` (C x C) their random walk over the step.

        With first-estimate Jacobians (Huang, Mourikis and Roumeliotis, 2008) G is evaluated at the
        previous prediction instead of the corrected pose, for a motion composed in the pose's frame:
        the linearized filter then keeps the unobservability of the global pose and heading, which
        is what makes plain EKF-SLAM overconfident (NEES far above its dof after a loop).
        """
        n = self.size
        if self.first_estimates:
            G = G.copy()
            G[0, 2], G[1, 2] = -(pose[1] - self._pose_prior[1]), pose[0] - self._pose_prior[0]
        self._pose_prior = np.array(pose, dtype=float)
        P, v = self._P, self.base
        F = G
        if v > 3:  # the Jacobian of the vehicle block (pose and calibration): the calibration stays
            F = np.eye(v)
            F[:3, :3], F[:3, 3:] = G, G_calibration
        vehicle = F @ P[:v, :v] @ F.T
        vehicle[:3, :3] += V @ M @ V.T
        if v > 3 and calibration_noise is not None:
            vehicle[3:, 3:] += calibration_noise
        P[:v, :v] = 0.5 * (vehicle + vehicle.T)
        if n > v:
            P[:v, v:n] = F @ P[:v, v:n]
            P[v:n, :v] = P[:v, v:n].T
        self._x[:3] = pose
        self._x[2] = wrap_angle(pose[2])

    def _jacobians(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h at the current estimate, and H_x, H_m at the first estimates (or the current ones)."""
        h, H_x, H_m = point_landmark.predict(self._x[:3], self._x[k:k + 2])
        if self.first_estimates:
            _, H_x, H_m = point_landmark.predict(self._pose_prior, self._first[k:k + 2])
        return h, H_x, H_m

    def innovation(self, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """nu = z - h and S = H P H^T + R of observing landmark ``j`` as ``z``."""
        k = self.row(j)
        h, H_x, H_m = self._jacobians(k)
        P = self._P
        HPHt = (H_x @ P[:3, :3] @ H_x.T + H_m @ P[k:k + 2, k:k + 2] @ H_m.T
                + H_x @ P[:3, k:k + 2] @ H_m.T + H_m @ P[k:k + 2, :3] @ H_x.T)
        return z - h, HPHt + R

    def gate_all(self, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Squared Mahalanobis distance of ``z`` to every landmark and ln det S of each, (N,) and (N,);
        for M observations at once (``z`` (M, 2), ``R`` (M, 2, 2)) both (M, N), the landmarks' part of
        S computed once for all of them.

        Written out entry by entry over arrays of N (a third of the time of batched 2x3 products at
        N = 150, where numpy's per-call cost dominates): with H_x = [-R^T | h'] and H_m = R^T (R the
        rotation by the linearization heading, h' = dh/dtheta), S = R^T D R + f h'^T + h' f^T +
        P_tt h' h'^T + R_z, where D is the covariance of m - p and f = R^T cov(m - p, theta).
        """
        N = self.n_landmarks
        if N == 0:
            return np.empty(0), np.empty(0)
        b, n, P = self.base, self._landmarks_end, self._P
        h1, h2 = point_landmark.observe_many(self._x[:3], self._x[b:n:2], self._x[b + 1:n:2])
        pose = self._pose_prior if self.first_estimates else self._x[:3]
        lin_x, lin_y = point_landmark.observe_many(pose, self._first[b:n:2], self._first[b + 1:n:2]) \
            if self.first_estimates else (h1, h2)
        a, e = lin_y, -lin_x  # h' = d h / d theta = (z_y, -z_x) at the linearization point
        c, s = np.cos(pose[2]), np.sin(pose[2])
        diagonal, above = np.diagonal(P)[b:n], np.diagonal(P, 1)[b:n]
        cross = P[:3, b:n]  # pose rows against the landmark columns (x, y interleaved)
        # D = cov(m - p): P_mm - P_pm - P_pm^T + P_pp.
        d11 = diagonal[0::2] - 2 * cross[0, 0::2] + P[0, 0]
        d22 = diagonal[1::2] - 2 * cross[1, 1::2] + P[1, 1]
        d12 = above[0::2] - cross[0, 1::2] - cross[1, 0::2] + P[0, 1]
        e1, e2 = cross[2, 0::2] - P[2, 0], cross[2, 1::2] - P[2, 1]  # cov(m - p, theta)
        f1, f2 = c * e1 + s * e2, -s * e1 + c * e2
        cc, ss, cs = c * c, s * s, c * s
        t = P[2, 2]
        z, R = np.asarray(z), np.asarray(R)
        if z.ndim == 2:  # a row per observation against the landmarks' columns
            (z1, z2), (r11, r22, r12) = z.T[:, :, None], (R[:, 0, 0, None], R[:, 1, 1, None], R[:, 0, 1, None])
        else:
            (z1, z2), (r11, r22, r12) = z, (R[0, 0], R[1, 1], R[0, 1])
        S11 = cc * d11 + 2 * cs * d12 + ss * d22 + 2 * f1 * a + t * a * a + r11
        S22 = ss * d11 - 2 * cs * d12 + cc * d22 + 2 * f2 * e + t * e * e + r22
        S12 = cs * (d22 - d11) + (cc - ss) * d12 + f1 * e + f2 * a + t * a * e + r12
        nu1, nu2 = z1 - h1, z2 - h2
        det = S11 * S22 - S12 * S12
        return (S22 * nu1 * nu1 - 2 * S12 * nu1 * nu2 + S11 * nu2 * nu2) / det, np.log(det)

    def update(self, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Correct with landmark ``j`` observed as ``z``; returns the innovation and its S (for NIS)."""
        k = self.row(j)
        h, H_x, H_m = self._jacobians(k)
        corrected = self._correct(k, z - h, H_x, H_m, R)
        assert corrected is not None  # no gate: always corrected
        return corrected

    def update_bearing(self, j: int, bearing_rad: float, variance: float, gate: float = np.inf
                       ) -> tuple[np.ndarray, np.ndarray] | None:
        """Correct with landmark ``j`` seen at a bearing only (its innovation wrapped); None, and no
        correction, when the innovation's squared Mahalanobis distance exceeds ``gate``."""
        k = self.row(j)
        h, H_x, H_m = bearing.predict(self._x[:3], self._x[k:k + 2])
        if self.first_estimates:
            _, H_x, H_m = bearing.predict(self._pose_prior, self._first[k:k + 2])
        return self._correct(k, np.array([float(wrap_angle(bearing_rad - h))]), H_x, H_m, np.array([[variance]]), gate)

    def _correct(self, k: int, nu: np.ndarray, H_x: np.ndarray, H_m: np.ndarray, R: np.ndarray,
                 gate: float = np.inf) -> tuple[np.ndarray, np.ndarray] | None:
        """The Kalman correction by innovation ``nu`` of a measurement of the pose and the landmark at
        row ``k``, unless its squared Mahalanobis distance exceeds ``gate``."""
        x, P = self._x, self._P
        PHt = P[:, :3] @ H_x.T + P[:, k:k + 2] @ H_m.T  # n x m, the only columns of P the update needs
        S = H_x @ PHt[:3] + H_m @ PHt[k:k + 2] + R
        S = 0.5 * (S + S.T)
        # numpy's Cholesky and inverse of the m x m S: scipy's cho_factor and cho_solve cost three times
        # as much in argument checks at this size. cholesky raises LinAlgError if S is not positive definite.
        L, S_inv = np.linalg.cholesky(S), np.linalg.inv(S)
        if np.isfinite(gate) and float(nu @ S_inv @ nu) > gate:
            return None
        K = PHt @ S_inv
        x += K @ nu
        x[2] = wrap_angle(x[2])
        # Joseph form (I - KH) P (I - KH)^T + K R K^T, expanded so that only the n x m blocks P H^T
        # and K appear: P - K (PH^T)^T - (PH^T) K^T + (K L)(K L)^T with S = L L^T, applied as one
        # product of n x 3m blocks into a kept buffer (a fresh n x n temporary costs page faults).
        m = len(nu)
        left, right = np.empty((len(x), 3 * m)), np.empty((len(x), 3 * m))  # [KL, -K, -PH^T], [KL, PH^T, K]
        left[:, :m] = right[:, :m] = K @ L
        np.negative(K, out=left[:, m:2 * m])
        np.negative(PHt, out=left[:, 2 * m:])
        right[:, m:2 * m], right[:, 2 * m:] = PHt, K
        np.matmul(left, right.T, out=self._scratch)
        P += self._scratch
        self._updates += 1
        if self._updates % _SYMMETRIZE_EVERY == 0:
            self.symmetrize()
        return nu, S

    def symmetrize(self) -> None:
        """Remove the rounding asymmetry the updates leave (the sum of a product and its transpose
        is not bitwise symmetric); done every few updates, it keeps P symmetric to rounding."""
        np.add(self._P, self._P.T, out=self._scratch)
        np.multiply(self._scratch, 0.5, out=self._P)

    def add_landmark(self, z: np.ndarray, R: np.ndarray) -> int:
        """Initialize a landmark from the inverse measurement model; returns its index.

        Its covariance is G_x P_xx G_x^T + G_z R G_z^T and its cross-covariance with the rest of
        the state G_x P_x,: (the new landmark is as uncertain as the pose it was seen from).
        """
        m, G_x, G_z = point_landmark.inverse(self._x[:3], z)
        cross = G_x @ self._P[:3, :]  # 2 x n
        block = G_x @ self._P[:3, :3] @ G_x.T + G_z @ R @ G_z.T
        return self._insert_landmark(m, cross, block)

    def add_anchor(self) -> int:
        """Keep a copy of the current pose (mean, covariance and cross-covariances: it is the same
        random variable) for a bearing-only landmark first seen from it; returns the anchor's index."""
        n = self.size
        P = np.empty((n + 3, n + 3))
        P[:n, :n] = self._P
        P[n:, :n] = self._P[:3, :]
        P[:n, n:] = self._P[:, :3]
        P[n:, n:] = self._P[:3, :3]
        self._set(np.concatenate((self._x, self._x[:3])), P, np.concatenate((self._first, self._x[:3])))
        self.n_anchors += 1
        return self.n_anchors - 1

    def anchor_pose(self, a: int) -> np.ndarray:
        r = self._landmarks_end + 3 * a
        return self._x[r:r + 3].copy()

    def add_landmark_from_anchor(self, a: int, bearing_a: float, variance_a: float, bearing_b: float,
                                 variance_b: float) -> int:
        """Initialize a bearing-only landmark where its first ray (from anchor ``a``) meets the one
        seen now, with the covariance and cross-covariances propagated through the intersection's
        Jacobians; the anchor is dropped. Returns the landmark's index."""
        r = self._landmarks_end + 3 * a
        m, J_a, J_b, j_a, j_b, _ = bearing.triangulate(self._x[r:r + 3], bearing_a, self._x[:3], bearing_b)
        P = self._P
        cross = J_a @ P[r:r + 3, :] + J_b @ P[:3, :]  # 2 x n
        block = (J_a @ P[r:r + 3, r:r + 3] @ J_a.T + J_b @ P[:3, :3] @ J_b.T + J_a @ P[r:r + 3, :3] @ J_b.T
                 + J_b @ P[:3, r:r + 3] @ J_a.T + variance_a * j_a @ j_a.T + variance_b * j_b @ j_b.T)
        j = self._insert_landmark(m, cross, block)
        self.remove_anchor(a)
        return j

    def remove_anchor(self, a: int) -> None:
        """Drop an anchor (its landmark was initialized, or never seen again)."""
        r = self._landmarks_end + 3 * a
        keep = np.concatenate((np.arange(r), np.arange(r + 3, self.size)))
        self._set(self._x[keep], self._P[np.ix_(keep, keep)], self._first[keep])
        self.n_anchors -= 1

    def _insert_landmark(self, m: np.ndarray, cross: np.ndarray, block: np.ndarray) -> int:
        """Put a landmark with mean ``m``, cross-covariance ``cross`` (2 x n) and covariance ``block``
        after the last landmark (before the anchors)."""
        n, e = self.size, self._landmarks_end
        order = np.concatenate((np.arange(e), [n, n + 1], np.arange(e, n)))
        P = np.empty((n + 2, n + 2))
        P[:n, :n] = self._P
        P[n:, :n] = cross
        P[:n, n:] = cross.T
        P[n:, n:] = 0.5 * (block + block.T)
        x, first = np.concatenate((self._x, m)), np.concatenate((self._first, m))
        if self.n_anchors:
            x, P, first = x[order], P[np.ix_(order, order)], first[order]
        self._set(x, P, first)
        self.n_landmarks += 1
        return self.n_landmarks - 1

    def remove_landmarks(self, indices: list[int]) -> None:
        """Drop landmarks (marginalizing a Gaussian is deleting its rows and columns)."""
        if not indices:
            return
        keep = np.setdiff1d(np.arange(self.n_landmarks), indices)
        rows = np.concatenate((np.arange(self.base), (self.base + 2 * keep[:, None] + np.arange(2)).ravel(),
                               np.arange(self._landmarks_end, self.size)))
        self._set(self._x[rows], self._P[np.ix_(rows, rows)], self._first[rows])
        self.n_landmarks = len(keep)

    def _set(self, x: np.ndarray, P: np.ndarray, first: np.ndarray) -> None:
        self._x, self._P, self._first = x, np.ascontiguousarray(P), first
        self._scratch = np.empty_like(self._P)


def joint_innovation(filter_: EkfSlam, pairs: list[tuple[int, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The stacked innovation and its joint covariance for several (landmark, z, R) pairings at once:
    what joint compatibility tests. Only the pose and the paired landmarks' rows of P are read."""
    P = filter_._P
    H_rows: list[tuple[np.ndarray, np.ndarray, int]] = []
    nus: list[np.ndarray] = []
    Rs: list[np.ndarray] = []
    columns: list[int] = []
    for j, z, R in pairs:
        k = filter_.row(j)
        h, H_x, H_m = filter_._jacobians(k)
        H_rows.append((H_x, H_m, k))
        nus.append(z - h)
        Rs.append(R)
        columns.extend((k, k + 1))
    index = np.concatenate((np.arange(3), np.unique(columns)))
    position = {c: i for i, c in enumerate(index)}
    H = np.zeros((2 * len(pairs), len(index)))
    for row, (H_x, H_m, k) in enumerate(H_rows):
        H[2 * row:2 * row + 2, :3] = H_x
        H[2 * row:2 * row + 2, [position[k], position[k + 1]]] = H_m
    S = H @ P[np.ix_(index, index)] @ H.T
    for row, R in enumerate(Rs):
        S[2 * row:2 * row + 2, 2 * row:2 * row + 2] += R
    return np.concatenate(nus), S
