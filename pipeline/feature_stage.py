"""The feature stage: the configured extractors over a frame, with the odometry's deskewed points
where the frame is a LiDAR sweep or a 2D scan (a trunk or a corner seen late in a sweep is
otherwise where the robot was then, not at the frame's stamp), and a 3D sweep's points read along
the vertical ``features.vertical`` names."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from features.config import FeaturesConfig
from features.registry import build_extractors
from pipeline.stages import FeatureExtractor, Odometry
from pipeline.types import LandmarkObservation, LaserScan, OdometryStep, PointCloud, SensorFrame, SensorKind


class FeatureStage:
    """Runs every configured extractor that can read the frame's sensor."""

    def __init__(self, config: FeaturesConfig) -> None:
        self.extractors: list[FeatureExtractor] = build_extractors(config.extractors, config)
        self.vertical = config.vertical

    def observe(self, frame: SensorFrame, odometry: Odometry | None = None, landmarks_only: bool = False,
                step: OdometryStep | None = None) -> dict[str, list[LandmarkObservation]]:
        """Observations per extractor name; ``odometry`` (after its step on this frame) gives deskewed
        points, ``step`` (its pose) the odometry frame's vertical; ``landmarks_only`` skips extractors
        whose observations are not point landmarks."""
        deskewed = self.deskewed(frame, odometry, step)
        return {e.name: e.extract(deskewed if e.reads_deskewed else frame) for e in self.extractors
                if frame.kind in e.kinds and (e.point_landmarks or not landmarks_only)}

    def landmarks(self, frame: SensorFrame, odometry: Odometry,
                  step: OdometryStep | None = None) -> tuple[LandmarkObservation, ...]:
        """Every point-landmark observation of the frame, in extractor order: what an estimator maps."""
        return tuple(o for found in self.observe(frame, odometry, True, step).values() for o in found)

    def deskewed(self, frame: SensorFrame, odometry: Odometry | None, step: OdometryStep | None = None) -> SensorFrame:
        """The frame with the odometry's deskewed points, already in the base frame (T_base_sensor =
        I, the sensor's place in it the cloud's viewpoint): a 3D sweep stays a cloud, its points slid
        along the odometry frame's vertical where ``features.vertical`` says so and ``step`` gives it;
        a 2D scan becomes the cloud of its valid beams in beam order, which the line and corner
        extractors read as they read the scan."""
        points = None if odometry is None else odometry.deskewed_points_base()
        if odometry is None or points is None or not isinstance(frame.data, PointCloud | LaserScan):
            return frame
        if self.vertical == "odometry" and step is not None and frame.kind is SensorKind.LIDAR:
            points = along_vertical(points, step.T_odom_base[2, :3])
        return replace(frame, data=PointCloud(frame.data.stamp_ns, "base", points,
                                              viewpoint=np.array(odometry.sensor_origin_base, dtype=float)),
                       T_base_sensor=np.eye(4))

    def visible(self, name: str, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray,
                kinds: np.ndarray) -> np.ndarray | None:
        """Which true landmarks the extractor ``name`` could have found in this (deskewed) frame;
        None where that is not known."""
        for extractor in self.extractors:
            if extractor.name == name:
                return extractor.visible(frame, centres, radii, kinds)
        return None


def along_vertical(points: np.ndarray, up_base: np.ndarray) -> np.ndarray:
    """Points slid along ``up_base`` (a vertical, as a unit vector in the base frame) to the base's
    plane z = 0, their heights kept: a vertical trunk's points then stack on one circle in x and y
    however the base leans, and every sweep's sightings agree in the frame that vertical belongs to."""
    slid = points.copy()
    slid[:, :2] -= points[:, 2:3] * (up_base[:2] / up_base[2])
    return slid
