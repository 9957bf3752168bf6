"""The odometry stage of a landmark log (Victoria Park): its controls composed into the
odometry-only trajectory; there is no scan to match."""

from __future__ import annotations

import numpy as np

from pipeline.types import LandmarkFrame, OdometryStep


class ControlIntegrator:
    """Dead reckoning by the log's own controls."""

    def __init__(self, config: object = None) -> None:
        self.T = np.eye(4)
        self.last_points_base: np.ndarray | None = None  # a landmark log has no points
        self.sensor_origin_base = np.zeros(3)
        self.last_keyframe = None  # keyframes with visual observations are a camera's

    def step(self, frame: LandmarkFrame) -> OdometryStep:
        self.T = self.T @ frame.control.T_delta
        return OdometryStep(frame.index, frame.stamp_ns, self.T, frame.control.T_delta, frame.control.covariance,
                            guess="log_control")

    def deskewed_points_base(self) -> None:
        """A landmark log has no points."""
        return None

    def metrics(self) -> dict:
        """Dead reckoning reports no figures of its own."""
        return {}
