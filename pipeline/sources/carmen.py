"""CARMEN 2D laser logs (``.clf``/``.log``, optionally ``.gz`` or ``.bz2``) as SensorFrames.

Each ``FLASER`` line becomes a frame with a LaserScan (180 degrees from -90 degrees, the CARMEN
front-laser convention) and the odometry pose the line carries as wheel odometry. Frames are
stamped with the logger timestamp (seconds since the recording started), which the SLAM-corrected
versions of these logs share; lines logged out of time order (the raw Intel log has hundreds) are
put back in order through a small window. Read line by line: a long log never sits in memory.
"""

from __future__ import annotations

import bz2
import gzip
import heapq
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal

import numpy as np

from pipeline.errors import BadLogError
from pipeline.geometry import planar_from_pose, planar_pose
from pipeline.types import LaserScan, SensorFrame, SensorKind, WheelOdometry

log = logging.getLogger(__name__)

CARMEN_SUFFIXES = (".clf", ".log", ".carmen")
_MAX_VALID_RANGE_M = 80.0  # SICK scanners in these logs write 81.83 for "no return"
_KNOWN_BEAM_COUNTS = (180, 181, 360, 361)  # SICK scanners over 180 degrees at 1 or 0.5 degree
_REORDER_LINES = 64  # FLASER lines are held this many deep to put them in time order
_LARGEST_COORDINATE_M = 1e9
_LATEST_STAMP_S = 9.2e9  # int64 nanoseconds end early in 2262


def is_carmen(path: Path) -> bool:
    """Whether ``path`` names a CARMEN log by its suffixes (``x.clf``, ``x.log.gz``, ...)."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] in (".gz", ".bz2"):
        suffixes = suffixes[:-1]
    return bool(suffixes) and suffixes[-1] in CARMEN_SUFFIXES


def _open(path: Path) -> IO[str]:
    suffix = path.suffix.lower()
    if suffix == ".gz":
        return gzip.open(path, "rt")
    if suffix == ".bz2":
        return bz2.open(path, "rt")
    return open(path)


@dataclass
class CarmenStats:
    frames: int = 0
    malformed_lines: list[int] = field(default_factory=list)
    out_of_order_skipped: int = 0
    unusual_beam_counts: list[int] = field(default_factory=list)


class CarmenSource:
    """SensorFrames of a CARMEN log; ``odometry_poses`` lists (stamp_ns, x, y, theta) as read."""

    def __init__(self, path: str | Path, stamp: Literal["ipc", "logger"] = "ipc") -> None:
        self.path = Path(path)
        self._stamp_field = 8 if stamp == "ipc" else 10  # after the ranges: x y theta odom_x odom_y odom_theta ipc host logger
        if not self.path.exists():
            raise BadLogError(f"{self.path}: no such file; check the path")
        if self.path.is_dir():
            raise BadLogError(f"{self.path}: is a directory; give the CARMEN log file")
        self.primary_topic = "FLASER"
        self.kind = SensorKind.SCAN
        self.frame_count: int | None = None  # unknown without reading the whole log
        self.stats = CarmenStats()

    def __iter__(self) -> Iterator[SensorFrame]:
        held: list[tuple[int, int, LaserScan, WheelOdometry]] = []  # a heap: lines arrive slightly out of order
        last_stamp = -1
        try:
            with _open(self.path) as f:
                for number, line in enumerate(f, start=1):
                    if not line.startswith("FLASER"):
                        continue
                    parsed = self._parse(line, number)
                    if parsed is None:
                        continue
                    heapq.heappush(held, (parsed[0].stamp_ns, number, *parsed))
                    if len(held) > _REORDER_LINES:
                        frame, last_stamp = self._emit(heapq.heappop(held), last_stamp)
                        if frame is not None:
                            yield frame
            while held:
                frame, last_stamp = self._emit(heapq.heappop(held), last_stamp)
                if frame is not None:
                    yield frame
        except (OSError, EOFError, UnicodeDecodeError) as exc:
            raise BadLogError(f"{self.path}: cannot be read after {self.stats.frames} scans: {exc}") from exc
        if self.stats.malformed_lines:
            log.warning("%s: skipped %d malformed FLASER lines (first at line %d)", self.path,
                        len(self.stats.malformed_lines), self.stats.malformed_lines[0])

    def _emit(self, item: tuple[int, int, LaserScan, WheelOdometry], last_stamp: int) -> tuple[SensorFrame | None, int]:
        stamp, _, scan, odometry = item
        if stamp <= last_stamp:  # a repeated stamp, or later than the reorder window could mend
            self.stats.out_of_order_skipped += 1
            return None, last_stamp
        frame = SensorFrame(self.stats.frames, stamp, self.primary_topic, SensorKind.SCAN, scan,
                            wheel_odometry=[odometry], T_base_sensor=np.eye(4))
        self.stats.frames += 1
        return frame, stamp

    def _parse(self, line: str, number: int) -> tuple[LaserScan, WheelOdometry] | None:
        fields = line.split()
        try:
            n = int(fields[1])
            ranges = np.array(fields[2 : 2 + n], dtype=np.float32)
            x, y, theta = (float(v) for v in fields[2 + n : 5 + n])
            stamp_s = float(fields[self._stamp_field + n])
        except (IndexError, ValueError):
            self.stats.malformed_lines.append(number)
            return None
        # A pose or stamp no robot has (NaN, Inf, beyond 1e9 m or the year 2261) is a damaged line, as a short one is.
        if not (np.all(np.isfinite([x, y, theta])) and max(abs(x), abs(y)) < _LARGEST_COORDINATE_M
                and 0 <= stamp_s < _LATEST_STAMP_S) or n < 2 or len(ranges) != n:
            self.stats.malformed_lines.append(number)
            return None
        if n not in _KNOWN_BEAM_COUNTS and n not in self.stats.unusual_beam_counts:
            self.stats.unusual_beam_counts.append(n)
            log.warning("%s, line %d: a FLASER of %d beams; CARMEN does not record the field of view, so the beams are "
                        "taken to span 180 degrees from -90 (as the SICK scanners of 180, 181, 360 and 361 beams do)",
                        self.path, number, n)
        stamp_ns = int(round(stamp_s * 1e9))
        increment = np.pi / (n - n % 2)  # 180 or 181 beams: 1 degree; 360 or 361: half a degree
        scan = LaserScan(stamp_ns, "laser", -np.pi / 2, increment, 0.01, _MAX_VALID_RANGE_M, ranges)
        odometry = WheelOdometry(stamp_ns, "odom", "base_link", planar_pose(x, y, theta), np.zeros(3), np.zeros(3),
                                 np.eye(6), np.eye(6))
        return scan, odometry


def read_corrected_poses(path: str | Path, stamp: Literal["ipc", "logger"] = "ipc") -> tuple[np.ndarray, np.ndarray]:
    """Stamps (ns) and planar poses (x, y, theta) of every FLASER line of a (corrected) CARMEN log."""
    stamps, poses = [], []
    for frame in CarmenSource(path, stamp):
        stamps.append(frame.stamp_ns)
        poses.append(planar_from_pose(frame.wheel_odometry[0].T_odom_base))
    return np.array(stamps, dtype=np.int64), np.array(poses)


def corrected_reference(raw: str | Path, corrected: str | Path, stamp: Literal["ipc", "logger"] = "ipc",
                        window_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses for a raw log from its SLAM-corrected version: each corrected scan is matched
    to the raw scan within ``window_s`` of its (logger) stamp whose ranges are the same, so bursts
    of scans logged within a millisecond of each other are told apart; returns the raw scans'
    stamps (``stamp``) and the corrected poses of the scans matched exactly."""
    raw_logger, raw_chosen, raw_ranges = [], [], []
    for logged, chosen in zip(CarmenSource(raw, "logger"), CarmenSource(raw, stamp)):
        raw_logger.append(logged.stamp_ns)
        raw_chosen.append(chosen.stamp_ns)
        raw_ranges.append(_ranges(logged))
    logger = np.array(raw_logger)
    stamps, poses = [], []
    for frame in CarmenSource(corrected, "logger"):
        ranges = _ranges(frame)
        lo, hi = np.searchsorted(logger, [frame.stamp_ns - window_s * 1e9, frame.stamp_ns + window_s * 1e9])
        for i in range(lo, hi):
            if len(raw_ranges[i]) == len(ranges) and np.allclose(raw_ranges[i], ranges, atol=0.006):  # both write centimetres
                stamps.append(raw_chosen[i])
                poses.append(planar_from_pose(frame.wheel_odometry[0].T_odom_base))
                break
    return np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3)


def _ranges(frame: SensorFrame) -> np.ndarray:
    assert isinstance(frame.data, LaserScan)  # every CARMEN frame is a scan
    return frame.data.ranges
