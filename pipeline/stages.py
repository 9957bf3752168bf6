"""The interfaces of the four stages a run wires together: source, odometry, features, estimator.

Each is a ``typing.Protocol``: an implementation needs the members, not a base class. The runner
builds every stage from its table (``pipeline.registry``) and talks to it only through these.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol

import numpy as np

from pipeline.types import (Estimate, EstimatorInput, LandmarkFrame, LandmarkObservation, OdometryStep, SensorFrame,
                            SensorKind, VisualKeyframe)


class Source(Protocol):
    """A log read as frames in time order: SensorFrames, or LandmarkFrames for a landmark log."""

    @property
    def primary_topic(self) -> str: ...

    @property
    def kind(self) -> SensorKind: ...

    @property
    def frame_count(self) -> int | None:
        """None when unknown without reading the whole log."""
        ...

    def __iter__(self) -> Iterator[SensorFrame] | Iterator[LandmarkFrame]: ...


class Odometry(Protocol):
    """The motion between frames: ``step(frame)`` gives the pose, the control and its covariance."""

    last_points_base: np.ndarray | None  # the last frame's points (deskewed, thinned) in its base frame, for the maps
    sensor_origin_base: np.ndarray  # where the sensor sits in the base frame (the rays of the occupancy grid)
    last_keyframe: VisualKeyframe | None  # the last frame, when a visual odometry made it a keyframe

    def step(self, frame: SensorFrame | LandmarkFrame) -> OdometryStep: ...

    def deskewed_points_base(self) -> np.ndarray | None:
        """The last frame's points at full resolution, deskewed, in its base frame (None: it has none)."""
        ...

    def metrics(self) -> dict:
        """Its own figures (deskewed frames, lost and recovered frames, ...)."""
        ...


class FeatureExtractor(Protocol):
    """A SensorFrame in, landmark observations in the base frame out."""

    name: str
    kinds: tuple[SensorKind, ...]  # the frames it can read
    point_landmarks: bool  # its observations are fixed points an estimator can map (lines' are not)
    reads_deskewed: bool  # it reads the odometry's deskewed points rather than the raw frame

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]: ...

    def visible(self, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray, kinds: np.ndarray) -> np.ndarray | None:
        """Which true landmarks it could have found in the (deskewed) frame; None where that is not known."""
        ...


class Estimator(Protocol):
    """The map and the path from controls and observations, one frame at a time; it never sees truth."""

    def step(self, frame: EstimatorInput) -> None: ...

    def result(self) -> Estimate: ...
