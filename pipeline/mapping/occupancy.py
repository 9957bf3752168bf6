"""An occupancy grid from the kept scans and the final poses, in the ROS map_server format.

Each scan casts rays in the plane from the sensor to its obstacle hits (all hits of a 2D scan; the
points of a 3D scan within a height band above the base), thinned to the nearest hit per half
degree of bearing. Cells along a ray count as seen free, the end cell as seen occupied; the grid
keeps log-odds and writes a trinary PGM (0 occupied, 254 free, 205 unknown) with its YAML. Written
by hand: no maintained Python library builds map_server grids from arbitrary scans; the ray walk
is vectorized (samples every half cell along all rays of a scan at once).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.mapping.config import MappingConfig
from pipeline.mapping.scan_store import ScanStore
from pipeline.outputs import atomic_write, atomic_write_bytes

_L_OCCUPIED, _L_FREE = 0.85, -0.4  # log-odds per hit and per pass through a cell
_OCCUPIED_THRESHOLD, _FREE_THRESHOLD = 0.65, 0.196  # map_server's defaults
_BEARING_BIN_RAD = np.radians(0.5)


@dataclass
class OccupancyGrid:
    """Log-odds per cell (row 0 is the lowest y), the cell size and the world position of cell (0, 0)'s corner."""

    log_odds: np.ndarray
    observed: np.ndarray
    resolution: float
    origin_xy: np.ndarray

    def probabilities(self) -> np.ndarray:
        """Each cell's occupancy probability (the logistic of its log-odds, without overflow)."""
        from scipy.special import expit  # imported here: a run that never writes a grid need not load scipy.special

        return expit(self.log_odds)

    def trinary(self) -> np.ndarray:
        """map_server's pixel values, top row first (the image's first row is the largest y)."""
        p = self.probabilities()
        image = np.full(p.shape, 205, dtype=np.uint8)
        image[self.observed & (p > _OCCUPIED_THRESHOLD)] = 0
        image[self.observed & (p < _FREE_THRESHOLD)] = 254
        return image[::-1]


def _rays(scan_points: np.ndarray, origin: np.ndarray, planar: bool, config: MappingConfig) -> np.ndarray:
    """The hits (K, 2) in the base frame that cast rays: the height band, nearest per bearing bin."""
    pts = scan_points
    if not planar:
        pts = pts[(pts[:, 2] >= config.grid_min_height_m) & (pts[:, 2] <= config.grid_max_height_m)]
    if len(pts) == 0:
        return np.zeros((0, 2))
    d = pts[:, :2].astype(np.float64) - origin[:2]
    ranges = np.hypot(d[:, 0], d[:, 1])
    bins = np.floor(np.arctan2(d[:, 1], d[:, 0]) / _BEARING_BIN_RAD).astype(np.int64)
    order = np.lexsort((ranges, bins))
    first = np.ones(len(order), dtype=bool)
    first[1:] = bins[order][1:] != bins[order][:-1]
    return pts[order[first], :2].astype(np.float64)


def build_grid(store: ScanStore, poses: dict[int, np.ndarray], config: MappingConfig) -> OccupancyGrid | None:
    """The grid of every kept scan that has a final pose (None when no scan casts a ray)."""
    rays = []
    for scan in store:
        if scan.index not in poses:
            continue
        hits = _rays(scan.points, scan.origin, scan.planar, config)
        if len(hits):
            T = poses[scan.index]
            start = T[:2, :2] @ scan.origin[:2] + T[:2, 3]
            rays.append((start, hits @ T[:2, :2].T + T[:2, 3]))
    if not rays:
        return None
    everything = np.concatenate([np.vstack((s, e)) for s, e in rays])
    low, high = everything.min(axis=0) - 1.0, everything.max(axis=0) + 1.0
    resolution = config.grid_resolution_m
    while np.prod(np.ceil((high - low) / resolution)) > config.grid_max_cells:
        resolution *= 2
    columns, rows = (int(v) for v in np.ceil((high - low) / resolution)[:2])
    shape = (rows, columns)
    hits_count = np.zeros(shape[0] * shape[1], dtype=np.int32)
    free_count = np.zeros_like(hits_count)
    ended = np.zeros(hits_count.size, dtype=bool)  # kept across scans, reset where set: no work per cell of the grid
    last_sample = np.zeros(hits_count.size, dtype=np.int32)
    for start, ends in rays:
        free, hit = _cells_of(start, ends, low, resolution, shape)
        # Samples every half cell repeat a cell two or three times in a row: dropping the repeats is a pass in
        # order, and halves the scattered reads and writes of the big arrays below, which are most of the time.
        repeated = np.zeros(len(free), dtype=bool)
        repeated[1:] = free[1:] == free[:-1]
        free = free[~repeated]
        hit = np.unique(hit)  # each cell counts once per scan
        ended[hit] = True
        order = np.arange(len(free), dtype=np.int32)
        last_sample[free] = order  # the last write wins: one sample per cell keeps its own number
        free = free[(last_sample[free] == order) & ~ended[free]]  # an obstacle's cell is not also free in its scan
        hits_count[hit] += 1
        free_count[free] += 1
        ended[hit] = False
    log_odds = (_L_OCCUPIED * hits_count + _L_FREE * free_count).reshape(shape)
    observed = ((hits_count + free_count) > 0).reshape(shape)
    return OccupancyGrid(log_odds, observed, resolution, low)


def _cells_of(start: np.ndarray, ends: np.ndarray, low: np.ndarray, resolution: float,
              shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the cells the rays pass through (free) and end in (hit), repeats included.
    Samples every half cell in the grid's own units (one multiply-add per sample and axis); the grid
    spans every start and end, so the samples between them need no clipping."""
    origin = (start - low) / resolution
    offsets = (ends - start) / resolution
    half_cells = 2 * np.linalg.norm(offsets, axis=1)
    samples = np.floor(half_cells).astype(np.int64)
    steps = offsets / np.maximum(half_cells, 1e-9)[:, None]  # half a cell along each ray
    position = np.arange(samples.sum()) - np.repeat(np.cumsum(samples) - samples, samples)
    columns = (origin[0] + position * np.repeat(steps[:, 0], samples)).astype(np.int64)  # >= 0: truncation floors
    rows = (origin[1] + position * np.repeat(steps[:, 1], samples)).astype(np.int64)
    hit = np.floor((ends - low) / resolution).astype(np.int64)
    hit_flat = np.minimum(hit[:, 1], shape[0] - 1) * shape[1] + np.minimum(hit[:, 0], shape[1] - 1)
    return np.minimum(rows, shape[0] - 1) * shape[1] + np.minimum(columns, shape[1] - 1), hit_flat


def write_map_server(folder: Path, grid: OccupancyGrid, stem: str = "occupancy") -> list[Path]:
    """``stem.pgm`` (binary P5) and ``stem.yaml`` as ROS map_server reads them."""
    image = grid.trinary()
    header = f"P5\n# slamkit occupancy grid, {grid.resolution} m per cell\n{image.shape[1]} {image.shape[0]}\n255\n"
    pgm = atomic_write_bytes(folder / f"{stem}.pgm", header.encode() + image.tobytes())
    yaml_text = (f"image: {stem}.pgm\nmode: trinary\nresolution: {grid.resolution}\n"
                 f"origin: [{grid.origin_xy[0]:.6f}, {grid.origin_xy[1]:.6f}, 0.0]\nnegate: 0\n"
                 f"occupied_thresh: {_OCCUPIED_THRESHOLD}\nfree_thresh: {_FREE_THRESHOLD}\n")
    return [pgm, atomic_write(folder / f"{stem}.yaml", lambda f: f.write(yaml_text))]
