"""ORB and SIFT keypoints with depth as landmark observations (the ``orb`` and ``sift`` rows of the
extractor table); the keypoints themselves are ``pipeline.vision.keypoints``'."""

from __future__ import annotations

from typing import Literal

import numpy as np

from features.base import ExtractorDefaults
from pipeline.types import LandmarkObservation, SensorFrame, SensorKind
from pipeline.vision.config import VisualConfig
from pipeline.vision.keypoints import T_BASE_OPTICAL, Keypoints, frame_keypoints


class ImageFeatureExtractor(ExtractorDefaults):
    """ORB or SIFT keypoints of camera frames with depth (RGB-D or stereo); observations are the points on the ground
    plane of the base frame, each with its 2x2 covariance and its descriptor."""

    kinds = (SensorKind.CAMERA,)
    point_landmarks = False  # appearance landmarks: associated by descriptor, not yet by the EKF

    def __init__(self, name: Literal["orb", "sift"], config: VisualConfig) -> None:
        self.name = name
        self.config = config

    def keypoints(self, frame: SensorFrame) -> Keypoints:
        """The frame's keypoints lifted by its depth image (RGB-D) or by its right image (stereo)."""
        return frame_keypoints(frame, self.name, self.config)

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        found = self.keypoints(frame)
        T = frame.T_base_sensor if frame.T_base_sensor is not None else T_BASE_OPTICAL
        keep = np.flatnonzero(found.has_depth)
        points = found.points[keep] @ T[:3, :3].T + T[:3, 3]
        covariances = T[:3, :3] @ found.covariances[keep] @ T[:3, :3].T
        return [LandmarkObservation(z=p[:2], R=c[:2, :2], descriptor=found.descriptors[i])
                for p, c, i in zip(points, covariances, keep)]


class OrbExtractor(ImageFeatureExtractor):
    """ORB keypoints (the ``orb`` row of the extractor table)."""

    def __init__(self, config: VisualConfig) -> None:
        super().__init__("orb", config)


class SiftExtractor(ImageFeatureExtractor):
    """SIFT keypoints (the ``sift`` row of the extractor table)."""

    def __init__(self, config: VisualConfig) -> None:
        super().__init__("sift", config)
