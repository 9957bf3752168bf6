"""The part of a log a run takes (``run --start --duration --max-frames --every``), for every source.

Frames are chosen by their stamps relative to the log's first frame. A frame thinned out by
``every`` hands its IMU and wheel samples to the next frame kept, so the odometry still integrates
every sample; a landmark log's frames carry controls that cannot be merged that way, so it is
not thinned (an error says so). Kept frames are numbered 0, 1, ... again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator

from pipeline.errors import BadConfigError
from pipeline.sources.config import SourceConfig
from pipeline.types import ImuSample, LandmarkFrame, SensorFrame, SensorKind, WheelOdometry

Frame = SensorFrame | LandmarkFrame


def takes_everything(config: SourceConfig) -> bool:
    """Whether the run takes the whole log (no window set)."""
    return config.start_s == 0 and config.duration_s is None and config.max_frames is None and config.every == 1


def check_window(config: SourceConfig, kind: SensorKind) -> None:
    """A window the log can be cut to, checked before a run folder exists."""
    if kind is SensorKind.LANDMARKS and config.every != 1:
        raise BadConfigError("--every (source.every) thins sensor frames; a landmark log's frames carry controls "
                             "between consecutive poses: run it without --every")


def window(frames: Iterable[Frame], config: SourceConfig) -> Iterator[Frame]:
    """The frames of ``config``'s window, renumbered."""
    if takes_everything(config):
        yield from frames
        return
    first: int | None = None
    start_ns = int(config.start_s * 1e9)
    end_ns = None if config.duration_s is None else start_ns + int(config.duration_s * 1e9)
    kept, seen = 0, 0
    held_imu: list[ImuSample] = []
    held_wheels: list[WheelOdometry] = []
    for frame in frames:
        first = frame.stamp_ns if first is None else first
        since = frame.stamp_ns - first
        if since < start_ns:
            continue
        if (end_ns is not None and since >= end_ns) or (config.max_frames is not None and kept >= config.max_frames):
            return
        seen += 1
        if isinstance(frame, SensorFrame):
            if (seen - 1) % config.every:
                held_imu += frame.imu
                held_wheels += frame.wheel_odometry
                continue
            if held_imu or held_wheels:
                frame = dataclasses.replace(frame, imu=held_imu + frame.imu,
                                            wheel_odometry=held_wheels + frame.wheel_odometry)
                held_imu, held_wheels = [], []
        yield dataclasses.replace(frame, index=kept)
        kept += 1
