"""The second step of each LiDAR registration: check the sweep's per-point time, and undistort the
sweep to its last point by the predicted motion (point by point by the gyroscope where it measured
the rotation), within the range limits."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.preprocess import get_preprocessor

from pipeline.types import PointCloud

log = logging.getLogger(__name__)
NO_TIMES, BAD_TIMES = "no per-point time", "per-point time of implausible span"
_EMPTY_TIMES = np.zeros(0)
_SPAN_OF_PERIOD = (0.1, 1.5)  # a sweep's time span outside these shares of the frame period is mis-scaled


@dataclass
class TimeReport:
    """How each frame's per-point time was used (counts of frames)."""

    deskewed: int = 0
    imu_deskewed: int = 0  # of those, rotated point by point by the integrated gyroscope
    continuous: int = 0  # of those, by the begin and end poses the continuous-time registration fitted
    skipped: dict[str, int] = field(default_factory=dict)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def deskew_by_rotations(points: np.ndarray, times: np.ndarray, rotations_base: np.ndarray, translation: np.ndarray,
                        R_base_sensor: np.ndarray) -> np.ndarray:
    """Points moved to the sweep's last instant, as KISS-ICP deskews, but with the rotation measured
    by the gyroscope at each point's time (``rotations_base``: the base's rotation from the sweep's
    start to each of evenly spaced bin edges, the last at the end) instead of a constant rate; the
    translation over the sweep is spread evenly."""
    R_sensor = R_base_sensor.T @ rotations_base @ R_base_sensor
    relative = np.einsum("ji,njk->nik", R_sensor[-1], R_sensor)  # pose at each bin within the end pose
    span = max(float(times.max()), 1e-9)
    fraction = np.clip(times / span, 0.0, 1.0)
    bins = np.rint(fraction * (len(rotations_base) - 1)).astype(np.int64)
    return np.einsum("nij,nj->ni", relative[bins], points) + (fraction - 1.0)[:, None] * translation


class Deskewer:
    """KISS-ICP's preprocessing (range limits, deskew at constant velocity) and the gyroscope's deskew."""

    def __init__(self, kiss: KISSConfig) -> None:
        self._kiss = kiss.model_copy(deep=True)
        self._build_preprocessors()
        self.times = TimeReport()

    def _build_preprocessors(self) -> None:
        """KISS-ICP's preprocessors (C++ objects without state, rebuilt after a checkpoint)."""
        deskewing = self._kiss.model_copy(deep=True)
        deskewing.data.deskew = True
        self._preprocessor = get_preprocessor(deskewing)
        deskewing.data.deskew = False  # KISS-ICP divides by the time span: constant times need the plain one
        self._range_filter = get_preprocessor(deskewing)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_preprocessor", "_range_filter")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._build_preprocessors()

    def sweep_times(self, cloud: PointCloud, period_ns: int | None, index: int) -> tuple[np.ndarray | None, int, int]:
        """Usable per-point times (or None, with the reason counted), the sweep's start and end ns."""
        if cloud.times is None:
            self.times.skip(NO_TIMES)
            return None, cloud.stamp_ns, cloud.stamp_ns
        span_s = float(cloud.times.max())
        start = cloud.start_ns if cloud.start_ns is not None else cloud.stamp_ns
        low, high = _SPAN_OF_PERIOD
        if period_ns is not None and not low * period_ns / 1e9 <= span_s <= high * period_ns / 1e9:
            if self.times.skipped.get(BAD_TIMES, 0) == 0:
                log.warning("frame %d: per-point time spans %.4f s but frames come every %.4f s; mis-scaled times "
                            "are not used for deskewing", index, span_s, period_ns / 1e9)
            self.times.skip(BAD_TIMES)
            return None, cloud.stamp_ns, cloud.stamp_ns
        return cloud.times, start, start + int(round(span_s * 1e9))

    def undistort(self, cloud: PointCloud, times: np.ndarray, sweep_motion: np.ndarray, rotations: np.ndarray | None,
                  T_base_sensor: np.ndarray) -> np.ndarray:
        """The sweep deskewed to its last point and range-limited: rotated point by point by the
        gyroscope's ``rotations`` when they are given, else by KISS-ICP at constant velocity."""
        if rotations is not None:
            self.times.imu_deskewed += 1
            deskewed = deskew_by_rotations(cloud.points_xyz, times, rotations, sweep_motion[:3, 3], T_base_sensor[:3, :3])
            return self.range_filtered(deskewed)
        return self._preprocessor.preprocess(cloud.points_xyz, times, sweep_motion)

    def range_filtered(self, points: np.ndarray) -> np.ndarray:
        """``points`` within the range limits. No times are passed: the filter does not deskew, and
        pybind copies a time array element by element (2.4 ms of 3 per 64 x 1024 sweep)."""
        return self._range_filter.preprocess(points, _EMPTY_TIMES, np.eye(4))
