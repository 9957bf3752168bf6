"""Correlative scan matching of a 2D scan against a submap (Olson 2009), searched exactly by
branch and bound over precomputed bound grids (Hess et al. 2016).

A submap's points become a likelihood field: each cell holds exp(-d^2 / 2 sigma^2) of the distance d
to the nearest map point. A candidate pose scores the mean likelihood of the scan's points. The
search covers a window of offsets and headings around a guess: per heading, the scan's points are
rotated once and every offset is an integer shift of their cells. A block of 2^k x 2^k offsets is
bounded from above by a grid whose cell holds the field's maximum over the block that starts there;
blocks of ``block`` offsets are scored for every heading, then split in four, level by level, best
first, and a block whose bound does not beat the best score so far is never split: the result is
the best pose of the whole window.

Written here: no maintained Python library does correlative 2D matching (Cartographer's and
Karto's matchers are C++ without Python bindings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter


@dataclass(frozen=True)
class CorrelativeMatch:
    """The best pose (x, y, theta) of the scan in the submap's frame and its score (mean likelihood)."""

    pose: np.ndarray
    score: float


class LikelihoodGrid:
    """A submap's likelihood field at ``resolution`` and its bound grids, one per level of the search."""

    def __init__(self, points: np.ndarray, resolution: float, sigma: float, block: int) -> None:
        if block < 1 or block & (block - 1):
            raise ValueError(f"block must be a power of two, not {block}")
        self.resolution = resolution
        margin = 3 * sigma + resolution
        self.origin = points.min(axis=0) - margin
        shape = np.ceil((points.max(axis=0) + margin - self.origin) / resolution).astype(int) + 1
        cells = np.floor((points - self.origin) / resolution).astype(int)
        empty = np.ones(shape, dtype=bool)
        empty[cells[:, 0], cells[:, 1]] = False
        distance = distance_transform_edt(empty) * resolution
        # One cell of zeros on every side: points that fall off the grid are clipped onto it.
        field = np.pad(np.exp(-0.5 * (distance / sigma) ** 2), 1)
        # levels[k][i, j] = max(field[i:i + 2^k, j:j + 2^k]): the best any offset of that block can do.
        self.levels = [field] + [maximum_filter(field, size=2**k, origin=-(2 ** (k - 1)), mode="constant", cval=0.0)
                                 for k in range(1, block.bit_length())]

    @property
    def field(self) -> np.ndarray:
        return self.levels[0]

    def cells(self, points: np.ndarray) -> np.ndarray:
        """The (integer) cells of points in the submap's frame, in the padded grid's indices."""
        return np.floor((points - self.origin) / self.resolution).astype(np.int64) + 1

    def score(self, points: np.ndarray) -> float:
        """The mean likelihood of points already in the submap's frame."""
        cells = self.cells(points)
        x = np.clip(cells[:, 0], 0, self.field.shape[0] - 1)
        y = np.clip(cells[:, 1], 0, self.field.shape[1] - 1)
        return float(self.field[x, y].mean())

    def match(self, points: np.ndarray, guess: np.ndarray, linear_window_m: float, angular_window_rad: float,
              min_score: float) -> CorrelativeMatch | None:
        """The best pose of ``points`` (N, 2, in the scan's frame) within the window around ``guess``
        whose score is at least ``min_score``, or None."""
        r, top = self.resolution, len(self.levels) - 1
        reach = float(np.percentile(np.linalg.norm(points, axis=1), 90)) if len(points) else 1.0
        step = float(np.clip(r / max(reach, r), np.deg2rad(0.1), np.deg2rad(1.0)))  # the far points move one cell
        headings = guess[2] + np.arange(-angular_window_rad, angular_window_rad + step / 2, step)
        c, s = np.cos(headings), np.sin(headings)
        rotated = np.stack((c[:, None] * points[:, 0] - s[:, None] * points[:, 1],
                            s[:, None] * points[:, 0] + c[:, None] * points[:, 1]), axis=-1)  # (A, N, 2)
        base = self.cells(rotated + guess[:2])
        w = int(np.ceil(linear_window_m / r))
        starts = np.arange(-w, w + 1, 2**top)
        bounds = _shifted_means(self.levels[top], base, starts, starts)  # (A, S, S)
        order = np.argsort(bounds, axis=None)[::-1]
        best, best_pose = min_score, None
        for flat in order:
            a, i, j = np.unravel_index(flat, bounds.shape)
            if bounds[a, i, j] <= best:
                break  # no block left can beat the best: the search is exact
            # Depth first below this block, the better half-block first, pruning by the best so far.
            stack = [(float(bounds[a, i, j]), int(starts[i]), int(starts[j]), top)]
            while stack:
                bound, x, y, level = stack.pop()
                if bound <= best:
                    continue
                if level == 0:
                    best, best_pose = bound, np.array([guess[0] + x * r, guess[1] + y * r, headings[a]])
                    continue
                half = 2 ** (level - 1)
                xs, ys = np.array([x, x + half]), np.array([y, y + half])
                children = _shifted_means(self.levels[level - 1], base[a:a + 1], xs, ys)[0]
                for k in np.argsort(children, axis=None):  # worst first: the best is popped next
                    ci, cj = divmod(int(k), 2)
                    if xs[ci] <= w and ys[cj] <= w and children[ci, cj] > best:
                        stack.append((float(children[ci, cj]), int(xs[ci]), int(ys[cj]), level - 1))
        return None if best_pose is None else CorrelativeMatch(best_pose, best)


def _shifted_means(grid: np.ndarray, base: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Mean of ``grid`` over the points at every shift in ``xs`` x ``ys``: (A, len(xs), len(ys)) for
    cells ``base`` (A, N, 2)."""
    x = np.clip(base[:, :, 0, None] + xs, 0, grid.shape[0] - 1)  # (A, N, X)
    y = np.clip(base[:, :, 1, None] + ys, 0, grid.shape[1] - 1)
    return grid[x[:, :, :, None], y[:, :, None, :]].mean(axis=1)
