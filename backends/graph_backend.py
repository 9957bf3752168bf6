"""Graph SLAM as a pipeline stage for landmark logs: every pose and landmark in one GTSAM factor
graph, grown and solved incrementally by iSAM2.

Each frame adds its pose (predicted by composing the control with the current estimate of the
previous pose), a BetweenFactorPose2 with the control's covariance, and a BearingRangeFactor2D per
observation (the same model as the EKF and as ``landmark_graph``); iSAM2 then updates the estimate.
At the end batch Levenberg-Marquardt polishes iSAM2's estimate and the marginal covariance of every
pose and landmark comes from the final graph. The
correspondence must be known (the log's ids): with hidden ids, use the EKF backend.
"""

from __future__ import annotations

import time
from functools import cached_property

import gtsam
import numpy as np

from backends.batch import BatchSolution, RecordedIsam2, polish
from backends.bearing import bearing_range_covariance
from backends.config import GraphConfig, with_sensor_defaults
from pipeline.motion_models import compose_motion
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_covariance, planar_from_pose
from pipeline.types import Estimate, EstimatorInput, LandmarkObservation, PoseRecord

_PRIOR_SIGMA = 1e-6
X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L


class GraphSlamBackend:
    """iSAM2 over the frames of a landmark log; the same outputs as the EKF backend."""

    def __init__(self, config: GraphConfig, known_correspondence: bool) -> None:
        if not known_correspondence:
            raise BadConfigError("--backend graph needs the log's landmark ids (backend.association=known); "
                                 "with hidden ids use --backend ekf")
        self.config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)
        self.isam = RecordedIsam2()
        self.graph = gtsam.NonlinearFactorGraph()  # everything added, for the final marginals and cost
        self.stamps: list[int] = []
        self.landmark_ids: list[int] = []
        self.associations: list[tuple[int, int, LandmarkObservation]] = []
        self.decisions: list[tuple[int, int, int | None]] = []
        self.initial = gtsam.Values()  # every variable's first value
        self._last_pose = np.zeros(3)
        self.update_seconds: list[float] = []

    def step(self, frame: EstimatorInput) -> None:
        """Add the frame's pose, its odometry factor and a factor per observation; let iSAM2 update."""
        index, stamp_ns, control = frame.index, frame.stamp_ns, frame.control
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        k = len(self.stamps)
        if k == 0:
            pose = np.zeros(3)
            factors.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, _PRIOR_SIGMA)))
        else:
            u = planar_from_pose(control.T_delta)
            Q = planar_covariance(control.covariance) * self.config.control_covariance_scale
            factors.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*u), gtsam.noiseModel.Gaussian.Covariance(Q)))
            pose = compose_motion(self._last_pose, u)
        values.insert(X(k), gtsam.Pose2(*pose))
        known = set(self.landmark_ids)
        for i, obs in enumerate(frame.observations):
            self.decisions.append((index, i, obs.landmark_id))
            if obs.landmark_id is None:
                continue
            bearing, rng, cov = bearing_range_covariance(obs.z, obs.R * self.config.observation_covariance_scale)
            factors.add(gtsam.BearingRangeFactor2D(X(k), L(obs.landmark_id), gtsam.Rot2(bearing), rng,
                                                   gtsam.noiseModel.Gaussian.Covariance(cov)))
            if obs.landmark_id not in known:
                c, s = np.cos(pose[2]), np.sin(pose[2])
                values.insert(L(obs.landmark_id), gtsam.Point2(pose[0] + c * obs.z[0] - s * obs.z[1],
                                                               pose[1] + s * obs.z[0] + c * obs.z[1]))
                self.landmark_ids.append(obs.landmark_id)
                known.add(obs.landmark_id)
            self.associations.append((index, obs.landmark_id, obs))
        started = time.perf_counter()
        self.isam.update(factors, values)
        latest = self.isam.calculateEstimatePose2(X(k))  # only the newest pose: the full estimate costs O(n)
        self.update_seconds.append(time.perf_counter() - started)
        self.graph.push_back(factors)
        self.initial.insert(values)
        self._last_pose = np.array([latest.x(), latest.y(), latest.theta()])
        self.stamps.append(stamp_ns)
        self.__dict__.pop("_final", None)

    @cached_property
    def _final(self) -> BatchSolution:
        """The graph's batch solution (until the next frame)."""
        return polish(self.isam, self.graph, 50)

    @property
    def trajectory(self) -> list[PoseRecord]:
        """Every pose of the final estimate with its marginal covariance."""
        solution = self._final
        estimate, marginals = solution.estimate, solution.marginals
        records = []
        for k, stamp in enumerate(self.stamps):
            p = estimate.atPose2(X(k))
            records.append(PoseRecord(stamp, np.array([p.x(), p.y(), p.theta()]), marginals.marginalCovariance(X(k))))
        return records

    def landmark_table(self) -> list[dict]:
        solution = self._final
        estimate, marginals = solution.estimate, solution.marginals
        table = []
        for landmark in self.landmark_ids:
            mean = np.asarray(estimate.atPoint2(L(landmark)))
            cov = marginals.marginalCovariance(L(landmark))
            table.append({"id": int(landmark), "log_id": int(landmark), "x": float(mean[0]), "y": float(mean[1]),
                          "cov_xx": float(cov[0, 0]), "cov_xy": float(cov[0, 1]), "cov_yy": float(cov[1, 1]),
                          "sightings": sum(1 for a in self.associations if a[1] == landmark), "existence": 1.0,
                          "confirmed": True, "signature": None})
        return table

    def result(self) -> Estimate:
        """The batch solution's path and map with their marginals."""
        return Estimate(self.trajectory, self.landmark_table(), list(self.associations), list(self.decisions),
                        metrics=self.metrics())

    def metrics(self) -> dict:
        seconds = np.array(self.update_seconds)
        solution = self._final
        return {"mode": "graph", "association": "known", "landmarks": len(self.landmark_ids),
                "confirmed_landmarks": len(self.landmark_ids), "factors": int(self.graph.size()),
                "incremental_cost": solution.incremental_cost, "final_cost": solution.final_cost,
                "batch_seconds": solution.seconds,
                "isam2_ms_per_step_mean": float(1e3 * seconds.mean()) if seconds.size else None,
                "isam2_ms_per_step_max": float(1e3 * seconds.max()) if seconds.size else None}
