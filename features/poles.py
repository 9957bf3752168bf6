"""Poles and tree trunks in 3D point clouds: vertical clusters fitted with circles.

Steps (all vectorized over the points of a frame): the ground height per 2 m cell (the lowest
point below 1 m, else the base plane), a band of heights above it where trunks stand below the
crowns, clusters of that band on a 0.1 m grid (cells up to one empty cell apart), then per cluster a test of shape
(tall enough, narrow enough, enough points) and a least-squares circle fit to its points seen from
above, by their ranges along the rays from the sensor. The circle's centre is the landmark (its
covariance from the fit's Jacobian, plus a small floor for what a fit does not see), the radius is
the signature. Written by hand: Open3D and PCL-style libraries segment planes and clusters but have
no trunk detector; the circle fit is a few lines of Gauss-Newton.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from features.base import ExtractorDefaults
from pipeline.geometry import transform_points
from pipeline.types import LandmarkObservation, PointCloud, SensorFrame, SensorKind


class PoleConfig(BaseModel):
    """Pole and trunk detection in 3D clouds."""

    model_config = ConfigDict(extra="forbid")

    max_range_m: float = Field(30.0, gt=0, description="Only points nearer than this (in the plane) are searched")
    band_low_m: float = Field(0.5, description="Lowest height above the ground of the trunk band")
    band_high_m: float = Field(2.4, description="Highest height above the ground of the trunk band (below the crowns)")
    cell_m: float = Field(0.1, gt=0, description="Cell size of the clustering grid")
    min_points: int = Field(8, ge=3, description="Fewest points of a cluster")
    min_vertical_extent_m: float = Field(1.0, gt=0, description="A cluster must span at least this height")
    column_top_m: float = Field(5.0, gt=0, description="Points up to this height above a cluster's cells count to its height")
    max_width_m: float = Field(1.2, gt=0, description="A cluster wider than this is not a trunk (a wall, a car)")
    min_radius_m: float = Field(0.04, gt=0, description="Smallest fitted radius accepted")
    max_radius_m: float = Field(0.6, gt=0, description="Largest fitted radius accepted")
    min_arc_width_m: float = Field(0.1, gt=0, description="The visible arc must be at least this wide across the line of sight")
    max_fit_rms_m: float = Field(0.06, gt=0, description="Largest RMS distance of the points to the fitted circle")
    point_sigma_m: float = Field(0.02, gt=0, description="Standard deviation of a point's distance to its trunk's circle")
    radius_prior_m: tuple[float, float] = Field((0.25, 0.15), description="Mean and standard deviation of trunk radii")
    position_floor_m: float = Field(
        0.02, ge=0, description="Standard deviation added to the fitted centre's, per axis (the deskew and the mesh's facets)")
    radius_floor_m: float = Field(0.02, ge=0, description="Standard deviation added to the fitted radius's")
    isolation_m: float = Field(
        0.5, ge=0, description="A trunk stands free: no other band points within this of its surface (beyond ~30 m a "
        "1024-column LiDAR's columns on a facade are more than one empty cell apart and would pass for a row of poles)")


_GRAZING_COS = 0.1  # a ray this close to tangent (84 degrees of incidence) is fitted by its point's distance
_SURFACE_MARGIN_M = 0.1  # points this far beyond the fitted surface are not the trunk's own
_GROUND_CELL_M = 2.0
_GROUND_MAX_Z_M = 1.0  # only points lower than this (base frame) can be ground
_DENSE_GROUND_CELLS = 1 << 16  # up to this many cells the ground is found on a dense grid


def _inverse_3x3(A: np.ndarray) -> np.ndarray:
    """The inverses of a stack (K, 3, 3) of symmetric matrices by their adjugates, and pseudo-inverses
    where one is singular (a cluster of one column of points): numpy's batched inv and pinv cost
    more than the Gauss-Newton step itself on a frame's 20-odd clusters."""
    a, b, c, d, e, f = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    adjugate = np.stack([np.stack([c00, c01, c02], -1), np.stack([c01, c11, c12], -1), np.stack([c02, c12, c22], -1)], 1)
    regular = np.abs(det) > 1e-9 * np.abs(a * d * f)
    inverse = adjugate / np.where(regular, det, 1.0)[:, None, None]
    if not regular.all():
        inverse[~regular] = np.linalg.pinv(A[~regular])
    return inverse


def fit_circle(xy: np.ndarray, point_sigma: float, radius_prior: tuple[float, float] | None = None,
               iterations: int = 10, along_rays: bool = True) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Centre, radius, the 3x3 covariance of (cx, cy, r) and the RMS residual of a circle through ``xy``
    (``fit_circles`` with one cluster)."""
    centres, radii, covariances, rms = fit_circles(xy, np.zeros(len(xy), np.int64), 1, point_sigma, radius_prior,
                                                   iterations, along_rays)
    return centres[0], float(radii[0]), covariances[0], float(rms[0])


def fit_circles(xy: np.ndarray, group: np.ndarray, count: int, point_sigma: float,
                radius_prior: tuple[float, float] | None = None, iterations: int = 10,
                along_rays: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One circle per cluster of ``xy`` (``group`` numbers each point's cluster, 0 .. count - 1): the
    centres (K, 2), radii (K,), covariances of (cx, cy, r) (K, 3, 3) and RMS residuals (K,).

    Gauss-Newton on the geometric distances (each with ``point_sigma``), started from the algebraic
    (Kasa) fit; then, with ``along_rays``, on each point's range along its ray from the sensor at the
    origin, which is where a LiDAR errs: at the arc's edges the ray is nearly tangent to the surface,
    and the geometric distance takes the noise there for shape (a fit of three columns at 25-30 m
    came out 2-4 cm short in radius and as much near along the line of sight; the ray's residual
    leaves no bias, docs/features.md). A far trunk shows a few points of its near side, which fix its
    near surface well but its radius, and so its centre, badly: ``radius_prior`` (mean, sigma) adds
    the weak knowledge of how thick trunks are, and the covariance, (J^T W J)^-1, carries it. All
    clusters of a frame are solved together, each step's 3x3 normal equations summed per cluster by
    one reduceat over the points sorted by cluster: one fit at a time cost a millisecond of numpy
    calls, 29 ms of a park sweep's 23 trunks.
    """
    order = np.argsort(group, kind="stable")  # each cluster's points together: one reduceat sums them all
    xy, group = xy[order], group[order]
    sizes = np.bincount(group, minlength=count)
    starts = np.minimum(np.cumsum(sizes) - sizes, max(len(xy) - 1, 0))

    def per_cluster(values: np.ndarray) -> np.ndarray:
        """Each cluster's sum of ``values`` (N,) or (N, m)."""
        sums = np.add.reduceat(values, starts, axis=0) if len(values) else np.zeros((count, *values.shape[1:]))
        sums[sizes == 0] = 0.0  # reduceat gives an empty cluster its next point, not nothing
        return sums

    n = np.maximum(sizes, 1).astype(float)
    mean = per_cluster(xy) / n[:, None]
    local = xy - mean[group]  # each cluster about its centroid: the normal equations stay well conditioned
    x, y = local[:, 0], local[:, 1]
    b = x * x + y * y
    sx, sy, sxx, sxy, syy, sxb, syb, sb = per_cluster(np.column_stack((x, y, x * x, x * y, y * y, x * b, y * b, b))).T
    AtA = np.stack([np.stack([4 * sxx, 4 * sxy, 2 * sx], -1),
                    np.stack([4 * sxy, 4 * syy, 2 * sy], -1), np.stack([2 * sx, 2 * sy, n], -1)], 1)
    kasa = np.einsum("kij,kj->ki", _inverse_3x3(AtA), np.column_stack((2 * sxb, 2 * syb, sb)))
    radius = np.sqrt(np.maximum(kasa[:, 2] + kasa[:, 0] ** 2 + kasa[:, 1] ** 2, 1e-12))
    if radius_prior is not None:  # the algebraic fit of a short, flat arc: start from a typical trunk
        radius = np.where((radius_prior[0] / 4 < radius) & (radius < 4 * radius_prior[0]), radius, radius_prior[0])
    # Start behind the visible arc: from a flat arc Gauss-Newton can as well reach the mirror
    # circle in front of it, on the sensor's side, which no trunk can be.
    away = mean / np.maximum(np.linalg.norm(mean, axis=1), 1e-9)[:, None]
    params = np.column_stack((radius[:, None] * away, radius))  # the centre about the cluster's centroid
    weight = 1.0 / point_sigma ** 2

    ranges = np.linalg.norm(xy, axis=1)
    rays = xy / np.maximum(ranges, 1e-9)[:, None]
    sensor = -mean  # the sensor (the origin) about each cluster's centroid

    def geometric_residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each point's distance to its circle, and that distance's Jacobian (N, 3): -(u_x, u_y, 1), u
        the unit vector from the centre."""
        d = local - p[group, :2]
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        return dist - p[group, 2], np.column_stack((-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(d))))

    def range_residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each point's range beyond where its ray meets its circle (b - sqrt(r^2 - h^2) along the ray,
        b the centre's projection on it and h its distance from it), and the Jacobian (N, 3); a ray
        the circle misses or only grazes (cos(incidence) < 0.1) keeps its geometric residual."""
        q = p[group, :2] - sensor[group]
        r = p[group, 2]
        b = np.einsum("ij,ij->i", q, rays)
        off = q - b[:, None] * rays
        h2 = np.einsum("ij,ij->i", off, off)
        hit = h2 < r * r * (1.0 - _GRAZING_COS ** 2)
        root = np.sqrt(np.where(hit, r * r - h2, 1.0))
        residual, jacobian = geometric_residuals(p)
        residual = np.where(hit, ranges - b + root, residual)
        along = np.column_stack((-(rays[:, 0] + off[:, 0] / root), -(rays[:, 1] + off[:, 1] / root), r / root))
        return residual, np.where(hit[:, None], along, jacobian)

    def normal_equations(p: np.ndarray, residuals: Callable) -> tuple[np.ndarray, np.ndarray]:
        """J^T W J and J^T W e over each cluster's points, with the radius prior."""
        e, J = residuals(p)
        s = per_cluster(np.column_stack((J[:, 0] * J[:, 0], J[:, 0] * J[:, 1], J[:, 0] * J[:, 2], J[:, 1] * J[:, 1],
                                         J[:, 1] * J[:, 2], J[:, 2] * J[:, 2], J * e[:, None]))) * weight
        JtJ = np.stack([s[:, [0, 1, 2]], s[:, [1, 3, 4]], s[:, [2, 4, 5]]], 1)
        gradient = s[:, 6:9]
        if radius_prior is not None:
            JtJ[:, 2, 2] += 1.0 / radius_prior[1] ** 2
            gradient[:, 2] += (p[:, 2] - radius_prior[0]) / radius_prior[1] ** 2
        return JtJ, gradient

    for residuals in (geometric_residuals, range_residuals) if along_rays else (geometric_residuals,):
        for _ in range(iterations):
            JtJ, gradient = normal_equations(params, residuals)
            step = -np.einsum("kij,kj->ki", _inverse_3x3(JtJ), gradient)
            params += step
            if np.abs(step).max() < 1e-6:
                break
    JtJ, _ = normal_equations(params, range_residuals if along_rays else geometric_residuals)
    geometric, _ = geometric_residuals(params)
    rms = np.sqrt(per_cluster(geometric ** 2) / n)
    return mean + params[:, :2], params[:, 2].copy(), _inverse_3x3(JtJ), rms


def _away_from_sensor(xy: np.ndarray) -> np.ndarray:
    """The unit direction from the sensor (the origin) to the points' centroid."""
    centroid = xy.mean(axis=0)
    return centroid / max(float(np.linalg.norm(centroid)), 1e-9)


def _cloud_and_extrinsics(frame: SensorFrame) -> tuple[PointCloud, np.ndarray]:
    cloud = frame.data
    assert isinstance(cloud, PointCloud)
    return cloud, frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)


def base_points(frame: SensorFrame) -> np.ndarray:
    """The frame's points in its base frame."""
    cloud, T = _cloud_and_extrinsics(frame)
    return transform_points(T, cloud.points_xyz)


def sensor_in_base(frame: SensorFrame) -> np.ndarray:
    """Where the frame's sensor was in its base frame: the cloud's viewpoint, else its frame's origin."""
    cloud, T = _cloud_and_extrinsics(frame)
    viewpoint = cloud.viewpoint if cloud.viewpoint is not None else np.zeros(3)
    return transform_points(T, viewpoint[None])[0]


def _grown_by_a_cell(image: np.ndarray) -> np.ndarray:
    """The occupied cells of ``image`` and their eight neighbours (ndimage.binary_dilation by a 3x3
    square), set from the occupied cells' indices: 0.3 of the time of the dilation's pass over
    every cell of a park sweep's grid (about 600 x 600 cells, a few thousand occupied)."""
    occupied = np.argwhere(image)
    grown = image.copy()
    last = np.array(image.shape) - 1
    for offset in ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)):
        near = np.clip(occupied + offset, 0, last)  # at the border a clipped neighbour is a neighbour already
        grown[near[:, 0], near[:, 1]] = True
    return grown


def ground_height(points: np.ndarray) -> np.ndarray:
    """Per point, the ground under it: the lowest low point of its 2 m cell (0 where there is none)."""
    if len(points) == 0:
        return np.zeros(0)
    # Per column: numpy's reductions along axis 0 of an (N, 2) array are several times slower.
    gx = np.floor(points[:, 0] / _GROUND_CELL_M).astype(np.int64)
    gy = np.floor(points[:, 1] / _GROUND_CELL_M).astype(np.int64)
    x0, y0 = gx.min(), gy.min()
    nx, ny = int(gx.max() - x0) + 1, int(gy.max() - y0) + 1
    if nx * ny <= _DENSE_GROUND_CELLS:  # a sweep's cells in range: a dense grid, no sort
        inverse, cell_count = (gx - x0) * ny + (gy - y0), nx * ny
    else:
        # One int64 a cell (x above, y's low 32 bits below): numpy's unique on it is many times its unique on rows.
        keys, inverse = np.unique((gx << 32) + (gy & 0xFFFFFFFF), return_inverse=True)
        cell_count = len(keys)
    lowest = np.full(cell_count, np.inf)
    low = points[:, 2] < _GROUND_MAX_Z_M
    np.minimum.at(lowest, inverse[low], points[low, 2])
    lowest[~np.isfinite(lowest)] = 0.0
    return lowest[inverse]


class PoleExtractor(ExtractorDefaults):
    """Vertical clusters fitted with circles: their centres as landmarks, radii as signatures."""

    name = "poles"
    kinds = (SensorKind.LIDAR,)
    point_landmarks = True

    def __init__(self, config: PoleConfig) -> None:
        self.config = config

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]:
        return self.extract_points(base_points(frame), sensor_in_base(frame))

    def extract_points(self, points: np.ndarray, sensor: np.ndarray | None = None) -> list[LandmarkObservation]:
        """Observations from points already in the base frame (the odometry's deskewed ones), seen
        from ``sensor`` (its position in the base frame; None: the origin)."""
        cfg = self.config
        if len(points) == 0:
            return []
        points = points[points[:, 0] ** 2 + points[:, 1] ** 2 < cfg.max_range_m ** 2]
        if len(points) == 0:
            return []
        height = points[:, 2] - ground_height(points)
        in_band = (height > cfg.band_low_m) & (height < cfg.band_high_m)
        band = points[in_band]
        if len(band) < cfg.min_points:
            return []
        cell = np.floor(band[:, :2] / cfg.cell_m).astype(np.int64)
        lo = cell.min(axis=0)
        cell -= lo
        shape = cell.max(axis=0) + 1
        image = np.zeros(shape, dtype=bool)
        image[cell[:, 0], cell[:, 1]] = True
        from scipy import ndimage  # here: importing it costs start-up for runs that extract no poles

        # Cells one empty cell apart are one cluster: at 30 m a 1024-column LiDAR's columns are 0.18 m apart, and a
        # far trunk fell into two clusters, the wider fitting a small circle 10-30 cm in front of its centre and the
        # other, one column, no circle (the park's detection recall was 0.935, now 0.997; docs/features.md).
        labels, count = ndimage.label(_grown_by_a_cell(image), structure=np.ones((3, 3)))
        point_label = labels[cell[:, 0], cell[:, 1]] - 1
        sizes = np.bincount(point_label, minlength=count)
        # The vertical extent counts the cluster's column above the band too: a pole whose foot is hidden
        # behind a parked car shows only its top half metre in the band, and the rest above it.
        column = points[~in_band & (height > cfg.band_low_m) & (height < cfg.column_top_m)]
        column_cell = np.floor(column[:, :2] / cfg.cell_m).astype(np.int64) - lo
        inside = np.all((column_cell >= 0) & (column_cell < shape), axis=1)
        column_label = labels[column_cell[inside, 0], column_cell[inside, 1]] - 1
        z_min = np.full(count, np.inf)
        z_max = np.full(count, -np.inf)
        np.minimum.at(z_min, point_label, band[:, 2])
        np.maximum.at(z_max, point_label, band[:, 2])
        np.maximum.at(z_max, column_label[column_label >= 0], column[inside][column_label >= 0, 2])
        # Each cluster's extent in cells (its bounding box, as ndimage.find_objects gives, at a tenth of the cost).
        extent = np.zeros(count, dtype=np.int64)
        for axis in (0, 1):
            low, high = np.full(count, np.iinfo(np.int64).max), np.full(count, -1)
            np.minimum.at(low, point_label, cell[:, axis])
            np.maximum.at(high, point_label, cell[:, axis])
            extent = np.maximum(extent, high - low + 1)
        from scipy.spatial import cKDTree  # here: importing scipy.spatial costs a fifth of a second of start-up

        candidates = np.flatnonzero((sizes >= cfg.min_points) & (z_max - z_min >= cfg.min_vertical_extent_m)
                                    & (extent * cfg.cell_m <= cfg.max_width_m))
        if not len(candidates):
            return []
        number = np.full(count, -1)
        number[candidates] = np.arange(len(candidates))
        chosen = number[point_label] >= 0
        # Fitted about the sensor, whose rays the points were measured along: its place at the reported pose (the
        # sweep's end by default; starting each trunk's rays where it was scanned changed nothing, docs/features.md).
        origin = np.zeros(2) if sensor is None else np.asarray(sensor, dtype=float)[:2]
        centres, radii, covariances, good = self._fit_all(band[chosen, :2] - origin, number[point_label[chosen]],
                                                          len(candidates))
        centres += origin
        if cfg.isolation_m > 0 and good.any():
            # A trunk stands free: few band points between its surface and isolation_m beyond it.
            tree = cKDTree(band[:, :2])
            kept = np.flatnonzero(good)
            within = tree.query_ball_point(centres[kept], radii[kept] + cfg.isolation_m, return_length=True)
            on = tree.query_ball_point(centres[kept], radii[kept] + _SURFACE_MARGIN_M, return_length=True)
            limit = np.maximum(3, 3 * sizes[candidates[kept]] // 4)
            good[kept[within - on > limit]] = False  # part of something larger: a wall, a car, a hedge
        return self._observations(centres[good], radii[good], covariances[good])

    def visible(self, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray, kinds: np.ndarray) -> np.ndarray:
        """Which true poles and trunks of the (deskewed) frame it could have found."""
        return self.visible_in(base_points(frame), centres, radii) & np.isin(kinds, ["pole", "trunk"])

    def visible_in(self, points: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Which true trunks (centres (N, 2) and radii in the base frame) this frame's points show well
        enough to be found: in range, with ``min_points`` band points on them spanning ``min_arc_width_m``."""
        cfg = self.config
        near = np.hypot(centres[:, 0], centres[:, 1]) < cfg.max_range_m
        height = points[:, 2] - ground_height(points)
        band = points[(height > cfg.band_low_m) & (height < cfg.band_high_m), :2]
        seen = np.zeros(len(centres), dtype=bool)
        for j in np.flatnonzero(near):
            on = band[np.hypot(*(band - centres[j]).T) < radii[j] + 0.05]
            if len(on) >= cfg.min_points:
                across = np.array([-1.0, 1.0]) * _away_from_sensor(on)[::-1]
                seen[j] = np.ptp(on @ across) >= cfg.min_arc_width_m
        return seen

    def _fit_all(self, xy: np.ndarray, group: np.ndarray, count: int) -> tuple[np.ndarray, ...]:
        """Each cluster's circle (its points ``xy`` numbered by ``group``): centres (K, 2), radii (K,),
        covariances of (cx, cy, r) (K, 3, 3), and whether it is a trunk (K,)."""
        cfg = self.config
        n = np.maximum(np.bincount(group, minlength=count), 1)
        centroid = np.column_stack([np.bincount(group, weights=xy[:, i], minlength=count) for i in range(2)]) / n[:, None]
        away = centroid / np.maximum(np.linalg.norm(centroid, axis=1), 1e-9)[:, None]
        across = (xy * np.column_stack((-away[:, 1], away[:, 0]))[group]).sum(axis=1)
        low, high = np.full(count, np.inf), np.full(count, -np.inf)
        np.minimum.at(low, group, across)
        np.maximum.at(high, group, across)
        wide = high - low >= cfg.min_arc_width_m  # one column of points: no circle to fit
        centres, radii, covs, rms = fit_circles(xy, group, count, cfg.point_sigma_m, cfg.radius_prior_m)
        ranges, centroid_ranges = np.linalg.norm(centres, axis=1), np.linalg.norm(centroid, axis=1)
        refit = np.flatnonzero(wide & ((ranges < centroid_ranges) | (radii < cfg.min_radius_m)))
        if len(refit):
            # A far, flat arc whose noise bends it the wrong way: the free fit lands in front of the
            # points with a tiny radius. Fix the radius at the prior's mean instead; its spread
            # then becomes the centre's uncertainty along the line of sight.
            renumber = np.full(count, -1)
            renumber[refit] = np.arange(len(refit))
            again = renumber[group] >= 0
            c, r, cov, e = fit_circles(xy[again], renumber[group[again]], len(refit), cfg.point_sigma_m,
                                       (cfg.radius_prior_m[0], 1e-3))
            ray = c / np.maximum(np.linalg.norm(c, axis=1), 1e-9)[:, None]
            cov[:, :2, :2] += cfg.radius_prior_m[1] ** 2 * np.einsum("ki,kj->kij", ray, ray)
            cov[:, 2, 2] = cfg.radius_prior_m[1] ** 2
            centres[refit], radii[refit], covs[refit], rms[refit] = c, r, cov, e
            ranges = np.linalg.norm(centres, axis=1)
        good = (wide & (cfg.min_radius_m <= radii) & (radii <= cfg.max_radius_m) & (rms <= cfg.max_fit_rms_m)
                & (np.linalg.norm(centres - centroid, axis=1) <= 2 * radii + cfg.cell_m)  # not a fit far from its points
                & (ranges >= centroid_ranges))  # the centre of a seen surface lies behind it
        return centres, radii, covs, good

    def _observations(self, centres: np.ndarray, radii: np.ndarray, covariances: np.ndarray) -> list[LandmarkObservation]:
        """The trunks as landmarks: their centres with the fits' covariances and what a fit does not see."""
        cfg = self.config
        R = covariances[:, :2, :2] + np.eye(2) * cfg.position_floor_m ** 2
        signature_variance = covariances[:, 2, 2] + cfg.radius_floor_m ** 2
        return [LandmarkObservation(centres[k].copy(), R[k].copy(), signature=float(radii[k]),
                                    signature_variance=float(signature_variance[k])) for k in range(len(centres))]
