"""The feature stage: the configured extractors over a frame, with the odometry's deskewed points
where the frame is a LiDAR sweep (a trunk seen late in a sweep is otherwise where the robot was
then, not at the frame's stamp)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from features.base import Extractor, build_extractors
from features.config import FeaturesConfig
from features.poles import PoleExtractor
from pipeline.odometry.kiss import KissOdometry
from pipeline.types import LandmarkObservation, PointCloud, SensorFrame


class FeatureStage:
    """Runs every configured extractor that can read the frame's sensor."""

    def __init__(self, config: FeaturesConfig) -> None:
        self.extractors: list[Extractor] = build_extractors(config.extractors, config)

    def observe(self, frame: SensorFrame, odometry: object | None = None) -> dict[str, list[LandmarkObservation]]:
        """Observations per extractor name; ``odometry`` (after its step on this frame) gives deskewed points."""
        frame = self.deskewed(frame, odometry)
        return {e.name: e.extract(frame) for e in self.extractors if frame.kind in e.kinds}

    @staticmethod
    def deskewed(frame: SensorFrame, odometry: object | None) -> SensorFrame:
        """The frame with the odometry's deskewed cloud, already in the base frame (T_base_sensor = I)."""
        if isinstance(odometry, KissOdometry) and isinstance(frame.data, PointCloud):
            points = odometry.deskewed_points_base()
            cloud = PointCloud(frame.data.stamp_ns, "base", points)
            return replace(frame, data=cloud, T_base_sensor=np.eye(4))
        return frame

    def visible(self, name: str, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray) -> np.ndarray | None:
        """Which true landmarks the named extractor could have found in this (deskewed) frame."""
        for extractor in self.extractors:
            if extractor.name == name and isinstance(extractor, PoleExtractor) and isinstance(frame.data, PointCloud):
                T = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
                points = frame.data.points_xyz @ T[:3, :3].T + T[:3, 3]
                return extractor.visible(points, centres, radii)
        return None
