"""Graph SLAM for LiDAR logs: a Pose3 factor graph of the odometry steps, the landmarks (poles and
trunks) and the loop closures, grown and solved by iSAM2, polished by batch Levenberg-Marquardt at
the end.

Every frame is a pose; every ``keyframe_distance_m`` of travel the frame also becomes a place the
loop detector remembers and searches from. Each pole observation becomes a 3D bearing-range factor
to a Point3 landmark, associated by nearest neighbour under the pose's current estimate (with its
radius as a signature); seeing again a landmark last seen long ago makes the keyframe that first
saw it a loop candidate. Loop factors carry a robust kernel (Cauchy by default) and landmark factors
Huber's, so a wrong closure or association is down-weighted instead of bending the map.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from backends.batch import X, Pose3Graph, pose_noise
from backends.config import GraphConfig
from backends.loop_closure import LoopClosure, LoopDetector
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation

L = gtsam.symbol_shorthand.L


def bearing_range_3d(point: np.ndarray, covariance: np.ndarray) -> tuple[gtsam.Unit3, float, np.ndarray]:
    """Bearing (a Unit3), range and their 3x3 covariance (the bearing's 2D tangent, then the range)
    for a point in the body frame with its 3x3 covariance."""
    r = float(np.linalg.norm(point))
    direction = point / r
    bearing = gtsam.Unit3(direction)
    basis = np.asarray(bearing.basis())  # 3x2: the tangent directions GTSAM perturbs the bearing along
    J = np.vstack((basis.T @ (np.eye(3) - np.outer(direction, direction)) / r, direction))
    return bearing, r, J @ covariance @ J.T


@dataclass
class _Landmark:
    """A mapped pole: where the estimate puts it, its radius, and when it was seen."""

    position: np.ndarray
    radius: float | None
    first_frame: int
    last_stamp_ns: int
    sightings: int = 1
    waiting: list = field(default_factory=list)  # factors held back until the landmark is confirmed
    key: int | None = None  # its variable's index in the graph, once confirmed


class LidarGraphBackend(Pose3Graph):
    """iSAM2 over the sweeps of a LiDAR log with loop closures; the outputs of the other backends."""

    def __init__(self, config: GraphConfig) -> None:
        super().__init__()
        loop = config.loop
        self.loop_config = loop
        self.control_scale = 1.0 if config.control_covariance_scale is None else config.control_covariance_scale
        self.detector = LoopDetector(loop)
        self.closures: list[LoopClosure] = []
        self.detect_seconds = 0.0
        self.observation_scale = config.observation_covariance_scale
        self.landmarks: list[_Landmark] = []  # confirmed ones and candidates on probation
        self._confirmed = 0
        self.associations: list[tuple[int, int, LandmarkObservation]] = []  # (frame, landmark, observation)
        self._keyframe_odometry: np.ndarray | None = None
        self._odometry = np.eye(4)
        self._travelled = 0.0

    def step(self, frame: EstimatorInput) -> None:
        """Add one frame's pose, odometry factor and landmark factors; make it a keyframe and search
        for closures when it has travelled far enough."""
        stamp_ns, step, points_base, observations = frame.stamp_ns, frame.control, frame.points_base, frame.observations
        k = len(self.stamps)
        factors, values = self._next_pose(step, self.control_scale)
        if k > 0:
            self._travelled += float(np.linalg.norm(step.T_delta[:3, 3]))
        pose = values.atPose3(X(k))
        revisited, seen = self._add_observations(k, stamp_ns, pose.matrix(), observations, factors, values)
        self._odometry = step.T_odom_base
        self._update(factors, values, k)
        self._refresh_landmarks(seen)
        if not self.loop_config.enabled or points_base is None or len(points_base) < 100:
            return
        moved = (self._keyframe_odometry is None or np.linalg.norm(self._odometry[:3, 3] - self._keyframe_odometry[:3, 3])
                 >= self.loop_config.keyframe_distance_m)
        if not moved:
            return
        self._keyframe_odometry = self._odometry.copy()
        started = time.perf_counter()
        self.detector.add(k, stamp_ns, points_base, self._travelled)
        estimate = self.isam.calculateEstimate()
        poses = [estimate.atPose3(X(f)).matrix() for f in self.detector.frames]
        hints = {int(np.searchsorted(self.detector.frames, self.landmarks[j].first_frame)) for j, _ in revisited}
        found = self.detector.detect(np.array([T[:2, 3] for T in poses]), poses,
                                     hints={h for h in hints if h < len(self.detector.frames) - 1})
        self.detect_seconds += time.perf_counter() - started
        if found:
            best = max(found, key=lambda c: c.fitness)  # one closure per keyframe: the best-matching
            self.add_closure(best)
            self._refresh_landmarks(range(len(self.landmarks)))

    def _add_observations(self, k: int, stamp_ns: int, T_world_base: np.ndarray,
                          observations: tuple[LandmarkObservation, ...], factors: gtsam.NonlinearFactorGraph,
                          values: gtsam.Values) -> tuple[list[tuple[int, int]], list[int]]:
        """Bearing-range factors for the frame's pole observations, each associated with the nearest
        mapped pole of a like radius within the gate or made a new one; returns the (landmark,
        frame) pairs of landmarks seen again after ``min_separation_s``, and every landmark seen."""
        cfg = self.loop_config
        revisited = []
        mapped = np.array([lm.position[:2] for lm in self.landmarks]).reshape(-1, 2)
        taken: set[int] = set()
        for obs in observations:
            body = np.array([obs.z[0], obs.z[1], 0.0])
            world = T_world_base[:3, :3] @ body + T_world_base[:3, 3]
            j = -1
            if len(mapped):
                gaps = np.linalg.norm(mapped - world[:2], axis=1)
                for candidate in np.argsort(gaps)[:3]:
                    lm = self.landmarks[candidate]
                    similar = (lm.radius is None or obs.signature is None
                               or abs(lm.radius - obs.signature) <= cfg.landmark_radius_tolerance_m
                               + cfg.landmark_radius_sigmas * np.sqrt(obs.signature_variance))
                    gate = cfg.landmark_gate_m + 3.0 * np.sqrt(np.linalg.eigvalsh(obs.R)[-1])  # far poles are vaguer
                    if gaps[candidate] <= gate and similar and candidate not in taken:
                        j = int(candidate)
                        break
            if j < 0 and len(mapped) and gaps.min() <= cfg.landmark_gate_m / 2:
                continue  # a second detection of a pole seen already in this frame, or too near one to be another
            if j < 0:
                j = len(self.landmarks)
                self.landmarks.append(_Landmark(world, obs.signature, k, stamp_ns))
                mapped = np.vstack((mapped, world[:2]))  # a second detection of it in this frame must find it
            else:
                lm = self.landmarks[j]
                if lm.key is not None and stamp_ns - lm.last_stamp_ns >= cfg.min_separation_s * 1e9:
                    revisited.append((j, k))
                lm.last_stamp_ns, lm.sightings = stamp_ns, lm.sightings + 1
                if obs.signature is not None and lm.radius is not None:
                    lm.radius += (obs.signature - lm.radius) / lm.sightings  # the mean of its sightings
            taken.add(j)
            lm = self.landmarks[j]
            covariance = np.zeros((3, 3))
            covariance[:2, :2] = obs.R * self.observation_scale
            covariance[2, 2] = cfg.landmark_height_sigma_m ** 2  # a trunk's foot: the height is barely known
            bearing, distance, noise = bearing_range_3d(body, covariance)
            model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.landmark_huber_width),
                                                   gtsam.noiseModel.Gaussian.Covariance(noise))
            lm.waiting.append((k, bearing, distance, model, obs))
            if lm.key is None and lm.sightings >= cfg.landmark_min_sightings:
                # Probation over: the landmark joins the graph with every sighting it had.
                lm.key = self._confirmed
                self._confirmed += 1
                values.insert(L(lm.key), gtsam.Point3(lm.position))
            if lm.key is not None:
                for frame, b, d, m, o in lm.waiting:
                    factors.add(gtsam.BearingRangeFactor3D(X(frame), L(lm.key), b, d, m))
                    self.associations.append((frame, lm.key, o))
                lm.waiting.clear()
        return revisited, sorted(taken)

    def _refresh_landmarks(self, indices) -> None:
        """The estimate's positions of these landmarks, for the next association."""
        for j in set(indices):
            lm = self.landmarks[j]
            if lm.key is not None:
                lm.position = np.asarray(self.isam.calculateEstimatePoint3(L(lm.key)))

    def add_closure(self, closure: LoopClosure) -> None:
        """Add a loop factor (robust) between two frames already in the graph."""
        cfg = self.loop_config
        model = pose_noise(closure.covariance)
        if cfg.kernel != "none":
            kernel = (gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.kernel_width) if cfg.kernel == "cauchy"
                      else gtsam.noiseModel.mEstimator.Huber.Create(cfg.kernel_width))
            model = gtsam.noiseModel.Robust.Create(kernel, model)
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.BetweenFactorPose3(X(closure.old), X(closure.new), gtsam.Pose3(closure.T_old_new), model))
        self.closures.append(closure)
        self._update(factors, gtsam.Values(), len(self.stamps) - 1, extra_iterations=2)

    def landmark_table(self) -> list[dict]:
        """Every confirmed pole with its marginal covariance (x, y) and sightings."""
        solution = self._final
        estimate, marginals = solution.estimate, solution.marginals
        table = []
        for lm in self.landmarks:
            if lm.key is None:
                continue
            mean = np.asarray(estimate.atPoint3(L(lm.key)))
            cov = marginals.marginalCovariance(L(lm.key))
            table.append({"id": lm.key, "log_id": None, "x": float(mean[0]), "y": float(mean[1]),
                          "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]), "cov_yy": float(cov[1, 1]),
                          "sightings": lm.sightings, "existence": 1.0, "confirmed": True, "signature": lm.radius})
        return table

    def result(self) -> Estimate:
        """The batch solution's path and poles with their marginals, and the loop closures."""
        closures = [(c.old, c.new, c.T_old_new, c.covariance) for c in self.closures]
        return Estimate(self.trajectory, self.landmark_table(), list(self.associations), loop_closures=closures,
                        metrics=self.metrics())

    def metrics(self) -> dict:
        solution = self._final
        by_source = {s: sum(1 for c in self.closures if c.source == s) for s in ("descriptor", "proximity", "landmark")}
        return {"mode": "graph", "poses": len(self.stamps), "keyframes": len(self.detector.frames),
                "landmarks": self._confirmed, "landmark_candidates": len(self.landmarks) - self._confirmed,
                "landmark_observations": len(self.associations),
                "loop_closures": len(self.closures), "loop_closures_by_source": by_source,
                "loop_candidates_tested": self.detector.candidates_tested,
                "loop_candidates_rejected": self.detector.rejected,
                "loop_candidates_inconsistent": self.detector.inconsistent,
                "loop_closure_frames": [[c.old, c.new] for c in self.closures],
                "factors": int(self.graph.size()), "incremental_cost": solution.incremental_cost,
                "final_cost": solution.final_cost,
                "batch_seconds": solution.seconds, "loop_detection_seconds": self.detect_seconds,
                **self.isam2_seconds()}
