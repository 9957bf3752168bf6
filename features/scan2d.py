"""Features of planar range scans: line segments, corners and local minima of range.

- **Lines**: the scan's points in beam order are cut where consecutive points are far apart, then
  split recursively at the point farthest from the chord (split-and-merge without the merge: the
  recursion only splits where a point leaves the line). Each segment gets a total-least-squares
  line in Hessian form (alpha, rho) with the covariance sigma^2 (J^T J)^-1 of its residuals
  x cos(alpha) + y sin(alpha) - rho. A line is not a point landmark: its observation is the line's
  foot point (rho cos alpha, rho sin alpha), for counting and plots; the estimators do not take it.
- **Corners**: two consecutive segments whose ends meet (within ``corner_gap_m``) at an angle of
  at least ``min_corner_angle_deg``: the intersection of their lines, its covariance propagated
  from both lines' through the intersection's Jacobian.
- **Local minima**: narrow objects in front of what is behind them (trunks, poles, legs), as the
  Victoria Park trunk detector finds them: a run of points whose range jumps up on both sides, no
  wider than ``max_diameter_m``; the diameter is the run's angular width times its range, the
  centre half a diameter behind its nearest point, along the run's middle bearing.

Written by hand: no maintained Python library extracts features from 2D scans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from features.base import ExtractorDefaults
from features.poles import base_points
from pipeline.types import LandmarkObservation, LaserScan, PointCloud, SensorFrame, SensorKind


_NO_RETURN_M = 1e6  # the range given to a beam without a return: far behind anything, and finite


class LineConfig(BaseModel):
    """Split-and-merge line extraction."""

    model_config = ConfigDict(extra="forbid")

    max_range_m: float = Field(30.0, gt=0, description="Beams beyond this are ignored")
    break_distance_m: float = Field(0.2, gt=0, description="Consecutive points farther apart than this (plus 2% of range) start "
        "a new run")
    split_distance_m: float = Field(0.04, gt=0, description="A run splits where a point is farther than this (plus 1% of range) "
        "from its chord")
    min_points: int = Field(8, ge=3, description="Fewest points of a segment")
    min_length_m: float = Field(0.5, gt=0, description="Shortest segment kept")


class CornerConfig(BaseModel):
    """Corners from consecutive lines."""

    model_config = ConfigDict(extra="forbid")

    lines: LineConfig = Field(default_factory=LineConfig, description="The lines the corners come from")
    corner_gap_m: float = Field(0.3, gt=0, description="The two segments' facing ends must be this close")
    min_corner_angle_deg: float = Field(45.0, gt=0, lt=90, description="Smallest change of direction that makes a corner")
    position_floor_m: float = Field(
        0.0045, ge=0, description="Standard deviation added per axis (what the line fits do not see: the deskew, the beams "
        "at the corner); calibrated on the simulated corridor")


class MinimaConfig(BaseModel):
    """Local minima of range: narrow objects."""

    model_config = ConfigDict(extra="forbid")

    max_range_m: float = Field(30.0, gt=0, description="Beams beyond this are ignored")
    min_jump_m: float = Field(0.5, gt=0, description="The range must rise by at least this on both sides of the object")
    max_diameter_m: float = Field(1.2, gt=0, description="Widest object kept")
    min_points: int = Field(2, ge=1, description="Fewest beams on the object")
    range_sigma_m: float = Field(0.03, gt=0, description="Standard deviation of a range")
    bearing_sigma_rad: float = Field(0.005, gt=0, description="Standard deviation of the object's bearing")


@dataclass(frozen=True)
class LineSegment:
    """A segment: its line (alpha, rho) with covariance, and its end points, in the base frame."""

    alpha: float
    rho: float
    covariance: np.ndarray  # 2x2 of (alpha, rho)
    start: np.ndarray
    end: np.ndarray
    points: int


def scan_points(frame: SensorFrame, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Valid beams in beam order: points (N, 2) in the base frame and their ranges. A frame whose
    scan the odometry deskewed carries those points as a cloud in the base frame already (their
    distance from the base then stands in for the range, which only scales thresholds)."""
    scan = frame.data
    if isinstance(scan, PointCloud):
        points = scan.points_xyz[:, :2]
        ranges = np.hypot(points[:, 0], points[:, 1])
        keep = ranges <= max_range
        return points[keep], ranges[keep]
    assert isinstance(scan, LaserScan)
    keep = scan.valid & (scan.ranges <= max_range)
    r, a = scan.ranges[keep].astype(np.float64), scan.angles[keep]
    points = np.column_stack((r * np.cos(a), r * np.sin(a)))
    if frame.T_base_sensor is not None:
        points = points @ frame.T_base_sensor[:2, :2].T + frame.T_base_sensor[:2, 3]
    return points, r


def fit_line(points: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Total least squares: alpha, rho (rho >= 0) and the 2x2 covariance of (alpha, rho)."""
    centroid = points.mean(axis=0)
    d = points - centroid
    _, vectors = np.linalg.eigh(d.T @ d)
    normal = vectors[:, 0]
    alpha = float(np.arctan2(normal[1], normal[0]))
    rho = float(centroid @ normal)
    if rho < 0:
        alpha, rho = alpha + np.pi if alpha < 0 else alpha - np.pi, -rho
    c, s = np.cos(alpha), np.sin(alpha)
    residual = points @ np.array([c, s]) - rho
    J = np.column_stack((-points[:, 0] * s + points[:, 1] * c, -np.ones(len(points))))
    sigma2 = max(float(residual @ residual) / max(len(points) - 2, 1), 1e-8)
    return alpha, rho, sigma2 * np.linalg.inv(J.T @ J)


def _split(points: np.ndarray, ranges: np.ndarray, config: LineConfig) -> list[tuple[int, int]]:
    """Index ranges [a, b) of the runs after recursive splitting."""
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1) > config.break_distance_m + 0.02 * ranges[1:]
    cuts = np.concatenate(([0], np.flatnonzero(gaps) + 1, [len(points)]))
    pieces, stack = [], [(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]
    while stack:
        a, b = stack.pop()
        if b - a < config.min_points:
            continue
        p, q = points[a], points[b - 1]
        chord = q - p
        length = float(np.linalg.norm(chord))
        if length < 1e-9:
            continue
        normal = np.array([-chord[1], chord[0]]) / length
        distance = np.abs((points[a:b] - p) @ normal)
        k = int(distance.argmax())
        if distance[k] > config.split_distance_m + 0.01 * ranges[a + k] and 0 < k < b - a - 1:
            stack += [(a, a + k + 1), (a + k, b)]
        else:
            pieces.append((a, b))
    return sorted(pieces)


def extract_lines(points: np.ndarray, ranges: np.ndarray, config: LineConfig) -> list[LineSegment]:
    """Segments of a scan's points (beam order), each with its fitted line."""
    segments = []
    for a, b in _split(points, ranges, config):
        alpha, rho, cov = fit_line(points[a:b])
        normal = np.array([np.cos(alpha), np.sin(alpha)])
        along = np.array([-normal[1], normal[0]])
        start = rho * normal + (points[a] @ along) * along  # the end points projected on the line
        end = rho * normal + (points[b - 1] @ along) * along
        if np.linalg.norm(end - start) >= config.min_length_m:
            segments.append(LineSegment(alpha, rho, cov, start, end, b - a))
    return segments


def intersect(first: LineSegment, second: LineSegment) -> tuple[np.ndarray, np.ndarray]:
    """The point where two lines cross and its covariance (from both lines' (alpha, rho) covariances)."""
    def solve(a1: float, r1: float, a2: float, r2: float) -> np.ndarray:
        return np.linalg.solve(np.array([[np.cos(a1), np.sin(a1)], [np.cos(a2), np.sin(a2)]]), np.array([r1, r2]))

    params = np.array([first.alpha, first.rho, second.alpha, second.rho])
    point = solve(*params)
    J = np.empty((2, 4))
    for i in range(4):  # the intersection's Jacobian by central differences (two 2x2 solves each)
        step = np.zeros(4)
        step[i] = 1e-7
        J[:, i] = (solve(*(params + step)) - solve(*(params - step))) / 2e-7
    C = np.zeros((4, 4))
    C[:2, :2], C[2:, 2:] = first.covariance, second.covariance
    return point, J @ C @ J.T


class LineExtractor(ExtractorDefaults):
    """Line segments; observations are the lines' foot points (not landmarks for the estimators)."""

    name = "lines"
    kinds = (SensorKind.SCAN,)
    point_landmarks = False

    def __init__(self, config: LineConfig) -> None:
        self.config = config

    def segments(self, frame: SensorFrame) -> list[LineSegment]:
        points, ranges = scan_points(frame, self.config.max_range_m)
        return extract_lines(points, ranges, self.config)

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        observations = []
        for seg in self.segments(frame):
            c, s = np.cos(seg.alpha), np.sin(seg.alpha)
            J = np.array([[-seg.rho * s, c], [seg.rho * c, s]])  # d(rho n) / d(alpha, rho)
            R = J @ seg.covariance @ J.T + np.eye(2) * 1e-6
            observations.append(LandmarkObservation(seg.rho * np.array([c, s]), R))
        return observations


class CornerExtractor(ExtractorDefaults):
    """Corners where consecutive segments meet at a large enough angle."""

    name = "corners"
    kinds = (SensorKind.SCAN,)
    point_landmarks = True

    def __init__(self, config: CornerConfig) -> None:
        self.config = config

    def corners(self, segments: list[LineSegment]) -> list[LandmarkObservation]:
        cfg = self.config
        found = []
        for first, second in zip(segments[:-1], segments[1:]):
            if np.linalg.norm(second.start - first.end) > cfg.corner_gap_m:
                continue
            turn = abs((first.alpha - second.alpha + np.pi / 2) % np.pi - np.pi / 2)  # between 0 and 90 degrees
            if turn < np.radians(cfg.min_corner_angle_deg):
                continue
            point, cov = intersect(first, second)
            if np.linalg.norm(point - first.end) > cfg.corner_gap_m or np.linalg.norm(point - second.start) > cfg.corner_gap_m:
                continue  # the lines cross away from where the segments end: not this corner
            found.append(LandmarkObservation(point, cov + np.eye(2) * cfg.position_floor_m ** 2))
        return found

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        points, ranges = scan_points(frame, self.config.lines.max_range_m)
        return self.corners(extract_lines(points, ranges, self.config.lines))

    def visible(self, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray, kinds: np.ndarray) -> np.ndarray | None:
        """Which true corners of a 2D scan it could have found (corners of 3D slices are not scored yet)."""
        if frame.kind is not SensorKind.SCAN:
            return None
        points, _ = scan_points(frame, self.config.lines.max_range_m)
        corner = np.isin(kinds, ["corner"])
        visible = np.zeros(len(centres), dtype=bool)
        visible[corner] = corner_visible(points, centres[corner], self.config)
        return visible


_LEG_WINDOW_M = 2.0  # how far along each leg the scan is looked at
_LEG_MARGIN_M = 0.1  # a leg just a segment long may lose its end points to the neighbouring segment


def corner_visible(points: np.ndarray, corners: np.ndarray, config: CornerConfig) -> np.ndarray:
    """True corners the scan shows as the extractor needs them: a return at the corner (it is not
    occluded) and two straight legs leaving it, each with enough points over at least a segment's
    length, meeting at an angle the extractor accepts. What a scan cannot show is not held against
    the extractor."""
    lines = config.lines
    visible = np.zeros(len(corners), dtype=bool)
    if len(points) == 0:
        return visible
    for k, corner in enumerate(corners):
        offset = points - corner
        distance = np.hypot(offset[:, 0], offset[:, 1])
        if distance.min() > config.corner_gap_m / 2 or np.hypot(*corner) > lines.max_range_m:
            continue
        near = (distance > 0.02) & (distance <= _LEG_WINDOW_M)
        legs = _straight_legs(offset[near], distance[near], lines.split_distance_m + 0.01 * np.hypot(*corner))
        if len(legs) < 2 or any(n < lines.min_points or length < lines.min_length_m + _LEG_MARGIN_M for _, n, length in legs):
            continue
        angle = np.degrees(np.arccos(np.clip(legs[0][0] @ legs[1][0], -1.0, 1.0)))
        visible[k] = config.min_corner_angle_deg <= angle <= 180.0 - config.min_corner_angle_deg
    return visible


def _straight_legs(offset: np.ndarray, distance: np.ndarray, tolerance: float) -> list[tuple[np.ndarray, int, float]]:
    """The two rays from the corner (direction, points, length) that the most points lie along
    (within ``tolerance`` across), each tried along every point's direction; the length is how far
    the points run without a gap longer than a segment's break."""
    legs = []
    remaining = np.ones(len(offset), dtype=bool)
    directions = offset / distance[:, None]
    for _ in range(2):
        candidates = directions[remaining]
        if len(candidates) == 0:
            break
        along = offset @ candidates.T  # (points, candidate rays)
        across = np.abs(offset[:, 0, None] * candidates[None, :, 1] - offset[:, 1, None] * candidates[None, :, 0])
        member = (along > 0) & (across <= tolerance) & remaining[:, None]
        best = int(member.sum(axis=0).argmax())
        on_leg = member[:, best]
        reach = np.sort(along[on_leg, best])
        gaps = np.flatnonzero(np.diff(np.concatenate(([0.0], reach))) > 0.3)
        length = float(reach[gaps[0] - 1]) if len(gaps) and gaps[0] > 0 else (0.0 if len(gaps) else float(reach[-1]))
        legs.append((candidates[best], int((reach <= length + 1e-9).sum()) if length > 0 else 0, length))
        remaining &= ~on_leg
    return legs


class MinimaExtractor(ExtractorDefaults):
    """Narrow objects standing in front of their surroundings, with a diameter as the signature."""

    name = "minima"
    kinds = (SensorKind.SCAN,)
    point_landmarks = True
    reads_deskewed = False  # it reads the beams' ranges, gaps and no-returns included
    def __init__(self, config: MinimaConfig) -> None:
        self.config = config

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        cfg = self.config
        scan = frame.data
        assert isinstance(scan, LaserScan)
        ranges = np.where(scan.valid, scan.ranges, _NO_RETURN_M).astype(np.float64)
        angles = scan.angles
        near = ranges <= cfg.max_range_m
        # Runs of beams on one object: neighbours within a small range step of each other.
        step = np.abs(np.diff(ranges))
        same = np.concatenate(([False], (step < 0.1 + 0.02 * np.minimum(ranges[1:], ranges[:-1])) & near[1:] & near[:-1]))
        starts = np.flatnonzero(~same)
        ends = np.concatenate((starts[1:], [len(ranges)]))
        observations = []
        T = frame.T_base_sensor
        for a, b in zip(starts, ends):
            if not near[a] or b - a < cfg.min_points or a == 0 or b >= len(ranges):
                continue
            r_min = float(ranges[a:b].min())
            if ranges[a - 1] - r_min < cfg.min_jump_m or ranges[b] - r_min < cfg.min_jump_m:
                continue
            width = float(angles[b - 1] - angles[a] + scan.angle_increment)
            diameter = r_min * width
            if diameter > cfg.max_diameter_m:
                continue
            bearing = float(angles[a:b].mean())
            distance = r_min + diameter / 2
            c, s = np.cos(bearing), np.sin(bearing)
            z = distance * np.array([c, s])
            J = np.array([[c, -distance * s], [s, distance * c]])
            R = J @ np.diag([cfg.range_sigma_m ** 2 + (diameter / 4) ** 2, cfg.bearing_sigma_rad ** 2 + (width / 4) ** 2]) @ J.T
            if T is not None:
                z = T[:2, :2] @ z + T[:2, 3]
                R = T[:2, :2] @ R @ T[:2, :2].T
            observations.append(LandmarkObservation(z, R, signature=diameter / 2,
                                                    signature_variance=(r_min * scan.angle_increment) ** 2))
        return observations


class SliceConfig(BaseModel):
    """A horizontal slice of a 3D cloud, read as a 2D scan by the corner and minimum extractors."""

    model_config = ConfigDict(extra="forbid")

    height_m: float = Field(1.0, description="Height of the slice above the base frame's origin")
    thickness_m: float = Field(0.2, gt=0, description="Points within half this of the height are in the slice")
    bin_deg: float = Field(0.25, gt=0, description="Azimuth bin of the virtual scan (the nearest point per bin)")
    corners: CornerConfig = Field(default_factory=CornerConfig, description="Corners of the slice")
    minima: MinimaConfig = Field(default_factory=MinimaConfig, description="Local minima of the slice")


def slice_scan(points: np.ndarray, config: SliceConfig, stamp_ns: int) -> LaserScan:
    """The nearest point per azimuth bin of a horizontal band of ``points`` (base frame), as a LaserScan."""
    band = points[np.abs(points[:, 2] - config.height_m) <= config.thickness_m / 2]
    bins = int(round(360.0 / config.bin_deg))
    increment = 2 * np.pi / bins
    ranges = np.full(bins, np.inf)
    if len(band):
        index = np.floor((np.arctan2(band[:, 1], band[:, 0]) + np.pi) / increment).astype(np.int64) % bins
        np.minimum.at(ranges, index, np.hypot(band[:, 0], band[:, 1]))
    return LaserScan(stamp_ns, "base", -np.pi + increment / 2, increment, 0.0, 1e3, ranges)


class SliceExtractor(ExtractorDefaults):
    """Corners and local minima of a horizontal slice of a 3D cloud (the 2D extractors, reused)."""

    name = "slice"
    kinds = (SensorKind.LIDAR,)
    point_landmarks = True

    def __init__(self, config: SliceConfig) -> None:
        self.config = config
        self.corners = CornerExtractor(config.corners)
        self.minima = MinimaExtractor(config.minima)

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        scan = slice_scan(base_points(frame), self.config, frame.stamp_ns)
        planar = SensorFrame(frame.index, frame.stamp_ns, frame.topic, SensorKind.SCAN, scan)
        return self.corners.extract(planar) + self.minima.extract(planar)
