"""The feature stage: the configured extractors over a frame, with the odometry's deskewed points
where the frame is a LiDAR sweep or a 2D scan (a trunk or a corner seen late in a sweep is
otherwise where the robot was then, not at the frame's stamp)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from features.base import Extractor, build_extractors
from features.config import FeaturesConfig
from features.poles import PoleExtractor
from features.scan2d import CornerExtractor, scan_points
from pipeline.odometry.kiss import KissOdometry
from pipeline.odometry.laser import LaserOdometry
from pipeline.types import LandmarkObservation, LaserScan, PointCloud, SensorFrame, SensorKind


class FeatureStage:
    """Runs every configured extractor that can read the frame's sensor."""

    def __init__(self, config: FeaturesConfig) -> None:
        self.extractors: list[Extractor] = build_extractors(config.extractors, config)

    def observe(self, frame: SensorFrame, odometry: object | None = None,
                landmarks_only: bool = False) -> dict[str, list[LandmarkObservation]]:
        """Observations per extractor name; ``odometry`` (after its step on this frame) gives deskewed
        points; ``landmarks_only`` skips extractors whose observations are not point landmarks."""
        deskewed = self.deskewed(frame, odometry)
        return {e.name: e.extract(deskewed if getattr(e, "reads_deskewed", True) else frame) for e in self.extractors
                if frame.kind in e.kinds and (e.point_landmarks or not landmarks_only)}

    @staticmethod
    def deskewed(frame: SensorFrame, odometry: object | None) -> SensorFrame:
        """The frame with the odometry's deskewed points, already in the base frame (T_base_sensor =
        I): a 3D sweep stays a cloud; a 2D scan becomes the cloud of its valid beams in beam order,
        which the line and corner extractors read as they read the scan."""
        if isinstance(odometry, KissOdometry) and isinstance(frame.data, PointCloud):
            points = odometry.deskewed_points_base()
            return replace(frame, data=PointCloud(frame.data.stamp_ns, "base", points), T_base_sensor=np.eye(4))
        if (isinstance(odometry, LaserOdometry) and isinstance(frame.data, LaserScan)
                and odometry.last_points_base is not None):
            cloud = PointCloud(frame.data.stamp_ns, "base", odometry.last_points_base)
            return replace(frame, data=cloud, T_base_sensor=np.eye(4))
        return frame

    def visible(self, name: str, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray,
                kinds: list[str]) -> np.ndarray | None:
        """Which true landmarks (of the kinds the extractor finds) it could have found in this
        (deskewed) frame; None where that is not known (lines are no landmarks; corners of 3D
        slices are not scored yet)."""
        for extractor in self.extractors:
            if extractor.name != name:
                continue
            if isinstance(extractor, PoleExtractor) and isinstance(frame.data, PointCloud):
                T = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
                points = frame.data.points_xyz @ T[:3, :3].T + T[:3, 3]
                return extractor.visible(points, centres, radii) & np.isin(kinds, ["pole", "trunk"])
            if isinstance(extractor, CornerExtractor) and frame.kind is SensorKind.SCAN:
                points, _ = scan_points(frame, extractor.config.lines.max_range_m)
                corner = np.isin(kinds, ["corner"])
                visible = np.zeros(len(centres), dtype=bool)
                visible[corner] = extractor.visible(points, centres[corner])
                return visible
        return None
