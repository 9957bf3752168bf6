"""Graph SLAM for LiDAR logs: a Pose3 factor graph of the odometry steps and the loop closures,
grown and solved by iSAM2, polished by batch Levenberg-Marquardt at the end.

Every frame is a pose; every ``keyframe_distance_m`` of travel the frame also becomes a place the
loop detector remembers and searches from. Loop factors carry a robust kernel (Cauchy by default),
so a closure that slips through verification is down-weighted instead of bending the map.
"""

from __future__ import annotations

import time
from functools import cached_property

import gtsam
import numpy as np

from backends.ekf_backend import PoseRecord
from backends.loop_closure import LoopClosure, LoopClosureConfig, LoopDetector
from pipeline.geometry import planar_from_pose
from pipeline.types import OdometryStep

X = gtsam.symbol_shorthand.X
_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])  # x, y, z, roll, pitch, yaw -> GTSAM's Pose3 tangent (rotation first)
_PRIOR_SIGMA = 1e-6


def _noise(covariance: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian model for a 6x6 covariance in slamkit's order."""
    c = covariance[np.ix_(_TO_GTSAM, _TO_GTSAM)]
    c = 0.5 * (c + c.T) + np.eye(6) * 1e-9
    return gtsam.noiseModel.Gaussian.Covariance(c)


class LidarGraphBackend:
    """iSAM2 over the sweeps of a LiDAR log with loop closures; the outputs of the other backends."""

    def __init__(self, loop: LoopClosureConfig, control_covariance_scale: float = 1.0) -> None:
        self.loop_config = loop
        self.control_scale = control_covariance_scale
        self.detector = LoopDetector(loop)
        self.isam = gtsam.ISAM2()
        self.graph = gtsam.NonlinearFactorGraph()
        self.stamps: list[int] = []
        self.closures: list[LoopClosure] = []
        self.update_seconds: list[float] = []
        self.detect_seconds = 0.0
        self.batch_seconds = 0.0
        self.incremental_cost = float("nan")
        self.associations: list = []  # no landmarks: the run folder's observation list stays empty
        self.nees: list[float] = []
        self.nis: list[float] = []
        self._last = gtsam.Pose3()
        self._keyframe_odometry: np.ndarray | None = None
        self._odometry = np.eye(4)
        self._travelled = 0.0

    def process_sweep(self, stamp_ns: int, step: OdometryStep, points_base: np.ndarray | None) -> None:
        """Add one frame's pose and odometry factor; make it a keyframe and search for closures
        when it has travelled far enough."""
        k = len(self.stamps)
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            factors.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, _PRIOR_SIGMA)))
            values.insert(X(0), gtsam.Pose3())
        else:
            delta = gtsam.Pose3(step.T_delta)
            factors.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), delta, _noise(step.covariance * self.control_scale)))
            values.insert(X(k), self._last.compose(delta))
        if k > 0:
            self._travelled += float(np.linalg.norm(step.T_delta[:3, 3]))
        self._odometry = step.T_odom_base
        self.stamps.append(stamp_ns)
        self._update(factors, values, k)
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
        found = self.detector.detect(np.array([T[:2, 3] for T in poses]), poses)
        self.detect_seconds += time.perf_counter() - started
        if found:
            best = max(found, key=lambda c: c.fitness)  # one closure per keyframe: the best-matching
            self.add_closure(best)

    def add_closure(self, closure: LoopClosure) -> None:
        """Add a loop factor (robust) between two frames already in the graph."""
        cfg = self.loop_config
        model = _noise(closure.covariance)
        if cfg.kernel != "none":
            kernel = (gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.kernel_width) if cfg.kernel == "cauchy"
                      else gtsam.noiseModel.mEstimator.Huber.Create(cfg.kernel_width))
            model = gtsam.noiseModel.Robust.Create(kernel, model)
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.BetweenFactorPose3(X(closure.old), X(closure.new), gtsam.Pose3(closure.T_old_new), model))
        self.closures.append(closure)
        self._update(factors, gtsam.Values(), len(self.stamps) - 1, extra_iterations=2)

    def _update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, newest: int,
                extra_iterations: int = 0) -> None:
        started = time.perf_counter()
        self.isam.update(factors, values)
        for _ in range(extra_iterations):  # a loop moves many poses: let iSAM2 relinearize them
            self.isam.update()
        self._last = self.isam.calculateEstimatePose3(X(newest))
        self.update_seconds.append(time.perf_counter() - started)
        self.graph.push_back(factors)
        self.__dict__.pop("_final", None)

    @cached_property
    def _final(self) -> tuple[gtsam.Values, gtsam.Marginals | None, float]:
        """iSAM2's estimate polished by batch Levenberg-Marquardt, with the marginals at it."""
        estimate = self.isam.calculateEstimate()
        self.incremental_cost = float(self.graph.error(estimate))
        started = time.perf_counter()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        estimate = gtsam.LevenbergMarquardtOptimizer(self.graph, estimate, params).optimize()
        self.batch_seconds = time.perf_counter() - started
        return estimate, gtsam.Marginals(self.graph, estimate), float(self.graph.error(estimate))

    @property
    def trajectory(self) -> list[PoseRecord]:
        """Every pose of the final estimate; the covariance is the planar part of its marginal, in
        the world frame (x, y, yaw)."""
        estimate, marginals, _ = self._final
        records = []
        for k, stamp in enumerate(self.stamps):
            T = estimate.atPose3(X(k)).matrix()
            body = marginals.marginalCovariance(X(k))  # rotation then translation, in the body frame
            planar = body[np.ix_([3, 4, 2], [3, 4, 2])]
            R = np.eye(3)
            R[:2, :2] = T[:2, :2]
            records.append(PoseRecord(stamp, planar_from_pose(T), R @ planar @ R.T, T))
        return records

    def landmark_table(self) -> list[dict]:
        return []

    def metrics(self) -> dict:
        seconds = np.array(self.update_seconds)
        _, _, cost = self._final
        by_source = {s: sum(1 for c in self.closures if c.source == s) for s in ("descriptor", "proximity")}
        return {"mode": "graph", "poses": len(self.stamps), "keyframes": len(self.detector.frames),
                "loop_closures": len(self.closures), "loop_closures_by_source": by_source,
                "loop_candidates_tested": self.detector.candidates_tested,
                "loop_candidates_rejected": self.detector.rejected,
                "loop_candidates_inconsistent": self.detector.inconsistent,
                "loop_closure_frames": [[c.old, c.new] for c in self.closures],
                "factors": int(self.graph.size()), "incremental_cost": self.incremental_cost, "final_cost": cost,
                "batch_seconds": self.batch_seconds, "loop_detection_seconds": self.detect_seconds,
                "isam2_ms_per_step_mean": float(1e3 * seconds.mean()) if seconds.size else None,
                "isam2_ms_per_step_max": float(1e3 * seconds.max()) if seconds.size else None}
