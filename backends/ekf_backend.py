"""EKF-SLAM as a pipeline stage: controls and observations in, a trajectory, a map and metrics out.

Per frame: predict with the control (x (+) u with the control's own covariance, plus the odometry
motion model's alpha noise when configured), associate each
observation (the log's ids, or maximum likelihood / JCBB on Mahalanobis distance), correct, start
landmarks for new observations, and run landmark probation: a landmark's existence log-odds rises
with each sighting and falls on each scan where it was expected in view but not seen; a candidate is
confirmed after ``min_sightings``, and a candidate falling below ``existence_remove`` before that is
removed. Confirmed landmarks are never removed: trees and poles are missed often (occlusion, a
detector's misses), and removing a real landmark throws away the loop closures it would give.
With known correspondence no landmark is removed; an optional wide gate rejects observations whose
id looks wrong (Victoria Park has a few, with innovations of 5-10 m). NIS (per correction) is kept;
NEES and the association's precision are evaluation's (``pipeline.evaluation``), from the trajectory's
covariances and from what became of each observation (``Estimate.decisions``): the filter never sees truth.
With ``bearing_only`` each observation keeps only its bearing (variance propagated from its R) and
a landmark is initialized with delay from two rays (``backends.bearing``); that needs known ids.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import expit

from backends import association as assoc
from backends import bearing, odometry_bias, point_landmark
from backends.candidates import Candidate, CandidateBuffer
from backends.config import EkfConfig, with_sensor_defaults
from backends.ekf_slam import EkfSlam, joint_innovation
from backends.noise_adaptation import NoiseAdaptation
from pipeline.motion_models import OdometryNoise, compose_jacobians, compose_motion, odometry_control, odometry_jacobians
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_covariance, planar_from_pose
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation, OdometryStep, PoseRecord

ObservationRef = tuple[int, int]  # (frame, index of the observation in its frame)

_LINEAR_SIGMAS = 3.0  # a bearing update needs the landmark farther than this many standard deviations


@dataclass
class LandmarkRecord:
    """What the map knows about one landmark besides its Gaussian."""

    key: int  # stable id of the landmark in this run's map
    first_frame: int
    log_id: int | None = None  # the log's id under known correspondence
    sightings: int = 0
    existence: float = 0.0
    signature: float | None = None
    signature_variance: float = 0.0


class EkfSlamBackend:
    """Drives an EkfSlam over frames and keeps the map's bookkeeping and the consistency record."""

    def __init__(self, config: EkfConfig, known_correspondence: bool) -> None:
        if config.bearing_only and not known_correspondence:
            raise BadConfigError("backend.bearing_only=true needs known correspondence (backend.association=known): one "
                                 "bearing cannot be gated against a landmark's position well enough to pick it")
        self.config = config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)
        self.known = known_correspondence
        assert config.view_range_m is not None and config.view_fov_deg is not None  # filled in just above
        self._view_range_m, self._view_half_angle = config.view_range_m, np.radians(config.view_fov_deg) / 2
        self.filter = EkfSlam(first_estimates=config.first_estimate_jacobians, **_calibration(config))
        self._odometry_noise = OdometryNoise(*config.odometry_alphas) if any(config.odometry_alphas) else None
        self.records: list[LandmarkRecord] = []
        self.by_log_id: dict[int, int] = {}
        self.trajectory: list[PoseRecord] = []
        self.nis: list[float] = []
        self.decisions: list[tuple[int, int, int | None]] = []  # (frame, observation, landmark key or None)
        self.associations: list[tuple[int, int, LandmarkObservation]] = []  # (frame, landmark key, observation) used
        self.removed = 0
        self.discarded = 0
        self.rejected = 0  # known-correspondence observations whose id failed the gate
        self._next_key = 0
        self._anchored: list[int] = []  # the log ids of the filter's anchors, in the filter's order
        self._first_rays: dict[int, tuple[float, float, int]] = {}  # log id -> (bearing, variance, frame) of its anchor
        self._gate = assoc.chi2_threshold(config.gate_probability, 2)
        self._new = assoc.chi2_threshold(config.new_landmark_probability, 2)
        self._signature_gate = assoc.chi2_threshold(config.gate_probability, 1)
        self.candidates = CandidateBuffer(self._gate, config.candidate_sightings, config.candidate_max_age)
        self._bearing_gate = assoc.chi2_threshold(config.gate_probability, 1)
        adaptive = config.adaptive.mode  # auto and bank build a bank of these where the ids are hidden (registry)
        self.noise = None if adaptive == "none" else NoiseAdaptation(
            config.adaptive, applied=adaptive in ("apply", "observation"), adapt_control=adaptive == "apply")
        # The log-likelihood ratio of the sightings so far against all of them being new landmarks: what the
        # noise bank compares its filters by. A new landmark is uniform over the view, a circular sector.
        self.log_evidence = 0.0
        self._log_view_area = float(np.log(self._view_range_m**2 * self._view_half_angle))
        self._ambiguous: set[int] = set()  # this frame's observations with more than one landmark in their gate
        self._known_gate = (np.inf if config.known_gate_probability is None
                            else assoc.chi2_threshold(config.known_gate_probability, 2))

    def step(self, frame: EstimatorInput) -> None:
        """One frame: predict, associate, correct, add, probation."""
        index, observations = frame.index, frame.observations
        self._predict(frame.control)
        if self.config.observation_covariance_scale != 1.0:
            scale = self.config.observation_covariance_scale
            observations = tuple(replace(o, R=o.R * scale) for o in observations)
        if self.noise is not None and self.noise.applied:
            observations = tuple(replace(o, R=self.noise.observation_covariance(o.z, o.R)) for o in observations)
        if observations and self.config.bearing_only:
            seen = self._correct_bearings(index, observations)
        elif observations:
            pairing = self._associate(observations)
            seen = self._correct(index, observations, pairing)
        else:
            seen = set()
        if frame.scanned and not self.known:
            self._probation(seen)
        if self.noise is not None:
            self.noise.end_frame()
        self.trajectory.append(PoseRecord(frame.stamp_ns, self.filter.pose, self.filter.pose_covariance))

    def _predict(self, control: OdometryStep) -> None:
        u = planar_from_pose(control.T_delta)
        J_bias = walk = None
        if self.config.odometry_bias:  # the step as the estimated heading bias says it was
            u, J_bias = odometry_bias.corrected_step(u, self.filter.calibration)
            walk = odometry_bias.random_walk(u, self.config.odometry_bias_walk)
        Q = self.control_covariance(u, control)
        pose = self.filter.pose
        G, V = compose_jacobians(pose, u)
        self.filter.predict(compose_motion(pose, u), G, V, Q, None if J_bias is None else V @ J_bias, walk)

    def control_covariance(self, u: np.ndarray, control: OdometryStep) -> np.ndarray:
        """The covariance the filter gives the step ``u`` (x, y, theta) of ``control``: the control's
        own, scaled, with the noise scales and the odometry motion model's noise where they apply."""
        Q = planar_covariance(control.covariance) * self.config.control_covariance_scale
        if self.noise is not None:
            Q = self.noise.control_covariance(Q)
        if self._odometry_noise is not None:  # the odometry motion model's noise, mapped to (dx, dy, dtheta)
            delta = odometry_control(np.zeros(3), u)
            _, V_delta = odometry_jacobians(np.zeros(3), delta)
            Q = Q + V_delta @ np.diag(self._odometry_noise.variances(*delta)) @ V_delta.T
        return Q

    def _associate(self, observations: tuple[LandmarkObservation, ...]) -> list[int]:
        if self.known:
            return [self._known_pairing(o) for o in observations]
        N = self.filter.n_landmarks
        # Once per frame, for every observation's gate; not at all when no observation has a signature.
        signed = self.config.use_signature and any(o.signature is not None for o in observations)
        signatures = self._signatures() if signed else (np.empty(0), np.empty(0))
        d2 = log_det = np.empty((len(observations), 0))
        if N:  # every observation against every landmark in one pass
            d2, log_det = self.filter.gate_all(np.array([o.z for o in observations]), np.array([o.R for o in observations]))
        for i, obs in enumerate(observations):
            self._add_signature_distance(obs, d2[i], signatures)
        # An observation with a second landmark inside its gate says little about the noise: which one it is may be wrong.
        self._ambiguous = set(np.flatnonzero((d2 < self._gate).sum(axis=1) > 1).tolist()) if N else set()
        if self.config.joint_compatibility:
            def joint_d2(pairs: list[tuple[int, int]]) -> float:
                nu, S = joint_innovation(self.filter, [(j, observations[i].z, observations[i].R) for i, j in pairs])
                return float(nu @ np.linalg.solve(S, nu))
            return assoc.joint_compatibility(d2, self._gate, self._new, self.config.joint_probability, joint_d2)
        return assoc.maximum_likelihood(d2, log_det, self._gate, self._new)

    def _known_pairing(self, obs: LandmarkObservation) -> int:
        """The landmark of the observation's id, unless the gate says the id is wrong."""
        if obs.landmark_id is None:
            return assoc.DISCARD
        j = self.by_log_id.get(obs.landmark_id)
        if j is None:
            return assoc.NEW
        if not np.isfinite(self._known_gate):
            return j
        nu, S = self.filter.innovation(j, obs.z, obs.R)
        if float(nu @ np.linalg.solve(S, nu)) > self._known_gate:
            self.rejected += 1
            return assoc.DISCARD
        return j

    def _add_signature_distance(self, obs: LandmarkObservation, d2_row: np.ndarray,
                                mapped: tuple[np.ndarray, np.ndarray]) -> None:
        """Landmarks whose signature disagrees with the observation's leave the gate."""
        if not self.config.use_signature or obs.signature is None:
            return
        signatures, variances = mapped
        s2 = (obs.signature - signatures) ** 2 / (obs.signature_variance + variances + 1e-12)
        d2_row[s2 > self._signature_gate] = np.inf  # NaN (no signature) compares False: kept

    def _signatures(self) -> tuple[np.ndarray, np.ndarray]:
        """Each landmark's signature (NaN where it has none) and its variance, as arrays."""
        signatures = np.array([np.nan if r.signature is None else r.signature for r in self.records])
        return signatures, np.array([r.signature_variance for r in self.records])

    def _correct(self, index: int, observations: tuple[LandmarkObservation, ...], pairing: list[int]) -> set[int]:
        seen: set[int] = set()
        new: list[tuple[LandmarkObservation, ObservationRef, Candidate | None]] = []
        for i, (obs, j) in enumerate(zip(observations, pairing)):
            ref = (index, i)
            if j >= 0:
                nu, S = self.filter.update(j, obs.z, obs.R)
                self.nis.append(float(nu @ np.linalg.solve(S, nu)))
                self.log_evidence += assoc.log_ratio_to_new(self.nis[-1], float(np.log(np.linalg.det(S))),
                                                            self._log_view_area)
                if self.noise is not None and i not in self._ambiguous:
                    self.noise.record(obs.z, nu, S, obs.R)
                self._sighted(self.records[j], obs, ref)
                self.associations.append((index, self.records[j].key, obs))
                seen.add(j)
            elif j == assoc.NEW:
                new.append((obs, ref, None))
            elif self.known:
                self.discarded += 1
                self.decisions.append((*ref, None))
            else:
                ripe = self._offer_candidate(ref, obs)
                if ripe is not None:
                    new.append((obs, ref, ripe))
        for obs, ref, candidate in new:  # after the corrections, so new landmarks start from the corrected pose
            if not self.known and self._overlaps_a_landmark(obs):
                self.discarded += 1 if candidate is None else candidate.hits
                self.decisions.append((*ref, None))
                continue
            j = self.filter.add_landmark(obs.z, obs.R)
            record = LandmarkRecord(self._next_key, index, log_id=obs.landmark_id if self.known else None)
            self._next_key += 1
            self.records.append(record)
            if record.log_id is not None:
                self.by_log_id[record.log_id] = j
            if candidate is not None:  # its earlier sightings count for the landmark it became
                self._absorb(record, candidate)
            self._sighted(record, obs, ref)
            self.associations.append((index, record.key, obs))
            seen.add(j)
        for candidate in self.candidates.expire(index):
            self._drop_candidate(candidate)
        return seen

    def _correct_bearings(self, index: int, observations: tuple[LandmarkObservation, ...]) -> set[int]:
        """Bearing-only, known ids: a mapped landmark is corrected by the bearing; an unmapped one
        waits with the pose of its first sighting (an anchor) until a ray at least
        ``bearing_min_parallax_deg`` away meets that one in front of both poses."""
        seen: set[int] = set()
        for i, obs in enumerate(observations):
            if obs.landmark_id is None:
                self.discarded += 1
                continue
            angle, variance = _bearing_of(obs)
            j = self.by_log_id.get(obs.landmark_id)
            if j is not None:
                if not self._bearing_is_linear(j):
                    continue
                corrected = self.filter.update_bearing(j, angle, variance, self._bearing_gate)
                if corrected is None:
                    self.rejected += 1
                    continue
                nu, S = corrected
                self.nis.append(float(nu @ np.linalg.solve(S, nu)))
                self._sighted(self.records[j], obs, (index, i))  # not in self.associations: the graph export writes
                seen.add(j)                            # point observations, and a bearing is not one
                continue
            first = self._first_rays.get(obs.landmark_id)
            if first is None or index - first[2] > self.config.bearing_anchor_max_frames:
                self._anchor(obs.landmark_id, angle, variance, index)
                continue
            a = self._anchored.index(obs.landmark_id)
            anchor, pose = self.filter.anchor_pose(a), self.filter.pose
            if bearing.parallax(anchor, first[0], pose, angle) < np.radians(self.config.bearing_min_parallax_deg) \
                    or bearing.triangulate(anchor, first[0], pose, angle)[5] <= 0:  # too little parallax, or behind
                continue
            j = self.filter.add_landmark_from_anchor(a, first[0], first[1], angle, variance)
            self._anchored.pop(a)
            del self._first_rays[obs.landmark_id]
            record = LandmarkRecord(self._next_key, index, log_id=obs.landmark_id)
            self._next_key += 1
            self.records.append(record)
            self.by_log_id[obs.landmark_id] = j
            self._sighted(record, obs, (index, i))
            seen.add(j)
        return seen

    def _bearing_is_linear(self, j: int) -> bool:
        """Whether a bearing update of landmark ``j`` is safe to linearize: it stands farther than
        three standard deviations of its position relative to the robot (nearer, the bearing turns
        by tens of degrees within the uncertainty, and one such update can throw the filter off)."""
        k = self.filter.row(j)
        P = self.filter.P
        relative = P[k:k + 2, k:k + 2] + P[:2, :2] - P[:2, k:k + 2] - P[k:k + 2, :2]
        distance = np.linalg.norm(self.filter.x[k:k + 2] - self.filter.x[:2])
        return bool(distance > _LINEAR_SIGMAS * np.sqrt(np.linalg.eigvalsh(relative)[-1]))

    def _anchor(self, log_id: int, angle: float, variance: float, index: int) -> None:
        """Keep the current pose as the first ray's origin for ``log_id`` (replacing a stale one)."""
        if log_id in self._first_rays:
            a = self._anchored.index(log_id)
            self.filter.remove_anchor(a)
            self._anchored.pop(a)
        self.filter.add_anchor()
        self._anchored.append(log_id)
        self._first_rays[log_id] = (angle, variance, index)

    def _overlaps_a_landmark(self, obs: LandmarkObservation) -> bool:
        """Whether a landmark with a signature (a radius) would overlap a mapped one: two trunks
        cannot stand inside each other, so such an observation is of the mapped one, seen badly."""
        if not self.config.use_signature or obs.signature is None or self.filter.n_landmarks == 0:
            return False
        mean, _, _ = point_landmark.inverse(self.filter.pose, obs.z)
        distance = np.linalg.norm(self.filter.landmarks() - mean, axis=1)
        radii = np.nan_to_num(self._signatures()[0])
        return bool(np.any(distance < radii + obs.signature))

    def _offer_candidate(self, ref: ObservationRef, obs: LandmarkObservation) -> Candidate | None:
        """An ambiguous observation goes to the candidate buffer, in the world frame."""
        mean, G_x, G_z = point_landmark.inverse(self.filter.pose, obs.z)
        covariance = G_x @ self.filter.pose_covariance @ G_x.T + G_z @ obs.R @ G_z.T
        return self.candidates.offer(ref, mean, covariance)

    def _absorb(self, record: LandmarkRecord, candidate: Candidate) -> None:
        """A ripe candidate's earlier sightings go to the landmark it became (its last is ``_sighted``'s)."""
        self.decisions.extend((*ref, record.key) for ref in candidate.refs[:-1])
        record.sightings += candidate.hits - 1

    def _drop_candidate(self, candidate: Candidate) -> None:
        self.discarded += candidate.hits
        self.decisions.extend((*ref, None) for ref in candidate.refs)

    def _sighted(self, record: LandmarkRecord, obs: LandmarkObservation, ref: ObservationRef) -> None:
        record.sightings += 1
        record.existence = min(record.existence + self.config.existence_hit, self.config.existence_max)
        self.decisions.append((*ref, record.key))
        if self.config.use_signature and obs.signature is not None:
            if record.signature is None:
                record.signature, record.signature_variance = obs.signature, obs.signature_variance
            else:  # the scalar Kalman filter of a directly measured, constant signature
                gain = record.signature_variance / (record.signature_variance + obs.signature_variance + 1e-12)
                record.signature += gain * (obs.signature - record.signature)
                record.signature_variance *= 1.0 - gain

    def _probation(self, seen: set[int]) -> None:
        """Negative information: landmarks expected in view but not seen lose existence; the
        improbable ones are removed."""
        N = self.filter.n_landmarks
        if N == 0:
            return
        means = self.filter.x[self.filter.base:self.filter.base + 2 * N]
        zx, zy = point_landmark.observe_many(self.filter.x[:3], means[0::2], means[1::2])
        in_view = (np.hypot(zx, zy) < self._view_range_m) & (np.abs(np.arctan2(zy, zx)) < self._view_half_angle)
        doomed = []
        for j in np.flatnonzero(in_view):
            if j in seen:
                continue
            record = self.records[j]
            record.existence -= self.config.existence_miss
            if record.existence < self.config.existence_remove and record.sightings < self.config.min_sightings:
                doomed.append(int(j))
        if doomed:
            self.filter.remove_landmarks(doomed)
            gone = set(doomed)
            self.records = [r for j, r in enumerate(self.records) if j not in gone]
            self.removed += len(doomed)

    def landmark_table(self) -> list[dict]:
        """The map: one dict per landmark with its mean, covariance, existence and status."""
        means, covs = self.filter.landmarks(), self.filter.landmark_covariances()
        table = []
        for record, mean, cov in zip(self.records, means, covs):
            table.append({
                "id": record.key, "log_id": record.log_id, "x": float(mean[0]), "y": float(mean[1]),
                "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]), "cov_yy": float(cov[1, 1]),
                "sightings": record.sightings, "existence": float(expit(record.existence)),
                "confirmed": record.sightings >= self.config.min_sightings or self.known,
                "signature": record.signature,
            })
        return table

    def metrics(self) -> dict:
        """Map size, what became of the observations, and the odometry bias when estimated."""
        confirmed = sum(1 for r in self.records if r.sightings >= self.config.min_sightings or self.known)
        out: dict = {"mode": "ekf_slam", "landmarks": len(self.records), "confirmed_landmarks": confirmed,
                     "removed_landmarks": self.removed, "discarded_observations": self.discarded,
                     "rejected_by_gate": self.rejected,
                     "association": "known" if self.known else
                     ("joint_compatibility" if self.config.joint_compatibility else "maximum_likelihood")}
        if self.noise is not None:
            out["noise_scales"] = self.noise.metrics()
        if self.config.odometry_bias:
            (a, b), (sa, sb) = self.filter.calibration, np.sqrt(np.diag(self.filter.calibration_covariance))
            out.update({"odometry_bias_rad_per_m": float(a), "odometry_bias_rad_per_m_sigma": float(sa),
                        "odometry_turn_scale": float(b), "odometry_turn_scale_sigma": float(sb)})
        return out

    def result(self) -> Estimate:
        """The path, the map, and every observation's fate (those still waiting as candidates: none)."""
        pending: list[tuple[int, int, int | None]] = [(*ref, None) for c in self.candidates.items for ref in c.refs]
        return Estimate(list(self.trajectory), self.landmark_table(), list(self.associations), self.decisions + pending,
                        list(self.nis), 1 if self.config.bearing_only else 2, metrics=self.metrics())


def _calibration(config: EkfConfig) -> dict:
    """The filter's calibration states: the odometry's heading bias when it is estimated."""
    if not config.odometry_bias:
        return {}
    return {"calibration": np.zeros(2), "calibration_covariance": np.diag(np.square(config.odometry_bias_sigma))}


def _bearing_of(obs: LandmarkObservation) -> tuple[float, float]:
    """The observation's bearing in the base frame and its variance (R propagated through atan2)."""
    angle, _, covariance = bearing.bearing_range_covariance(obs.z, obs.R)
    return angle, float(covariance[0, 0])
