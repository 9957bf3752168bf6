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
from backends.config import BackendConfig
from backends.ekf_backend import PoseRecord, _consistency
from backends.motion_models import compose_jacobians, compose_motion, wrap_angle
from pipeline.errors import BadConfigError
from pipeline.geometry import planar_covariance, planar_from_pose
from pipeline.types import LandmarkObservation, OdometryStep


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
    """A pose filter against a fixed map; the same outputs as EKF-SLAM (trajectory, NEES/NIS)."""

    def __init__(self, config: BackendConfig, table: list[dict], known_correspondence: bool) -> None:
        self.config = config
        self.table = table
        self.map = np.array([[lm["x"], lm["y"]] for lm in table])
        self.map_covariances = np.array([[[lm["cov_xx"], lm["cov_xy"]], [lm["cov_xy"], lm["cov_yy"]]] for lm in table])
        self.by_log_id = {lm["log_id"]: j for j, lm in enumerate(table) if lm.get("log_id") is not None}
        self.known = known_correspondence and bool(self.by_log_id)
        self.x, self.P = np.zeros(3), np.zeros((3, 3))
        self.trajectory: list[PoseRecord] = []
        self.nees: list[float] = []
        self.nis: list[float] = []
        self.associations: list[tuple[int, int, LandmarkObservation]] = []
        self.rejected = 0
        self._gate = assoc.chi2_threshold(config.gate_probability, 2)

    def process(self, index: int, stamp_ns: int, control: OdometryStep, observations: tuple[LandmarkObservation, ...],
                scanned: bool = True, truth: np.ndarray | None = None) -> None:
        u = planar_from_pose(control.T_delta)
        Q = planar_covariance(control.covariance) * self.config.control_covariance_scale
        G, V = compose_jacobians(self.x, u)
        self.x = compose_motion(self.x, u)
        self.P = G @ self.P @ G.T + V @ Q @ V.T
        for obs in observations:
            R = obs.R * self.config.observation_covariance_scale
            j = self._pair(obs, R)
            if j is None:
                self.rejected += 1
                continue
            nu, S = self._update(j, obs.z, R)
            self.nis.append(float(nu @ np.linalg.solve(S, nu)))
            self.associations.append((index, int(self.table[j]["id"]), obs))
        self.P = 0.5 * (self.P + self.P.T)
        self.trajectory.append(PoseRecord(stamp_ns, self.x.copy(), self.P.copy()))
        if truth is not None:
            error = truth - self.x
            error[2] = wrap_angle(error[2])
            self.nees.append(float(error @ np.linalg.solve(self.P, error)) if np.linalg.det(self.P) > 0 else np.nan)

    def _innovation(self, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, H_x, H_m = point_landmark.predict(self.x, self.map[j])
        S = H_x @ self.P @ H_x.T + H_m @ self.map_covariances[j] @ H_m.T + R
        return z - h, 0.5 * (S + S.T), H_x

    def _pair(self, obs: LandmarkObservation, R: np.ndarray) -> int | None:
        """The landmark by id, or the most likely one inside the gate; None when nothing fits."""
        if self.known:
            j = self.by_log_id.get(obs.landmark_id)
            return j
        best, best_cost = None, np.inf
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

    def landmark_table(self) -> list[dict]:
        return self.table

    def metrics(self) -> dict:
        out: dict = {"mode": "localization", "map_landmarks": len(self.table), "rejected_observations": self.rejected,
                     "association": "known" if self.known else "maximum_likelihood", "corrections": len(self.nis),
                     "landmarks": len(self.table), "confirmed_landmarks": len(self.table)}
        out.update(_consistency("nees", self.nees, 3))
        out.update(_consistency("nis", self.nis, 2))
        return out
