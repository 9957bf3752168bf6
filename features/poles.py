"""Poles and tree trunks in 3D point clouds: vertical clusters fitted with circles.

Steps (all vectorized over the points of a frame): the ground height per 2 m cell (the lowest
point below 1 m, else the base plane), a band of heights above it where trunks stand below the
crowns, clusters of that band on a 0.1 m grid (connected cells), then per cluster a test of shape
(tall enough, narrow enough, enough points) and a least-squares circle fit to its points seen from
above. The circle's centre is the landmark (its covariance from the fit's Jacobian, plus a small floor
for what a fit does not see), the radius is the signature. Written by hand: Open3D and PCL-style
libraries segment planes and clusters but have no trunk detector; the circle fit is a few lines of Gauss-Newton.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from features.base import ExtractorDefaults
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
        0.5, ge=0, description="A trunk stands free: no other band points within this of its surface (beyond ~16 m a "
        "facade's columns fall into separate cells and would pass for a row of poles)")
    far_start_m: float = Field(10.0, ge=0, description="Beyond this range the fitted radius shrinks (few columns on a trunk) ...")
    far_radial_sigma_per_m: float = Field(
        0.005, ge=0, description="... so this much standard deviation per metre beyond it is added along the line of sight")


_SURFACE_MARGIN_M = 0.1  # points this far beyond the fitted surface are not the trunk's own
_GROUND_CELL_M = 2.0
_GROUND_MAX_Z_M = 1.0  # only points lower than this (base frame) can be ground


def fit_circle(xy: np.ndarray, point_sigma: float, radius_prior: tuple[float, float] | None = None,
               iterations: int = 10) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Centre, radius, the 3x3 covariance of (cx, cy, r) and the RMS residual of a circle through ``xy``
    (``fit_circles`` with one cluster)."""
    centres, radii, covariances, rms = fit_circles(xy, np.zeros(len(xy), np.int64), 1, point_sigma, radius_prior,
                                                   iterations)
    return centres[0], float(radii[0]), covariances[0], float(rms[0])


def fit_circles(xy: np.ndarray, group: np.ndarray, count: int, point_sigma: float,
                radius_prior: tuple[float, float] | None = None,
                iterations: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One circle per cluster of ``xy`` (``group`` numbers each point's cluster, 0 .. count - 1): the
    centres (K, 2), radii (K,), covariances of (cx, cy, r) (K, 3, 3) and RMS residuals (K,).

    Gauss-Newton on the geometric distances (each with ``point_sigma``), started from the algebraic
    (Kasa) fit. A far trunk shows a few points of its near side, which fix its near surface well
    but its radius, and so its centre, badly: ``radius_prior`` (mean, sigma) adds the weak knowledge
    of how thick trunks are, and the covariance, (J^T W J)^-1, carries it. All clusters of a frame are
    solved together, each step's 3x3 normal equations summed per cluster by bincount: one fit at a
    time cost a millisecond of numpy calls, 29 ms of a park sweep's 23 trunks.
    """
    def per_cluster(values: np.ndarray) -> np.ndarray:
        return np.bincount(group, weights=values, minlength=count)

    n = np.maximum(per_cluster(np.ones(len(xy))), 1.0)
    mean = np.column_stack((per_cluster(xy[:, 0]), per_cluster(xy[:, 1]))) / n[:, None]
    local = xy - mean[group]  # each cluster about its centroid: the normal equations stay well conditioned
    x, y = local[:, 0], local[:, 1]
    b = x * x + y * y
    sx, sy = per_cluster(x), per_cluster(y)
    sxy = per_cluster(x * y)
    AtA = np.stack([np.stack([4 * per_cluster(x * x), 4 * sxy, 2 * sx], -1),
                    np.stack([4 * sxy, 4 * per_cluster(y * y), 2 * sy], -1), np.stack([2 * sx, 2 * sy, n], -1)], 1)
    Atb = np.stack([2 * per_cluster(x * b), 2 * per_cluster(y * b), per_cluster(b)], -1)
    kasa = np.einsum("kij,kj->ki", np.linalg.pinv(AtA), Atb)
    radius = np.sqrt(np.maximum(kasa[:, 2] + kasa[:, 0] ** 2 + kasa[:, 1] ** 2, 1e-12))
    if radius_prior is not None:  # the algebraic fit of a short, flat arc: start from a typical trunk
        radius = np.where((radius_prior[0] / 4 < radius) & (radius < 4 * radius_prior[0]), radius, radius_prior[0])
    # Start behind the visible arc: from a flat arc Gauss-Newton can as well reach the mirror
    # circle in front of it, on the sensor's side, which no trunk can be.
    away = mean / np.maximum(np.linalg.norm(mean, axis=1), 1e-9)[:, None]
    params = np.column_stack((radius[:, None] * away, radius))  # the centre about the cluster's centroid

    def normal_equations(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = local - p[group, :2]
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        geometric = dist - p[group, 2]
        J = np.column_stack((-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(xy)))) / point_sigma
        JtJ = np.empty((count, 3, 3))
        for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
            JtJ[:, i, j] = JtJ[:, j, i] = per_cluster(J[:, i] * J[:, j])
        residual = geometric / point_sigma
        gradient = np.column_stack([per_cluster(J[:, i] * residual) for i in range(3)])
        if radius_prior is not None:
            JtJ[:, 2, 2] += 1.0 / radius_prior[1] ** 2
            gradient[:, 2] += (p[:, 2] - radius_prior[0]) / radius_prior[1] ** 2
        return JtJ, gradient, geometric

    for _ in range(iterations):  # pinv, not solve: a cluster of one column of points has singular equations
        JtJ, gradient, _ = normal_equations(params)
        step = -np.einsum("kij,kj->ki", np.linalg.pinv(JtJ), gradient)
        params += step
        if np.abs(step).max() < 1e-6:
            break
    JtJ, _, geometric = normal_equations(params)
    rms = np.sqrt(per_cluster(geometric ** 2) / n)
    return mean + params[:, :2], params[:, 2].copy(), np.linalg.pinv(JtJ), rms


def _away_from_sensor(xy: np.ndarray) -> np.ndarray:
    """The unit direction from the sensor (the origin) to the points' centroid."""
    centroid = xy.mean(axis=0)
    return centroid / max(float(np.linalg.norm(centroid)), 1e-9)


def base_points(frame: SensorFrame) -> np.ndarray:
    """The frame's points in its base frame."""
    cloud = frame.data
    assert isinstance(cloud, PointCloud)
    T = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
    return cloud.points_xyz @ T[:3, :3].T + T[:3, 3]


def ground_height(points: np.ndarray) -> np.ndarray:
    """Per point, the ground under it: the lowest low point of its 2 m cell (0 where there is none)."""
    cells = np.floor(points[:, :2] / _GROUND_CELL_M).astype(np.int64)
    # One int64 a cell (x above, y's low 32 bits below): numpy's unique on it is many times its unique on rows.
    keys, inverse = np.unique((cells[:, 0] << 32) + (cells[:, 1] & 0xFFFFFFFF), return_inverse=True)
    lowest = np.full(len(keys), np.inf)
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
        return self.extract_points(base_points(frame))

    def extract_points(self, points: np.ndarray) -> list[LandmarkObservation]:
        """Observations from points already in the base frame (the odometry's deskewed ones)."""
        cfg = self.config
        if len(points) == 0:
            return []
        points = points[np.hypot(points[:, 0], points[:, 1]) < cfg.max_range_m]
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

        labels, count = ndimage.label(image, structure=np.ones((3, 3)))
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
        slices = ndimage.find_objects(labels)
        from scipy.spatial import cKDTree  # here: importing scipy.spatial costs a fifth of a second of start-up

        candidates = []
        for k in np.flatnonzero((sizes >= cfg.min_points) & (z_max - z_min >= cfg.min_vertical_extent_m)).tolist():
            rows, cols = slices[k]
            if max(rows.stop - rows.start, cols.stop - cols.start) * cfg.cell_m <= cfg.max_width_m:
                candidates.append(k)
        if not candidates:
            return []
        number = np.full(count, -1)
        number[candidates] = np.arange(len(candidates))
        chosen = number[point_label] >= 0
        fitted = self._fit_all(band[chosen, :2], number[point_label[chosen]], len(candidates))
        observations: list[LandmarkObservation] = []
        tree = None
        for k, observation in zip(candidates, fitted):
            if observation is None:
                continue
            if cfg.isolation_m > 0:
                assert observation.signature is not None  # a fitted pole has its radius
                tree = tree if tree is not None else cKDTree(band[:, :2])
                around = band[tree.query_ball_point(observation.z, observation.signature + cfg.isolation_m), :2]
                beyond = np.hypot(*(around - observation.z).T) > observation.signature + _SURFACE_MARGIN_M
                if np.count_nonzero(beyond) > max(3, 3 * sizes[k] // 4):
                    continue  # part of something larger: a wall, a car, a hedge
            observations.append(observation)
        return observations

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

    def _fit_all(self, xy: np.ndarray, group: np.ndarray, count: int) -> list[LandmarkObservation | None]:
        """Each cluster's trunk (its points ``xy`` numbered by ``group``), or None where it is none."""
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
        return [self._observation(centres[k], float(radii[k]), covs[k]) if good[k] else None for k in range(count)]

    def _observation(self, centre: np.ndarray, radius: float, cov: np.ndarray) -> LandmarkObservation:
        """The trunk as a landmark: its centre with the fit's covariance and what the fit does not see."""
        cfg = self.config
        # Calibrated on the simulator's 64 x 1024 LiDAR (tests/features): farther out the visible arc
        # spans two or three columns, the fitted radius comes out short and the centre near; the
        # fit's own covariance does not see that bias, so it is added as variance along the ray.
        ray = centre / max(float(np.linalg.norm(centre)), 1e-9)
        far = cfg.far_radial_sigma_per_m * max(0.0, float(np.linalg.norm(centre)) - cfg.far_start_m)
        R = cov[:2, :2] + np.eye(2) * cfg.position_floor_m ** 2 + far ** 2 * np.outer(ray, ray)
        # The radius shares the far bias (it is what makes the centre near) and a floor for the facets.
        signature_variance = float(cov[2, 2]) + cfg.radius_floor_m ** 2 + far ** 2
        return LandmarkObservation(centre.copy(), R, signature=radius, signature_variance=signature_variance)
