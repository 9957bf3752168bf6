"""EKF-SLAM for camera logs: the base's 6-DoF pose and a bounded local map of 3D points in one filter.

Every frame predicts with the visual odometry's step and its covariance. Each keyframe corrects with
its keypoints that have depth (RGB-D or stereo), each a 3D point in the base frame whose covariance
is the back-projection's of its pixel and depth sigmas. The pose error is (dt, dtheta) in the world
frame, a perturbation on the left (R = exp(dtheta) R_hat), so the points' Jacobians stay simple.

Association (``known``, a camera's default): the visual odometry's track ids, each still inside the
chi-square gate; a keypoint whose track is not in the filter (every keypoint, with ``unknown``) may
pair with a local map point whose descriptor is within the signature gate and whose Mahalanobis
distance is inside the chi-square gate (maximum likelihood, each point once a frame). The local map
holds at most ``backend.visual.max_landmarks`` points: beyond it, the points seen longest ago leave
the filter (their rows and columns dropped, which marginalizes them exactly) and stay in the map as
they were. So a correction costs O(N^2) in that bound, not in the log's length. Written here because
no library runs an EKF over SE(3) and points.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.linalg import block_diag
from scipy.spatial.transform import Rotation

from backends import association as assoc
from backends.config import EkfConfig, with_sensor_defaults
from pipeline.geometry import planar_from_pose, skew
from pipeline.types import Estimate, EstimatorInput, OdometryStep, PoseRecord, VisualKeyframe
from pipeline.vision.keypoints import back_project, pair_distances

_POSE = 6  # the state's pose block: dt (3), dtheta (3)


@dataclass
class _Point:
    """A map point's bookkeeping beside its mean and covariance: which track it started as, its
    descriptor (the signature), colour, sightings and the keyframe that last saw it."""

    key: int
    track_id: int
    descriptor: np.ndarray
    colour: np.ndarray
    sightings: int
    last_seen: int


@dataclass
class _Observed:
    """A keyframe's keypoints with depth, in the base frame: ``z`` (M, 3), covariances (M, 3, 3), and
    the keyframe's rows they came from."""

    z: np.ndarray
    R: np.ndarray
    rows: np.ndarray


def _skews(v: np.ndarray) -> np.ndarray:
    """The cross-product matrices [v]x of the rows of ``v``: (N, 3) -> (N, 3, 3)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


class VisualEkfBackend:
    """EKF-SLAM over a camera log's steps and its keyframes' 3D points, with a bounded local map."""

    def __init__(self, config: EkfConfig, known_correspondence: bool) -> None:
        self.config = config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0, camera=True)
        self.visual = config.visual
        self.known = known_correspondence
        self.control_scale = float(config.control_covariance_scale or 1.0)
        self.T = np.eye(4)
        self.points = np.zeros((0, 3))
        self.P = np.zeros((_POSE, _POSE))
        self.active: list[_Point] = []
        self.retired: list[tuple[_Point, np.ndarray, np.ndarray]] = []  # left the filter: (point, mean, covariance)
        self.trajectory: list[PoseRecord] = []
        self.nis: list[float] = []
        self._gate = assoc.chi2_threshold(config.gate_probability, 3)
        self._new = assoc.chi2_threshold(config.new_landmark_probability, 3)
        self._keyframes = 0
        self._next_key = 0
        self.counts = {"paired": 0, "new": 0, "discarded": 0, "not_mapped": 0, "without_depth": 0, "rejected_by_gate": 0}
        self.correction_seconds: list[float] = []

    def step(self, frame: EstimatorInput) -> None:
        """Predict by the frame's step; correct and grow the map at a keyframe."""
        self._predict(frame.control)
        if frame.keyframe is not None:
            started = time.perf_counter()
            self._keyframe(frame.keyframe)
            self.correction_seconds.append(time.perf_counter() - started)
        self.trajectory.append(self._pose_record(frame.stamp_ns))

    def _predict(self, control: OdometryStep) -> None:
        """T <- T T_delta; the step's covariance (x, y, z, roll, pitch, yaw on its right) rotated to the world."""
        R, dR, dt = self.T[:3, :3], control.T_delta[:3, :3], control.T_delta[:3, 3]
        F = np.eye(_POSE)
        F[:3, 3:] = -skew(R @ dt)
        R_new = R @ dR
        G = np.zeros((_POSE, _POSE))
        G[:3, :3] = G[3:, 3:] = R_new
        self.T = self.T @ control.T_delta
        P = self.P
        P[:_POSE, :] = F @ P[:_POSE, :]
        P[:, :_POSE] = P[:, :_POSE] @ F.T
        P[:_POSE, :_POSE] += G @ (control.covariance * self.control_scale) @ G.T

    def _keyframe(self, keyframe: VisualKeyframe) -> None:
        """Pair the keyframe's points with depth and correct with the pairs, add the best new points,
        bound the map. With known correspondence the odometry's tracks correct first, so that the
        pairing of the rest is searched around a pose they have fixed: after a tracking loss the pose
        is decimetres uncertain, and in a gate that wide repeated texture pairs by the dozen wrongly."""
        self._keyframes += 1
        observed = self._observed(keyframe)
        pairing = [assoc.NEW] * len(observed.z)
        if self.known and self.active and len(observed.z):
            pairing = self._by_track(keyframe, observed, *self._predicted())
            self._correct_with(observed, [(i, j) for i, j in enumerate(pairing) if j >= 0])
        free = [i for i, j in enumerate(pairing) if j == assoc.NEW]
        if self.active and free:
            taken = np.zeros(len(self.active), bool)
            taken[[j for j in pairing if j >= 0]] = True
            found = self._by_likelihood(keyframe, observed, np.array(free), ~taken, *self._predicted())
            for i, j in zip(free, found):
                pairing[i] = j
            self._correct_with(observed, [(i, j) for i, j in zip(free, found) if j >= 0])
        new = [i for i, j in enumerate(pairing) if j == assoc.NEW]
        self.counts["discarded"] += sum(j == assoc.DISCARD for j in pairing)
        self._add(keyframe, observed, new)
        self._bound()

    def _correct_with(self, observed: _Observed, paired: list[tuple[int, int]]) -> None:
        """Correct with the (observation, point) pairs, and count them as sightings."""
        if not paired:
            return
        self._correct(observed, paired)
        self.counts["paired"] += len(paired)
        for _, j in paired:
            point = self.active[j]
            point.sightings += 1
            point.last_seen = self._keyframes

    def _observed(self, keyframe: VisualKeyframe) -> _Observed:
        """The keyframe's keypoints with depth as base-frame points with covariances (the depth's sigma
        scaled: keypoints sit on edges and corners, where depth errs most)."""
        rows = np.flatnonzero(np.isfinite(keyframe.depth) & (keyframe.depth > 0))
        self.counts["without_depth"] += len(keyframe.depth) - len(rows)
        sigma_z = self.visual.depth_sigma_scale * keyframe.depth_sigma[rows]
        z_cam, R_cam = back_project(keyframe.pixels[rows], keyframe.depth[rows], keyframe.sigma_px[rows], sigma_z, keyframe.K)
        X = keyframe.T_base_cam
        z = z_cam @ X[:3, :3].T + X[:3, 3]
        return _Observed(z, np.einsum("ij,njk,lk->nil", X[:3, :3], R_cam, X[:3, :3]), rows)

    def _predicted(self) -> tuple[np.ndarray, np.ndarray]:
        """Every active point as the base should see it (N, 3), and the Jacobian blocks (N, 3, 3) of that
        prediction in dtheta; in dt it is -R^T and in the point R^T for every point."""
        R, t = self.T[:3, :3], self.T[:3, 3]
        offsets = self.points - t
        h = offsets @ R
        return h, np.einsum("ji,njk->nik", R, _skews(offsets))

    def _blocks(self, j: np.ndarray, H_theta: np.ndarray) -> np.ndarray:
        """H P H^T (len(j), 3, 3) of the points ``j`` (their H blocks in dtheta ``H_theta``)."""
        R = self.T[:3, :3]
        P = self.P
        Hp = np.concatenate((np.broadcast_to(-R.T, (len(j), 3, 3)), H_theta[j]), axis=2)  # (n, 3, 6)
        Hl = R.T
        cols = _POSE + 3 * j[:, None] + np.arange(3)
        P_pp = P[:_POSE, :_POSE]
        P_pl = P[:_POSE][:, cols].transpose(1, 0, 2)  # (n, 6, 3)
        P_ll = P[cols[:, :, None], cols[:, None, :]]  # (n, 3, 3)
        cross = np.einsum("nij,njk,lk->nil", Hp, P_pl, Hl)
        return (np.einsum("nij,jk,nlk->nil", Hp, P_pp, Hp) + cross + cross.transpose(0, 2, 1)
                + np.einsum("ij,njk,lk->nil", Hl, P_ll, Hl))

    def _by_likelihood(self, keyframe: VisualKeyframe, observed: _Observed, obs: np.ndarray, open_points: np.ndarray,
                       h: np.ndarray, H_theta: np.ndarray) -> list[int]:
        """Maximum likelihood between observations ``obs`` and the points ``open_points`` (a mask), each at
        most once, over the pairs inside the signature gate only."""
        candidates = np.flatnonzero(open_points)
        M, N = len(obs), len(candidates)
        if N == 0:
            return [assoc.NEW] * M
        rows, cols = np.divmod(np.arange(M * N), N)
        mapped = np.stack([self.active[j].descriptor for j in candidates.tolist()])
        distance = pair_distances(keyframe.descriptors[observed.rows[obs]][rows], mapped[cols], keyframe.norm)
        close = distance <= (self.visual.max_hamming if keyframe.norm == cv2.NORM_HAMMING else self.visual.max_l2)
        rows, cols = rows[close], cols[close]
        d2 = np.full((M, N), np.inf)
        log_det = np.zeros((M, N))
        ambiguous = np.zeros(M, bool)
        if len(rows):
            S = self._blocks(candidates[cols], H_theta) + observed.R[obs[rows]]
            nu = observed.z[obs[rows]] - h[candidates[cols]]
            d2[rows, cols] = np.einsum("ni,ni->n", nu, np.linalg.solve(S, nu[:, :, None])[:, :, 0])
            log_det[rows, cols] = np.linalg.slogdet(S)[1]
            ambiguous = self._ambiguous(rows, cols, distance[close], d2, M, N)
            d2[ambiguous] = np.inf
        pairing = assoc.maximum_likelihood(d2, log_det, self._gate, self._new)
        return [assoc.DISCARD if ambiguous[i] else int(candidates[j]) if j >= 0 else j for i, j in enumerate(pairing)]

    def _ambiguous(self, rows: np.ndarray, cols: np.ndarray, distance: np.ndarray, d2: np.ndarray, M: int,
                   N: int) -> np.ndarray:
        """The observations whose best descriptor among the points inside their gate is not clearly
        better than the second best (Lowe's ratio test, as the odometry's matching): a repeated texture
        seen from a pose decimetres uncertain, where the likeliest point is as often a copy."""
        descriptor = np.full((M, N), np.inf)
        descriptor[rows, cols] = distance
        descriptor[~(d2 < self._gate)] = np.inf
        if N < 2:
            return np.zeros(M, bool)
        two = np.partition(descriptor, 1, axis=1)[:, :2]
        return np.isfinite(two[:, 1]) & (two[:, 0] > self.visual.descriptor_ratio * two[:, 1])

    def _by_track(self, keyframe: VisualKeyframe, observed: _Observed, h: np.ndarray, H_theta: np.ndarray) -> list[int]:
        """The visual odometry's track ids as the pairing where they name a point in the filter, each
        still inside the chi-square gate (DISCARD beyond it); NEW where the track is not in the filter."""
        where = {p.track_id: j for j, p in enumerate(self.active)}
        pairing = [where.get(i, assoc.NEW) for i in keyframe.point_ids[observed.rows].tolist()]
        rows = np.array([i for i, j in enumerate(pairing) if j >= 0], np.int64)
        if len(rows):
            cols = np.array([pairing[i] for i in rows], np.int64)
            S = self._blocks(cols, H_theta) + observed.R[rows]
            nu = observed.z[rows] - h[cols]
            outside = np.einsum("ni,ni->n", nu, np.linalg.solve(S, nu[:, :, None])[:, :, 0]) > self._gate
            for i in rows[outside].tolist():
                pairing[i] = assoc.DISCARD
            self.counts["rejected_by_gate"] += int(outside.sum())
        return pairing

    def _correct(self, observed: _Observed, paired: list[tuple[int, int]]) -> None:
        """One EKF update with every pair of the keyframe stacked."""
        rows = np.array([i for i, _ in paired])
        cols = np.array([j for _, j in paired])
        h, H_theta = self._predicted()
        R = self.T[:3, :3]
        n, m = len(self.P), len(rows)
        # H has, per pair, -R^T in dt, its dtheta block and R^T in its point: P H^T and H P H^T are
        # gathered from those columns instead of multiplied by the mostly zero 3m x n matrix.
        points = _POSE + 3 * cols[:, None] + np.arange(3)  # (m, 3): each pair's point columns
        PHt = (-(self.P[:, :3] @ R)[:, None, :] + np.einsum("nc,kdc->nkd", self.P[:, 3:_POSE], H_theta[cols])
               + self.P[:, points] @ R).reshape(n, 3 * m)
        HPHt = (-(R.T @ PHt[:3])[None] + np.einsum("kdc,cj->kdj", H_theta[cols], PHt[3:_POSE])
                + np.einsum("cd,kcj->kdj", R, PHt[points]))
        S = HPHt.reshape(3 * m, 3 * m) + block_diag(*observed.R[rows])
        nu = (observed.z[rows] - h[cols]).reshape(-1)
        S_blocks = S.reshape(m, 3, m, 3)[np.arange(m), :, np.arange(m), :]
        nu_blocks = nu.reshape(m, 3)
        self.nis += np.einsum("ni,ni->n", nu_blocks, np.linalg.solve(S_blocks, nu_blocks[:, :, None])[:, :, 0]).tolist()
        factor = np.linalg.cholesky(S)
        gain = np.linalg.solve(factor.T, np.linalg.solve(factor, PHt.T)).T  # P H^T S^-1
        dx = gain @ nu
        self.P = self.P - gain @ PHt.T
        self.P = 0.5 * (self.P + self.P.T)
        self.T[:3, 3] += dx[:3]
        self.T[:3, :3] = Rotation.from_rotvec(dx[3:_POSE]).as_matrix() @ self.T[:3, :3]
        self.points += dx[_POSE:].reshape(-1, 3)

    def _add(self, keyframe: VisualKeyframe, observed: _Observed, new: list[int]) -> None:
        """The new observations best placed (smallest covariance) join the filter, at most
        ``max_new_per_keyframe``; p = t + R z, its covariance and cross-covariance by the Jacobians."""
        if not new:
            return
        order = sorted(new, key=lambda i: float(np.trace(observed.R[i])))
        taken = np.array(order[:self.visual.max_new_per_keyframe])
        self.counts["new"] += len(taken)
        self.counts["not_mapped"] += len(order) - len(taken)
        R, t = self.T[:3, :3], self.T[:3, 3]
        world = observed.z[taken] @ R.T
        k = len(taken)
        jacobians = np.zeros((k, 3, _POSE))  # d p / d (dt, dtheta) of each new point
        jacobians[:, :, :3] = np.eye(3)
        jacobians[:, :, 3:] = -_skews(world)
        A = jacobians.reshape(3 * k, _POSE)
        cross = A @ self.P[:_POSE, :]
        own = A @ self.P[:_POSE, :_POSE] @ A.T
        own.reshape(k, 3, k, 3)[np.arange(k), :, np.arange(k), :] += np.einsum("ij,njk,lk->nil", R, observed.R[taken], R)
        self.P = np.block([[self.P, cross.T], [cross, own]])
        self.points = np.vstack((self.points, world + t))
        for i in taken.tolist():
            row = observed.rows[i]
            self.active.append(_Point(self._next_key, int(keyframe.point_ids[row]), keyframe.descriptors[row].copy(),
                                      keyframe.colours[row].copy(), 1, self._keyframes))
            self._next_key += 1

    def _bound(self) -> None:
        """The points seen longest ago leave the filter once it holds more than ``max_landmarks``."""
        excess = len(self.active) - self.visual.max_landmarks
        if excess <= 0:
            return
        order = sorted(range(len(self.active)), key=lambda j: (self.active[j].last_seen, self.active[j].sightings))
        leaving = sorted(order[:excess])
        for j in leaving:
            block = slice(_POSE + 3 * j, _POSE + 3 * j + 3)
            self.retired.append((self.active[j], self.points[j].copy(), self.P[block, block].copy()))
        keep = np.setdiff1d(np.arange(len(self.active)), leaving)
        index = np.concatenate((np.arange(_POSE), (_POSE + 3 * keep[:, None] + np.arange(3)).reshape(-1)))
        self.P = self.P[np.ix_(index, index)]
        self.points = self.points[keep]
        self.active = [self.active[j] for j in keep.tolist()]

    def _pose_record(self, stamp_ns: int) -> PoseRecord:
        """The pose now, with the covariance of (x, y, yaw) in the world frame."""
        planar = self.P[np.ix_([0, 1, 5], [0, 1, 5])]
        return PoseRecord(stamp_ns, planar_from_pose(self.T), planar.copy(), self.T.copy())

    def _map(self) -> list[tuple[_Point, np.ndarray, np.ndarray]]:
        """Every point the filter ever held: the retired as they left, the active as they are now."""
        active = [(p, self.points[j], self.P[_POSE + 3 * j:_POSE + 3 * j + 3, _POSE + 3 * j:_POSE + 3 * j + 3])
                  for j, p in enumerate(self.active)]
        return self.retired + active

    def landmark_table(self) -> list[dict]:
        """The map's points seen at least ``min_sightings`` times, with their 3D covariances."""
        table = []
        for point, mean, cov in self._map():
            if point.sightings < self.config.min_sightings:
                continue
            table.append({"id": point.key, "log_id": point.track_id, "x": float(mean[0]), "y": float(mean[1]),
                          "z": float(mean[2]), "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]),
                          "cov_yy": float(cov[1, 1]), "cov_xz": float(cov[0, 2]), "cov_yz": float(cov[1, 2]),
                          "cov_zz": float(cov[2, 2]), "sightings": point.sightings, "existence": 1.0, "confirmed": True,
                          "signature": None})
        return table

    def metrics(self) -> dict:
        """The map's size, what became of the keyframes' observations, the mean NIS and a keyframe's cost."""
        seconds = np.array(self.correction_seconds)
        likelihood = "maximum_likelihood with descriptor signatures"
        return {"mode": "visual_ekf_slam", "association": f"visual odometry tracks, then {likelihood}" if self.known else
                likelihood, "keyframes": self._keyframes,
                "landmarks": len(self.active) + len(self.retired), "active_landmarks": len(self.active),
                "retired_landmarks": len(self.retired), "observations": dict(self.counts),
                "mean_nis": float(np.mean(self.nis)) if self.nis else None,
                "keyframe_ms_mean": float(1e3 * seconds.mean()) if seconds.size else None,
                "keyframe_ms_max": float(1e3 * seconds.max()) if seconds.size else None}

    def result(self) -> Estimate:
        """The path, the map with covariances, and the confirmed points as the sparse coloured map."""
        table = self.landmark_table()
        confirmed = [(p, mean) for p, mean, _ in self._map() if p.sightings >= self.config.min_sightings]
        points = np.array([mean for _, mean in confirmed]).reshape(-1, 3)
        colours = np.array([p.colour for p, _ in confirmed], np.uint8).reshape(-1, 3)
        return Estimate(list(self.trajectory), table, nis=list(self.nis), nis_dof=3, metrics=self.metrics(),
                        sparse_points=points, sparse_colours=colours)
