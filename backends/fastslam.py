"""FastSLAM 2.0 (and 1.0) as a pipeline stage: a particle filter over paths, one small EKF per
landmark and particle, data association per particle.

Per frame, for every particle at once (numpy over the particle axis):
- FastSLAM 2.0 (Montemerlo et al. 2003): the pose is drawn from the proposal that folds each
  observation into the motion prior in turn (mean and covariance of the pose given the control and
  the observations so far), and the weight is the likelihood of each observation under the
  prior then; FastSLAM 1.0 draws from the motion model alone and weighs by the observation's
  likelihood at the drawn pose.
- Association per particle: the log's ids, or maximum likelihood on the Mahalanobis distance with
  a chi-square gate; an observation beyond the new-landmark quantile of every landmark starts one,
  one between the two is discarded. Landmark existence per particle, as in the EKF: log-odds up on
  a sighting, down on a scan that expected it in view; a landmark with fewer than ``min_sightings``
  whose existence falls below ``existence_remove`` dies, so a spurious one does not outlive its particle's doubt.
- Resampling (systematic) when the effective sample size falls below a share of the particles.
  The maps are shared between particles copy-on-write (``backends.particle_maps``), so a resample
  copies no landmark.

The estimate is the path and map of the particle of highest weight at the end (its ancestors'
poses, decisions and innovations, recovered from the resampling record); each pose's covariance
is the spread of the weighted particles at that frame. The landmark covariances are the best
particle's: conditioned on its path, they leave the path's own uncertainty out.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import expit

from backends.association import chi2_threshold
from backends.config import FastSlamConfig, with_sensor_defaults
from backends.particle_maps import DEAD, ParticleMaps
from pipeline.geometry import planar_covariance, planar_from_pose, wrap_angle
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation, PoseRecord

NEW, DISCARD = -1, -2  # an observation's decision in a particle besides a landmark slot


def compose(poses: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pose (P, 3) moved by the step u (dx, dy, dtheta) in its own frame, and the step's
    Jacobians V (P, 3, 3)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    moved = np.column_stack((poses[:, 0] + c * u[0] - s * u[1], poses[:, 1] + s * u[0] + c * u[1],
                             wrap_angle(poses[:, 2] + u[2])))
    V = np.zeros((len(poses), 3, 3))
    V[:, 0, 0], V[:, 0, 1], V[:, 1, 0], V[:, 1, 1], V[:, 2, 2] = c, -s, s, c, 1.0
    return moved, V


def _rotations(headings: np.ndarray) -> np.ndarray:
    """R(theta) (P, 2, 2) of each heading: base-frame vectors into the world."""
    c, s = np.cos(headings), np.sin(headings)
    R = np.empty((len(headings), 2, 2))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    return R


def observe(poses: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each landmark (P, 2) as seen from its particle's pose (P, 3) in the base frame, with the
    Jacobians with respect to the pose (P, 2, 3) and to the landmark (P, 2, 2)."""
    H_m = np.transpose(_rotations(poses[:, 2]), (0, 2, 1))  # R(theta)': world vectors into the base
    z = np.einsum("pij,pj->pi", H_m, landmarks - poses[:, :2])
    H_x = np.empty((len(poses), 2, 3))
    H_x[:, :, :2] = -H_m
    H_x[:, 0, 2], H_x[:, 1, 2] = z[:, 1], -z[:, 0]
    return z, H_x, H_m


def _log_gaussian(nu: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ln N(nu; 0, S) and nu' S^-1 nu for 2-vectors (P, 2) and covariances (P, 2, 2)."""
    S_inv = np.linalg.inv(S)
    d2 = np.einsum("pi,pij,pj->p", nu, S_inv, nu)
    return -0.5 * d2 - np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(S)), d2


def _sandwich(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A B A' for stacks of matrices."""
    return np.einsum("pij,pjk,plk->pil", A, B, A)


@dataclass
class _FrameRecord:
    """What every particle did in one frame (before resampling), and how the particles were then
    drawn: enough to recover the best particle's lineage at the end."""

    stamp_ns: int
    poses: np.ndarray  # (P, 3)
    decisions: np.ndarray  # (P, observations): a slot, or DISCARD
    nis: np.ndarray  # (P, observations): NaN where not associated with a mapped landmark
    covariance: np.ndarray  # (3, 3): the weighted particles' spread
    parents: np.ndarray | None = None  # (P,) after resampling at this frame
    weights: np.ndarray | None = None  # (P,) the normalized weights the resampling drew from


class FastSlamBackend:
    """FastSLAM over frames: ``step`` per frame, ``result`` for the best particle's path and map."""

    def __init__(self, config: FastSlamConfig, known_correspondence: bool) -> None:
        self.config = config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)
        assert config.view_range_m is not None and config.view_fov_deg is not None
        self.known = known_correspondence
        P = config.particles
        self.rng = np.random.default_rng(config.seed)
        self.poses = np.zeros((P, 3))
        self.log_weights = np.zeros(P)
        self.maps = ParticleMaps(P, config.chunk_landmarks)
        self.slot_of_id: dict[int, int] = {}  # known correspondence: every particle holds id k at the same slot
        self.records: list[_FrameRecord] = []
        self.resamples = 0
        self._gate = chi2_threshold(config.gate_probability, 2)
        self._robust_gate = np.inf if config.robust_probability is None else chi2_threshold(config.robust_probability, 2)
        self._new = chi2_threshold(config.new_landmark_probability, 2)
        # The likelihood a new landmark is given: that of an observation at the new-landmark quantile.
        self._log_new = -0.5 * self._new
        self._half_fov = np.radians(config.view_fov_deg) / 2
        self.control_noise_scale = 1.0  # the stated control noise's scale, as the innovations say (adaptive)

    # -- one frame ---------------------------------------------------------------------------------------

    def step(self, frame: EstimatorInput) -> None:
        """Move every particle by the control, fold the observations in, update the maps, resample."""
        config = self.config
        observations = frame.observations
        if config.observation_covariance_scale != 1.0:
            observations = tuple(replace(o, R=o.R * config.observation_covariance_scale) for o in observations)
        u = planar_from_pose(frame.control.T_delta)
        assert config.control_covariance_scale is not None
        Q = planar_covariance(frame.control.covariance) * config.control_covariance_scale * self.control_noise_scale \
            + 1e-12 * np.eye(3)
        mean, V = compose(self.poses, u)
        covariance = _sandwich(V, np.broadcast_to(Q, V.shape))
        P, M = config.particles, len(observations)
        decisions = np.full((P, M), DISCARD, dtype=np.int64)
        if config.version == 2:
            for i, obs in enumerate(observations):
                decisions[:, i] = self._associate(obs, mean, covariance)
                mean, covariance = self._fold_in(obs, decisions[:, i], mean, covariance)
            drawn = self._draw(mean, covariance)
        else:  # FastSLAM 1.0: the motion model's draw, then association at the drawn pose
            drawn = self._draw(mean, covariance)
            for i, obs in enumerate(observations):
                decisions[:, i] = self._associate(obs, drawn, np.zeros_like(covariance))
        nis = np.full((P, M), np.nan)
        for i, obs in enumerate(observations):
            nis[:, i] = self._update(obs, decisions[:, i], drawn, weigh=config.version == 1)
            decisions[:, i] = self._start_landmarks(obs, decisions[:, i], drawn)
        if frame.scanned and not self.known:
            self._probation(drawn, decisions)
        self.poses = drawn
        weights = self._normalized()
        spread = drawn - np.average(drawn, axis=0, weights=weights)
        spread[:, 2] = wrap_angle(spread[:, 2])
        record = _FrameRecord(frame.stamp_ns, drawn.copy(), decisions, nis,
                              np.einsum("p,pi,pj->ij", weights, spread, spread))
        if 1.0 / np.sum(weights**2) < config.resample_share * P:
            record.parents, record.weights = self._resample(weights), weights
        self.records.append(record)

    def _associate(self, obs: LandmarkObservation, mean: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """Each particle's landmark slot for the observation, or NEW, or DISCARD."""
        P = self.config.particles
        if self.known:
            if obs.landmark_id is None:  # as the EKF does: an observation without an id cannot be placed
                return np.full(P, DISCARD, dtype=np.int64)
            slot = self.slot_of_id.get(obs.landmark_id)
            return np.full(P, NEW if slot is None else slot, dtype=np.int64)
        if self.maps.slots() == 0:
            return np.full(P, NEW, dtype=np.int64)
        means, covs, existence = self.maps.all_landmarks()
        c, s = np.cos(mean[:, 2])[:, None], np.sin(mean[:, 2])[:, None]
        seen_at = mean[:, None, :2] + np.stack((c * obs.z[0] - s * obs.z[1], s * obs.z[0] + c * obs.z[1]), -1)
        # Only landmarks near where some particle puts the observation are scored (cheap distances first).
        near = np.flatnonzero(np.any((np.sum((means - seen_at) ** 2, axis=-1) < self.config.candidate_radius_m**2)
                                     & (existence > DEAD), axis=0))
        if len(near) == 0:
            return np.full(P, NEW, dtype=np.int64)
        means, covs, alive = means[:, near], covs[:, near], existence[:, near] > DEAD
        dx, dy = means[..., 0] - mean[:, 0:1], means[..., 1] - mean[:, 1:2]
        z_hat = np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1)  # (P, S, 2)
        H_m = np.broadcast_to(np.stack((np.stack((c, s), -1), np.stack((-s, c), -1)), -2), (P, len(near), 2, 2))
        H_x = np.concatenate((-H_m, np.stack((z_hat[..., 1], -z_hat[..., 0]), -1)[..., None]), axis=-1)  # (P, S, 2, 3)
        S = np.einsum("psij,psjk,pslk->psil", H_m, covs, H_m) + obs.R \
            + np.einsum("psij,pjk,pslk->psil", H_x, covariance, H_x)
        nu = obs.z - z_hat
        a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * d - b * b
        d2 = (d * nu[..., 0] ** 2 - 2 * b * nu[..., 0] * nu[..., 1] + a * nu[..., 1] ** 2) / det
        d2 = np.where(alive, d2, np.inf)
        cost = np.where(d2 < self._gate, d2 + np.log(np.where(alive, det, 1.0)), np.inf)
        best = np.argmin(cost, axis=1)
        paired = np.isfinite(cost[np.arange(P), best])
        nearest = d2.min(axis=1)
        return np.where(paired, near[best], np.where(nearest > self._new, NEW, DISCARD)).astype(np.int64)

    def _fold_in(self, obs: LandmarkObservation, slots: np.ndarray, mean: np.ndarray, covariance: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """FastSLAM 2.0's proposal: the pose's mean and covariance given this observation too (for
        particles that associated it with a mapped landmark), and its weight from the prior."""
        rows = np.flatnonzero(slots >= 0)
        new = slots == NEW
        self.log_weights[new] += self._log_new
        if len(rows) == 0:
            return mean, covariance
        m, Sigma_m, _ = self.maps.gather(rows, slots[rows])
        z_hat, H_x, H_m = observe(mean[rows], m)
        Q_j = _sandwich(H_m, Sigma_m) + obs.R
        nu = obs.z - z_hat
        predicted = _sandwich(H_x, covariance[rows]) + Q_j
        _, d2 = _log_gaussian(nu, predicted)
        # An outlying innovation (a wrong id, a far loop) is weighed as if its noise were d2 / gate times
        # larger (a Huber weight): it may not drag the pose by metres in one step, nor the noise scale.
        inflation = np.maximum(d2 / self._robust_gate, 1.0)
        log_likelihood, _ = _log_gaussian(nu, predicted * inflation[:, None, None])
        self.log_weights[rows] += log_likelihood
        self._adapt(float(np.average(np.minimum(d2, self._robust_gate), weights=self._normalized()[rows])))
        Q_j = Q_j * inflation[:, None, None]
        Q_inv = np.linalg.inv(Q_j)
        information = np.einsum("pji,pjk,pkl->pil", H_x, Q_inv, H_x) + np.linalg.inv(covariance[rows])
        proposal = np.linalg.inv(information)
        shift = np.einsum("pij,pkj,pkl,pl->pi", proposal, H_x, Q_inv, nu)
        mean, covariance = mean.copy(), covariance.copy()
        mean[rows] = mean[rows] + shift
        mean[rows, 2] = wrap_angle(mean[rows, 2])
        covariance[rows] = 0.5 * (proposal + np.transpose(proposal, (0, 2, 1)))
        return mean, covariance

    def _adapt(self, nis: float) -> None:
        """Covariance matching on the motion noise: each innovation of a mapped landmark under the
        motion prior moves the control noise's scale by (NIS / 2)^rate, never below 1: a log that
        understates its odometry noise leaves the particles too close together to hold the path."""
        if self.config.adaptive_noise:
            ratio = max(nis, 1e-3) / 2.0
            self.control_noise_scale = float(np.clip(self.control_noise_scale * ratio**self.config.adaptive_rate, 1.0,
                                                     self.config.max_noise_scale))

    def _draw(self, mean: np.ndarray, covariance: np.ndarray) -> np.ndarray:
        """One pose per particle from its Gaussian."""
        L = np.linalg.cholesky(covariance + 1e-12 * np.eye(3))
        drawn = mean + np.einsum("pij,pj->pi", L, self.rng.standard_normal(mean.shape))
        drawn[:, 2] = wrap_angle(drawn[:, 2])
        return drawn

    def _update(self, obs: LandmarkObservation, slots: np.ndarray, poses: np.ndarray, weigh: bool) -> np.ndarray:
        """Each associated landmark's EKF update from its particle's drawn pose; the NIS per particle
        (NaN where not associated). FastSLAM 1.0 also weighs each particle by the likelihood here."""
        nis = np.full(len(slots), np.nan)
        rows = np.flatnonzero(slots >= 0)
        if weigh:
            self.log_weights[slots == NEW] += self._log_new
        if len(rows) == 0:
            return nis
        m, Sigma, existence = self.maps.gather(rows, slots[rows])
        z_hat, _, H_m = observe(poses[rows], m)
        S = _sandwich(H_m, Sigma) + obs.R
        nu = obs.z - z_hat
        log_likelihood, nis[rows] = _log_gaussian(nu, S)
        if weigh:
            self.log_weights[rows] += log_likelihood
        K = np.einsum("pij,pkj,pkl->pil", Sigma, H_m, np.linalg.inv(S))
        m = m + np.einsum("pij,pj->pi", K, nu)
        Sigma = Sigma - np.einsum("pij,pjk,pkl->pil", K, H_m, Sigma)
        Sigma = 0.5 * (Sigma + np.transpose(Sigma, (0, 2, 1)))
        sightings = self.maps.sightings_at(rows, slots[rows]) + 1
        self.maps.write(rows, slots[rows], m, Sigma, np.minimum(existence + self.config.existence_hit,
                                                                 self.config.existence_max), sightings)
        return nis

    def _start_landmarks(self, obs: LandmarkObservation, slots: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """New landmarks where the particles decided NEW; the slots they took replace NEW."""
        rows = np.flatnonzero(slots == NEW)
        if len(rows) == 0:
            return slots
        R_world = _rotations(poses[rows, 2])
        means = poses[rows, :2] + np.einsum("pij,j->pi", R_world, obs.z)
        covariances = _sandwich(R_world, np.broadcast_to(obs.R, (len(rows), 2, 2)))
        taken = self.maps.add(rows, means, covariances, self.config.existence_hit)
        if self.known:
            assert obs.landmark_id is not None and len(set(taken.tolist())) == 1
            self.slot_of_id[obs.landmark_id] = int(taken[0])
        slots = slots.copy()
        slots[rows] = taken
        return slots

    def _probation(self, poses: np.ndarray, decisions: np.ndarray) -> None:
        """Landmarks in view but not seen (nor started) this frame lose existence; unconfirmed ones
        below the threshold die."""
        means, _, existence = self.maps.all_landmarks()
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        dx, dy = means[..., 0] - poses[:, 0:1], means[..., 1] - poses[:, 1:2]
        ahead, left = c * dx + s * dy, -s * dx + c * dy
        in_view = (existence > DEAD) & (np.hypot(ahead, left) <= self.config.view_range_m) & \
            (np.abs(np.arctan2(left, ahead)) <= self._half_fov)
        rows, columns = np.nonzero(decisions >= 0)
        in_view[rows, decisions[rows, columns]] = False
        particles, slots = np.nonzero(in_view)
        if len(particles) == 0:
            return
        lowered = existence[particles, slots] - self.config.existence_miss
        unconfirmed = self.maps.sightings_at(particles, slots) < self.config.min_sightings
        lowered = np.where(unconfirmed & (lowered < self.config.existence_remove), DEAD, lowered)
        self.maps.write(particles, slots, existence=lowered)

    def _normalized(self) -> np.ndarray:
        w = np.exp(self.log_weights - self.log_weights.max())
        return w / w.sum()

    def _resample(self, weights: np.ndarray) -> np.ndarray:
        """Systematic (low-variance) resampling: the parent of each new particle."""
        P = len(weights)
        positions = (self.rng.random() + np.arange(P)) / P
        parents = np.minimum(np.searchsorted(np.cumsum(weights), positions), P - 1)
        self.poses = self.poses[parents]
        self.maps.resample(parents)
        self.log_weights = np.zeros(P)
        self.resamples += 1
        return parents

    # -- the estimate -------------------------------------------------------------------------------------

    def _lineage(self) -> tuple[np.ndarray, int]:
        """The best particle's index in each frame's record (before that frame's resampling), and its
        row in the maps now."""
        K = len(self.records)
        last = self.records[-1]
        if last.weights is None:
            index = row = int(np.argmax(self.log_weights))
        else:  # resampled at the last frame: the heaviest particle before it (systematic resampling kept it)
            index = int(np.argmax(last.weights))
            assert last.parents is not None
            row = int(np.flatnonzero(last.parents == index)[0])
        lineage = np.empty(K, dtype=np.int64)
        lineage[-1] = index
        for k in range(K - 2, -1, -1):
            parents = self.records[k].parents
            lineage[k] = lineage[k + 1] if parents is None else parents[lineage[k + 1]]
        return lineage, row

    def result(self) -> Estimate:
        if not self.records:
            return Estimate([], metrics=self.metrics())
        lineage, row = self._lineage()
        trajectory = [PoseRecord(r.stamp_ns, r.poses[i].copy(), r.covariance) for r, i in zip(self.records, lineage)]
        decisions: list[tuple[int, int, int | None]] = []
        nis: list[float] = []
        for k, (record, i) in enumerate(zip(self.records, lineage)):
            for j, slot in enumerate(record.decisions[i]):
                decisions.append((k, j, int(slot) if slot >= 0 else None))
                if np.isfinite(record.nis[i, j]):
                    nis.append(float(record.nis[i, j]))
        table = self._landmark_table(row)
        alive = {lm["id"] for lm in table}
        decisions = [(k, j, slot if slot in alive else None) for k, j, slot in decisions]
        return Estimate(trajectory, table, [], decisions, nis, 2, metrics=self.metrics())

    def _landmark_table(self, row: int) -> list[dict]:
        count = int(self.maps.counts[row])
        slots = np.arange(count)
        means, covs, existence = self.maps.gather(np.full(count, row), slots) if count else (np.zeros((0, 2)),) * 3
        sightings = self.maps.sightings_of(row)
        log_ids = {slot: log_id for log_id, slot in self.slot_of_id.items()}
        table = []
        for slot in range(count):
            if existence[slot] == DEAD:
                continue
            confirmed = self.known or sightings[slot] >= self.config.min_sightings
            table.append({"id": slot, "log_id": log_ids.get(slot), "x": float(means[slot, 0]), "y": float(means[slot, 1]),
                          "cov_xx": float(covs[slot, 0, 0]), "cov_xy": float(covs[slot, 0, 1]),
                          "cov_yy": float(covs[slot, 1, 1]), "sightings": int(sightings[slot]),
                          "existence": float(expit(existence[slot])), "confirmed": bool(confirmed), "signature": None})
        return table

    def metrics(self) -> dict:
        weights = self._normalized()
        mean = np.average(self.poses, axis=0, weights=weights)
        return {"mode": f"fastslam_{self.config.version}", "particles": self.config.particles,
                "association": "known" if self.known else "maximum_likelihood", "resamples": self.resamples,
                "effective_sample_size": float(1.0 / np.sum(weights**2)),
                "noise_scales": {"control": round(self.control_noise_scale, 3)},
                "weighted_mean_pose": [float(v) for v in mean], "map_chunks_in_use": self.maps.chunks_in_use,
                "landmarks": len(self._landmark_table(int(np.argmax(self.log_weights)))) if self.records else 0}
