"""EKF-SLAM in submaps (``--backend ekf --set backend.submaps.enabled=true``): local maps of bounded
size, joined into one map by a graph of submap frames.

Each submap is a fresh ``EkfSlamBackend`` that starts where the last one ended, in its own frame,
with zero covariance: every update costs what a map of ``max_landmarks`` costs, whatever the whole
map holds. When it holds ``max_landmarks``, its path is ``max_distance_m`` long, or the pose has
grown too uncertain in it (a local map linearized there would be biased), it is closed: its
confirmed landmarks are identified with the global map's (by the log's ids; with ids hidden, by
``backends.submap_matching``: against the previous submap by exact Mahalanobis gating, against
older ones by a rigid constellation) and it becomes one factor of the joined graph
(``backends.submap_join``). A loop moves the submap's frame onto the old map by the rigid motion
of its pairs (so the next search starts from a corrected frame); the graph is solved after a loop
once ``join_every`` submaps, and a ``join_growth`` share of those already joined, have closed since
it was last solved (so the joins' total cost stays a few times the last one's), and at the end.
The map written is the joined graph's; each submap's path is solved again against it
(``backends.submap_paths``), each pose's covariance its submap frame's marginal composed with the
local filter's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from backends import association as assoc
from backends.config import EkfConfig
from backends.ekf_backend import EkfSlamBackend, LandmarkRecord
from backends.submap_join import B, L, ClosedSubmap, JoinedMap, join
from backends.submap_matching import match_older, match_previous, rigid_motion
from backends.submap_paths import recover_path
from backends.tree_marginals import marginal_covariances
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_from_pose, wrap_angle
from pipeline.motion_models import compose_jacobians, compose_motion
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation, PoseRecord

_SIGMAS = 3.0  # the loop search's radius in standard deviations of the frame's drift


@dataclass
class GlobalLandmark:
    """One landmark of the joined map and what its submaps said of it."""

    log_id: int | None
    sightings: int
    covariance: np.ndarray  # its covariance in the last submap that held it, turned to the world's axes
    last_submap: int
    signature: float | None = None
    existence: float = 0.0


class SubmapEkfBackend:
    """Local EKFs of bounded size in sequence, and their joined map."""

    def __init__(self, config: EkfConfig, known_correspondence: bool) -> None:
        if config.bearing_only or config.odometry_bias:
            raise BadConfigError("backend.submaps.enabled=true runs point landmarks without calibration states: turn off "
                                 "backend.bearing_only and backend.odometry_bias, or the submaps")
        self.config, self.settings, self.known = config, config.submaps, known_correspondence
        self.current = EkfSlamBackend(config, known_correspondence)
        self.submaps: list[ClosedSubmap] = []
        self.bases: list[np.ndarray] = [np.zeros(3)]  # each submap frame's global estimate; the last: the open one's
        self.base_covariance = np.zeros((3, 3))  # the open frame's drift since the map was last joined
        self.points: list[np.ndarray] = []  # each global landmark's position estimate, by id
        self.landmarks: list[GlobalLandmark] = []
        self.by_log_id: dict[int, int] = {}
        # per frame: its submap, index, stamp, local pose and covariance, and the step (x, y, theta) with its covariance
        self.frames: list[tuple[int, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.decisions: list[tuple[int, int, int | None]] = []
        self.associations: list = []
        self.nis: list[float] = []
        self.loops = 0
        self.joins = 0
        self._joined_at = 0  # the submaps closed when the map was last joined
        self._loops_since_join = 0
        self._frames_in_current = 0
        self._path_in_current = 0.0
        self._gate = assoc.chi2_threshold(self.settings.match_probability, 2)
        self._drift_gate = assoc.chi2_threshold(self.settings.match_probability, 3)
        self._rng = np.random.default_rng(self.settings.seed)

    def step(self, frame: EstimatorInput) -> None:
        """One frame in the open submap; closes it when it is full."""
        u = planar_from_pose(frame.control.T_delta)
        Q = self.current.control_covariance(u, frame.control)
        self.current.step(frame)
        record = self.current.trajectory[-1]
        self.frames.append((len(self.submaps), frame.index, record.stamp_ns, record.pose, record.covariance, u, Q))
        self._frames_in_current += 1
        self._path_in_current += float(np.linalg.norm(u[:2]))
        if self._full():
            self._close()

    def _full(self) -> bool:
        """Whether the open submap is closed now: at its landmark count, its path's length, or once the
        pose is so uncertain in it that linearizing there would bias its map."""
        settings, P, held = self.settings, self.current.filter.pose_covariance, self.current.filter.n_landmarks
        if held >= settings.max_landmarks or (settings.max_distance_m and self._path_in_current >= settings.max_distance_m):
            return True
        # Not before a few frames: a log whose every step is that uncertain would make a submap of each frame.
        return self._frames_in_current >= settings.min_frames and bool(
            np.sqrt(P[2, 2]) >= np.radians(settings.max_heading_sigma_deg)
            or np.sqrt(np.linalg.eigvalsh(P[:2, :2])[-1]) >= settings.max_position_sigma_m)

    def _close(self) -> None:
        """The open submap into the joined map's records; a new one starts at its end."""
        local = self.current
        kept = [j for j, r in enumerate(local.records) if self.known or r.sightings >= local.config.min_sightings]
        rows = np.concatenate(([0, 1, 2], (local.filter.row(0) + 2 * np.array(kept, dtype=int)[:, None]
                                           + np.arange(2)).ravel()))
        submap = ClosedSubmap(len(self.submaps), local.filter.x[rows].copy(), local.filter.P[np.ix_(rows, rows)].copy())
        records = [local.records[j] for j in kept]
        if self._identify(submap, records):
            self.loops += 1
            self._loops_since_join += 1
            self.base_covariance = np.zeros((3, 3))  # the frame was just aligned to the old map
        self.submaps.append(submap)
        self._take_bookkeeping(local, records, submap.landmarks)
        base = self.bases[-1]
        G, V = compose_jacobians(base, submap.end)
        self.bases.append(compose_motion(base, submap.end))
        self.base_covariance = G @ self.base_covariance @ G.T + V @ submap.covariance[:3, :3] @ V.T
        since = len(self.submaps) - self._joined_at
        if self._loops_since_join and since >= max(self.settings.join_every, self.settings.join_growth * self._joined_at):
            self._solve()
        noise = local.noise
        self.current = EkfSlamBackend(self.config, self.known)
        self.current.noise = noise  # one estimate of the log's noise over every submap, not one a submap
        self._frames_in_current, self._path_in_current = 0, 0.0

    def _identify(self, submap: ClosedSubmap, records: list[LandmarkRecord]) -> bool:
        """Give each of the submap's landmarks its global id (a new one where it matches none);
        True when some are landmarks of submaps before the previous one (a loop), whose pairs then
        move the submap's frame onto the old map (the joined graph does the rest, later)."""
        base = self.bases[-1]
        points, joint = _to_world(base, submap.local_points(), submap.covariance[3:, 3:])
        M = len(points)
        covariances = np.einsum("iaib->iab", joint.reshape(M, 2, M, 2))
        ids: list[int | None] = [None] * len(records)
        if self.known:
            for i, record in enumerate(records):
                assert record.log_id is not None
                ids[i] = self.by_log_id.get(record.log_id)
        else:
            if self.submaps:
                for i, g in match_previous(submap, self.submaps[-1], self._gate):
                    ids[i] = g
            open_rows = [i for i, g in enumerate(ids) if g is None]
            if open_rows:
                rows = (2 * np.array(open_rows)[:, None] + np.arange(2)).ravel()
                for row, g in self._match_older(points[open_rows], joint[np.ix_(rows, rows)], set(ids) - {None}):
                    ids[open_rows[row]] = g
        older = [(i, g) for i, g in enumerate(ids) if g is not None and self.landmarks[g].last_submap < submap.index - 1]
        if len(older) >= 2:  # a loop: the frame moved onto the old map by the pairs' rigid motion
            rows, gs = np.array(older).T
            R, t = rigid_motion(points[rows], np.asarray(self.points)[gs])
            base = np.append(R @ base[:2] + t, wrap_angle(base[2] + np.arctan2(R[1, 0], R[0, 0])))
            self.bases[-1] = base
            points, joint = _to_world(base, submap.local_points(), submap.covariance[3:, 3:])
            covariances = np.einsum("iaib->iab", joint.reshape(M, 2, M, 2))
        for i, (record, found) in enumerate(zip(records, ids)):
            g = len(self.landmarks) if found is None else found
            if found is None:
                self.points.append(points[i])
                self.landmarks.append(GlobalLandmark(record.log_id, 0, covariances[i], submap.index))
                if record.log_id is not None:
                    self.by_log_id[record.log_id] = g
            entry = self.landmarks[g]
            entry.sightings += record.sightings
            entry.covariance, entry.last_submap = covariances[i], submap.index
            entry.existence = max(entry.existence, record.existence)
            if record.signature is not None:
                entry.signature = record.signature
            ids[i] = g
        submap.landmarks = [int(g) for g in ids if g is not None]
        return len(older) >= 2

    def _match_older(self, points: np.ndarray, joint_covariance: np.ndarray, taken: set) -> list[tuple[int, int]]:
        """Pairs of landmarks (rows of ``points``, world-axis ``joint_covariance``) with older global
        landmarks, by one rigid motion."""
        recent = self.submaps[-1].landmarks if self.submaps else []
        candidates = np.array(sorted(set(range(len(self.landmarks))) - set(recent) - taken), dtype=int)
        if len(candidates) == 0:
            return []
        # The drift's reach at each landmark: the frame's position sigma plus its heading sigma times the distance.
        sigma_xy = np.sqrt(np.linalg.eigvalsh(self.base_covariance[:2, :2])[-1])
        distance = np.linalg.norm(points - self.bases[-1][:2], axis=1)
        radius = np.clip(_SIGMAS * (sigma_xy + np.sqrt(self.base_covariance[2, 2]) * distance), *self.settings.loop_search_m)
        landmarks = np.asarray(self.points)
        landmark_covariances = np.array([entry.covariance for entry in self.landmarks])
        return match_older(points, joint_covariance, radius, landmarks, landmark_covariances, candidates,
                           (self.bases[-1], self.base_covariance),
                           (self._gate, self._drift_gate, self.settings.loop_joint_probability),
                           self.settings.loop_min_matches, self._rng)

    def _take_bookkeeping(self, local: EkfSlamBackend, records: list[LandmarkRecord], ids: list[int]) -> None:
        """The closed submap's decisions, associations and NIS, its landmark keys turned to global ids
        (an unconfirmed landmark's observations, and candidates still waiting: None)."""
        key_to_id = {record.key: g for record, g in zip(records, ids)}
        pending = [(*ref, None) for candidate in local.candidates.items for ref in candidate.refs]
        self.decisions.extend((frame, i, None if key is None else key_to_id.get(key))
                              for frame, i, key in local.decisions + pending)
        self.associations.extend((frame, key_to_id[key], obs) for frame, key, obs in local.associations
                                 if key in key_to_id)
        self.nis.extend(local.nis)

    def _solve(self) -> JoinedMap:
        """Join the closed submaps; the estimates of every frame and landmark move to the solution."""
        joined = join(self.submaps, np.array(self.bases), np.array(self.points).reshape(-1, 2))
        self.joins += 1
        self._joined_at, self._loops_since_join = len(self.submaps), 0
        self.bases = list(joined.bases)
        self.points = list(joined.landmarks)
        return joined

    def _finish(self) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Close the open submap and solve once: the bases and landmarks, and their marginal covariances."""
        if self._frames_in_current:
            self._close()
        joined = self._solve()
        dimensions = {B(k): 3 for k in range(len(self.bases))} | {L(g): 2 for g in range(len(self.landmarks))}
        marginals = marginal_covariances(joined.graph, joined.values, dimensions)
        bases, points = np.array(self.bases), np.array(self.points).reshape(-1, 2)
        return (bases, points, [marginals[B(k)] for k in range(len(self.bases))],
                [marginals[L(g)] for g in range(len(self.landmarks))])

    def _paths(self, bases: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Every frame's world pose, each submap's path solved again against the joined map."""
        sightings: dict[int, list[tuple[int, LandmarkObservation]]] = {}
        for index, g, obs in self.associations:
            sightings.setdefault(index, []).append((g, obs))
        poses = np.empty((len(self.frames), 3))
        start = 0
        while start < len(self.frames):
            k = self.frames[start][0]
            end = start
            while end < len(self.frames) and self.frames[end][0] == k:
                end += 1
            frames = self.frames[start:end]
            poses[start:end] = recover_path(bases[k], [(u, Q) for *_, u, Q in frames],
                                            [sightings.get(index, []) for _, index, *_ in frames], points,
                                            np.array([compose_motion(bases[k], pose) for _, _, _, pose, *_ in frames]))
            start = end
        return poses

    def result(self) -> Estimate:
        """The joined path and map, every observation's fate by global landmark id."""
        bases, points, base_covariances, point_covariances = self._finish()
        poses = self._paths(bases, points) if self.settings.recover_paths else None
        trajectory = []
        for n, (k, _, stamp, pose, covariance, _, _) in enumerate(self.frames):
            G, V = compose_jacobians(bases[k], pose)
            trajectory.append(PoseRecord(stamp, compose_motion(bases[k], pose) if poses is None else poses[n],
                                         G @ base_covariances[k] @ G.T + V @ covariance @ V.T))
        confirmed = self.config.min_sightings
        table = [{"id": g, "log_id": entry.log_id, "x": float(point[0]), "y": float(point[1]),
                  "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]), "cov_yy": float(cov[1, 1]),
                  "sightings": entry.sightings, "existence": float(expit(entry.existence)),
                  "confirmed": self.known or entry.sightings >= confirmed, "signature": entry.signature}
                 for g, (entry, point, cov) in enumerate(zip(self.landmarks, points, point_covariances))]
        metrics = {"mode": "ekf_submaps", "paths_recovered": self.settings.recover_paths, "landmarks": len(table),
                   "confirmed_landmarks": sum(bool(r["confirmed"]) for r in table),
                   "submaps": len(self.submaps), "loop_closures": self.loops, "joins": self.joins,
                   "association": "known" if self.known else "maximum_likelihood",
                   "max_landmarks_per_submap": self.settings.max_landmarks}
        if self.current.noise is not None:
            metrics["noise_scales"] = self.current.noise.metrics()
        return Estimate(trajectory, table, list(self.associations), list(self.decisions), list(self.nis), 2,
                        metrics=metrics)


def _to_world(base: np.ndarray, points: np.ndarray, joint_covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 2) of the frame at ``base`` and their joint covariance (2M, 2M), in the world's
    axes (the frame's own uncertainty left out)."""
    c, s = np.cos(base[2]), np.sin(base[2])
    R = np.array([[c, -s], [s, c]])
    turn = np.kron(np.eye(len(points)), R)
    return points @ R.T + base[:2], turn @ joint_covariance @ turn.T
