"""EKF localization on a known landmark map (Probabilistic Robotics, table 7.2).

The state is the pose alone; the map is given (a run's ``landmarks.json``) and stays fixed, its
landmarks' own covariance added to each innovation's: S = H_x P H_x^T + H_m Sigma_m H_m^T + R, and
K = P H_x^T S^-1 with the Joseph-form update. Correspondence is the log's ids when the map and the
observations carry them, else maximum likelihood inside the chi-square gate.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from backends import association as assoc
from backends import point_landmark
from backends.config import EkfConfig, with_sensor_defaults
from pipeline.motion_models import compose_jacobians, compose_motion
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_covariance, planar_from_pose, wrap_angle
from pipeline.types import Estimate, EstimatorInput, PoseRecord, LandmarkObservation


def read_landmark_map(path: Path) -> list[dict]:
    """The landmarks of a run's ``landmarks.json`` (errors name the file and what is wrong)."""
    try:
        table = json.loads(Path(path).read_text())["landmarks"]
        for lm in table:
            float(lm["x"]), float(lm["y"]), float(lm["cov_xx"]), float(lm["cov_xy"]), float(lm["cov_yy"])
    except FileNotFoundError as exc:
        raise BadConfigError(f"backend.map: {path} not found; give a run's landmarks.json") from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise BadConfigError(f"backend.map: {path} is not a slamkit landmarks.json ({exc})") from exc
    if not table:
        raise BadConfigError(f"backend.map: {path} has no landmarks")
    return table


class EkfLocalizationBackend:
    """A pose filter against a fixed map; the same outputs as EKF-SLAM (trajectory, NIS)."""

    def __init__(self, config: EkfConfig, table: list[dict], known_correspondence: bool) -> None:
        self.config = with_sensor_defaults(config, spinning_lidar=False, pole_range_m=0.0)
        self.table = table
        self.map = np.array([[lm["x"], lm["y"]] for lm in table])
        self.map_covariances = np.array([[[lm["cov_xx"], lm["cov_xy"]], [lm["cov_xy"], lm["cov_yy"]]] for lm in table])
        self.by_log_id = {lm["log_id"]: j for j, lm in enumerate(table) if lm.get("log_id") is not None}
        self.known = known_correspondence and bool(self.by_log_id)
        self.x, self.P = np.zeros(3), np.zeros((3, 3))
        self.trajectory: list[PoseRecord] = []
        self.decisions: list[tuple[int, int, int | None]] = []
        self.nis: list[float] = []
        self.associations: list[tuple[int, int, LandmarkObservation]] = []
        self.rejected = 0
        self._gate = assoc.chi2_threshold(config.gate_probability, 2)

    def step(self, frame: EstimatorInput) -> None:
        """Predict with the control, then correct by each observation that pairs with a mapped landmark."""
        u = planar_from_pose(frame.control.T_delta)
        Q = planar_covariance(frame.control.covariance) * self.config.control_covariance_scale
        G, V = compose_jacobians(self.x, u)
        self.x = compose_motion(self.x, u)
        self.P = G @ self.P @ G.T + V @ Q @ V.T
        for i, obs in enumerate(frame.observations):
            R = obs.R * self.config.observation_covariance_scale
            j = self._pair(obs, R)
            if j is None:
                self.rejected += 1
                self.decisions.append((frame.index, i, None))
                continue
            nu, S = self._update(j, obs.z, R)
            self.nis.append(float(nu @ np.linalg.solve(S, nu)))
            self.associations.append((frame.index, int(self.table[j]["id"]), obs))
            self.decisions.append((frame.index, i, int(self.table[j]["id"])))
        self.P = 0.5 * (self.P + self.P.T)
        self.trajectory.append(PoseRecord(frame.stamp_ns, self.x.copy(), self.P.copy()))

    def _innovation(self, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, H_x, H_m = point_landmark.predict(self.x, self.map[j])
        S = H_x @ self.P @ H_x.T + H_m @ self.map_covariances[j] @ H_m.T + R
        return z - h, 0.5 * (S + S.T), H_x

    def _pair(self, obs: LandmarkObservation, R: np.ndarray) -> int | None:
        """The landmark by id, or the most likely one inside the gate; None when nothing fits."""
        if self.known:
            return self.by_log_id.get(obs.landmark_id)
        best: int | None = None
        best_cost = np.inf
        for j in np.flatnonzero(np.linalg.norm(self.map - compose_motion(self.x, np.array([*obs.z, 0.0]))[:2], axis=1)
                                < 5.0 + 3.0 * np.sqrt(np.trace(self.P[:2, :2]))):
            nu, S, _ = self._innovation(int(j), obs.z, R)
            d2 = float(nu @ np.linalg.solve(S, nu))
            cost = d2 + float(np.log(np.linalg.det(S)))
            if d2 < self._gate and cost < best_cost:
                best, best_cost = int(j), cost
        return best

    def _update(self, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nu, S, H_x = self._innovation(j, z, R)
        K = self.P @ H_x.T @ np.linalg.inv(S)
        self.x = self.x + K @ nu
        self.x[2] = wrap_angle(self.x[2])
        A = np.eye(3) - K @ H_x
        # Joseph form; the map's covariance is part of the measurement noise here
        self.P = A @ self.P @ A.T + K @ (S - H_x @ self.P @ H_x.T) @ K.T
        return nu, S

    def result(self) -> Estimate:
        """The path on the fixed map; the map itself comes back unchanged."""
        metrics = {"mode": "localization", "map_landmarks": len(self.table), "rejected_observations": self.rejected,
                   "association": "known" if self.known else "maximum_likelihood", "corrections": len(self.nis),
                   "landmarks": len(self.table), "confirmed_landmarks": len(self.table)}
        return Estimate(list(self.trajectory), self.table, list(self.associations), list(self.decisions), list(self.nis),
                        metrics=metrics)
