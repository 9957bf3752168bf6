"""The LiDAR odometry's k-d trees (its checks, covariance and continuous-time fit ask k nearest
neighbours of a sweep's points): pykdtree's, which imports in milliseconds where scipy.spatial
costs 0.2-0.3 s of every run's start-up, and builds and answers 12 neighbours of 1,000 points in a
tree of 10,000 in 0.65 of cKDTree's time, on one thread (cli.py sets OMP_NUM_THREADS=1)."""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree


class NeighbourTree:
    """A k-d tree of ``data`` (N, 3), queried as scipy's ``cKDTree`` is: for each query point its
    ``k`` nearest distances and indices, a missing neighbour at distance inf with index N."""

    def __init__(self, points: np.ndarray) -> None:
        self.data = np.ascontiguousarray(points, dtype=np.float64)
        self.n = len(self.data)
        self._tree = KDTree(self.data) if self.n else None  # pykdtree refuses an empty cloud

    def __getstate__(self) -> np.ndarray:  # a checkpoint keeps the points; pykdtree's tree does not pickle
        return self.data

    def __setstate__(self, data: np.ndarray) -> None:
        self.__init__(data)  # type: ignore[misc]

    def query(self, points: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf
              ) -> tuple[np.ndarray, np.ndarray]:
        queries = np.ascontiguousarray(points, dtype=np.float64)
        if self._tree is None:
            shape = (len(queries),) if k == 1 else (len(queries), k)
            return np.full(shape, np.inf), np.full(shape, self.n, dtype=np.intp)
        bound = None if not np.isfinite(distance_upper_bound) else float(distance_upper_bound)
        distances, indices = self._tree.query(queries, k=k, distance_upper_bound=bound)
        return distances, indices.astype(np.intp)
