"""SEIF-SLAM as a pipeline stage (``--backend seif``): the sparse extended information filter over
controls and landmark observations, with the EKF backend's outputs.

Per frame: the motion update, the observations folded in (the log's ids, or maximum likelihood
against the landmarks near the observation, each gated by the covariance of the pose and the
landmark over their Markov blanket, the book's local covariance), sparsification to
``max_active`` landmarks (the book's approximation, or ESEIF's relocalization from two sightings held
back from the update), and the mean recovered for the pose and the active landmarks, with a few
passive ones relaxed. At the end the information form is solved once for its exact mean
(``final_solve``), and the map is written with each landmark's covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from backends import association as assoc
from backends.config import SeifConfig, with_sensor_defaults
from backends.noise_adaptation import NoiseAdaptation
from backends.seif_filter import SparseInformationFilter
from pipeline.geometry import planar_covariance, planar_from_pose, wrap_angle
from pipeline.motion_models import compose_jacobians
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation, PoseRecord


@dataclass
class _Landmark:
    log_id: int | None
    sightings: int = 0


class SeifBackend:
    """Drives a SparseInformationFilter over frames and keeps the map's bookkeeping."""

    def __init__(self, config: SeifConfig, known_correspondence: bool) -> None:
        self.config = config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)
        self.known = known_correspondence
        self.filter = SparseInformationFilter(config.max_active, config.first_estimate_jacobians)
        self.landmarks: list[_Landmark] = []
        self.by_log_id: dict[int, int] = {}
        self.trajectory: list[PoseRecord] = []
        self.decisions: list[tuple[int, int, int | None]] = []
        self.associations: list[tuple[int, int, LandmarkObservation]] = []
        self.deactivated = 0
        self.relocalizations = 0
        self._gate = assoc.chi2_threshold(config.gate_probability, 2)
        self._new = assoc.chi2_threshold(config.new_landmark_probability, 2)
        self._solved = False
        mode = config.adaptive.mode  # auto and bank build a bank of these where the ids are hidden (registry)
        self.noise = None if mode == "none" else NoiseAdaptation(
            config.adaptive, applied=mode in ("apply", "observation"), adapt_control=mode == "apply")
        # As the EKF's (EkfSlamBackend.log_evidence): the sightings' log-likelihood ratio against all of them being new
        # landmarks, here uniform over the disc searched around each sighting.
        self.log_evidence = 0.0
        self._log_new_area = float(np.log(np.pi * config.candidate_radius_m ** 2))
        self._innovations: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = {}  # observation -> nu, S, D^2, ln|S|
        self._ambiguous: set[int] = set()  # this frame's observations with more than one landmark in their gate

    def step(self, frame: EstimatorInput) -> None:
        """Motion, observations, sparsification, mean recovery."""
        self._predict(frame)
        scale = self.config.observation_covariance_scale
        observations = frame.observations
        if self.noise is not None and self.noise.applied:
            observations = tuple(replace(o, R=self.noise.observation_covariance(o.z, o.R)) for o in observations)
        pairing = self._associate(observations, scale)
        held = self._held_back(observations, pairing)
        for i, (obs, j) in enumerate(zip(observations, pairing)):
            if j == assoc.DISCARD:
                self.decisions.append((frame.index, i, None))
                continue
            if j == assoc.NEW:
                j = self.filter.add_landmark(obs.z)
                self.landmarks.append(_Landmark(obs.landmark_id if self.known else None))
                if self.known and obs.landmark_id is not None:
                    self.by_log_id[obs.landmark_id] = j
            if i not in held:
                self.filter.update(j, obs.z, obs.R * scale)
                self._weigh(i, obs, obs.R * scale)
            self.landmarks[j].sightings += 1
            self.decisions.append((frame.index, i, j))
            self.associations.append((frame.index, j, obs))
        if held:
            self.deactivated += self.filter.relocalize([(pairing[i], observations[i].z, observations[i].R * scale)
                                                        for i in held])
            self.relocalizations += 1
        else:
            self.deactivated += self.filter.sparsify()
        self.filter.recover(self.config.relax_per_frame)
        self._solved = False
        if self.noise is not None:
            self.noise.end_frame()
        pose = self.filter.mu_x.copy()
        pose[2] = wrap_angle(pose[2])
        self.trajectory.append(PoseRecord(frame.stamp_ns, pose, self.filter.pose_covariance.copy()))

    def _weigh(self, i: int, obs: LandmarkObservation, R: np.ndarray) -> None:
        """A corrected sighting's innovation (found by the association; none with the ids known) into the evidence
        and the noise scales' window."""
        innovation = self._innovations.get(i)
        if innovation is None:
            return
        nu, S, d2, log_det = innovation
        self.log_evidence += assoc.log_ratio_to_new(d2, log_det, self._log_new_area)
        if self.noise is not None and i not in self._ambiguous:
            self.noise.record(obs.z, nu, S, R)

    def _held_back(self, observations: tuple[LandmarkObservation, ...], pairing: list[int]) -> list[int]:
        """With ``sparsification: relocalization``, when this frame's sightings would take the active landmarks past
        ``max_active``: the two sightings of mapped landmarks farthest apart (the most the pose's heading can be
        found from), held back to relocalize the pose. Otherwise none, and the book's sparsification runs."""
        if self.config.sparsification != "relocalization":
            return []
        first_sighting = {j: i for i, j in reversed(list(enumerate(pairing))) if j >= 0}
        mapped = sorted(first_sighting.values())  # one sighting a landmark: two of one would leave the heading open
        active = set(self.filter.active) | set(first_sighting)
        if len(mapped) < 2 or len(active) + pairing.count(assoc.NEW) <= self.config.max_active:
            return []
        z = np.array([observations[i].z for i in mapped])
        apart = np.linalg.norm(z[:, None] - z[None], axis=-1)
        a, b = np.unravel_index(np.argmax(apart), apart.shape)
        return [mapped[a], mapped[b]]

    def _predict(self, frame: EstimatorInput) -> None:
        if not self.trajectory:  # the first frame is the origin
            return
        u = planar_from_pose(frame.control.T_delta)
        assert self.config.control_covariance_scale is not None
        Q = planar_covariance(frame.control.covariance) * self.config.control_covariance_scale
        if self.noise is not None:
            Q = self.noise.control_covariance(Q)
        G, V = compose_jacobians(self.filter.mu_x, u)
        c, s = np.cos(self.filter.mu_x[2]), np.sin(self.filter.mu_x[2])
        delta = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1], u[2]])  # the heading unwrapped
        self.filter.predict(delta, G, V @ Q @ V.T)

    def _associate(self, observations: tuple[LandmarkObservation, ...], scale: float) -> list[int]:
        self._innovations = {}
        if self.known:
            return [assoc.DISCARD if o.landmark_id is None else self.by_log_id.get(o.landmark_id, assoc.NEW)
                    for o in observations]
        N = self.filter.n_landmarks
        d2 = np.full((len(observations), N), np.inf)
        log_det = np.zeros((len(observations), N))
        scored: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # (observation, landmark) -> nu, S
        pose = self.filter.mu_x
        c, s = np.cos(pose[2]), np.sin(pose[2])
        for i, obs in enumerate(observations):
            if N == 0:
                break
            where = pose[:2] + (c * obs.z[0] - s * obs.z[1], s * obs.z[0] + c * obs.z[1])
            near = np.flatnonzero(np.hypot(*(self.filter.mu - where).T) < self.config.candidate_radius_m)
            for j in near:
                h, H_x, H_m = self.filter.predicted(int(j))
                H = np.hstack((H_x, H_m))
                S = H @ self.filter.local_covariance(int(j)) @ H.T + obs.R * scale
                nu = obs.z - h
                d2[i, j] = float(nu @ np.linalg.solve(S, nu))
                log_det[i, j] = float(np.log(np.linalg.det(S)))
                scored[(i, int(j))] = (nu, S)
        pairing = assoc.maximum_likelihood(d2, log_det, self._gate, self._new)
        # An observation with a second landmark inside its gate says little about the noise: which one it is may be wrong.
        self._ambiguous = set(np.flatnonzero((d2 < self._gate).sum(axis=1) > 1).tolist())
        self._innovations = {i: (*scored[(i, j)], float(d2[i, j]), float(log_det[i, j]))
                             for i, j in enumerate(pairing) if j >= 0}
        return pairing

    def _final(self) -> None:
        if self.config.final_solve and not self._solved and self.filter.n_landmarks:
            self.filter.solve_mean()
            self._solved = True

    def _landmark_covariances(self) -> tuple[np.ndarray, str]:
        N = self.filter.n_landmarks
        if N <= self.config.marginal_covariance_limit:
            covariance = np.linalg.inv(self.filter.sparse_information().toarray())
            rows = 3 + 2 * np.arange(N)
            blocks = np.stack((np.stack((covariance[rows, rows], covariance[rows, rows + 1]), -1),
                               np.stack((covariance[rows + 1, rows], covariance[rows + 1, rows + 1]), -1)), -2)
            return blocks, "marginal"
        return np.linalg.inv(self.filter.omega), "conditional"

    def landmark_table(self) -> list[dict]:
        """The map with each landmark's covariance."""
        self._final()
        covariances, _ = self._landmark_covariances() if self.filter.n_landmarks else (np.zeros((0, 2, 2)), "")
        table = []
        for j, (record, mean, cov) in enumerate(zip(self.landmarks, self.filter.mu, covariances)):
            table.append({"id": j, "log_id": record.log_id, "x": float(mean[0]), "y": float(mean[1]),
                          "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]), "cov_yy": float(cov[1, 1]),
                          "sightings": record.sightings, "existence": 1.0, "confirmed": True, "signature": None})
        return table

    def metrics(self) -> dict:
        N = self.filter.n_landmarks
        return {"mode": "seif", "association": "known" if self.known else "maximum_likelihood", "landmarks": N,
                "confirmed_landmarks": N, "max_active": self.config.max_active, "deactivated": self.deactivated,
                "sparsification": self.config.sparsification, "relocalizations": self.relocalizations,
                "landmark_links": sum(len(links) for links in self.filter.links) // 2,
                "landmark_covariance": "marginal" if N <= self.config.marginal_covariance_limit else "conditional",
                **({} if self.noise is None or self.known else {"noise_scales": self.noise.metrics()})}

    def result(self) -> Estimate:
        return Estimate(list(self.trajectory), self.landmark_table(), list(self.associations), list(self.decisions),
                        metrics=self.metrics())
