"""A transform buffer filled from ``/tf`` and ``/tf_static`` that answers ``T_a_b`` at a time.

Like ROS's tf2 buffer, but without ROS: each edge of the frame tree keeps a time-sorted history
(dynamic edges only for ``cache_s`` seconds, so a long log does not grow it without bound), a
lookup walks the tree between the two frames and interpolates each dynamic edge at the time
(linear translation, slerp rotation). Written here because tf2 needs a ROS installation.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import BadDataError
from pipeline.geometry import interpolate_pose, invert_pose
from pipeline.types import TransformStamped


@dataclass
class _Edge:
    """The history of one parent -> child transform."""

    static: bool
    stamps: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        if self.static:
            self.stamps, self.poses = [stamp_ns], [T]
            return
        if not self.stamps or stamp_ns > self.stamps[-1]:
            self.stamps.append(stamp_ns)
            self.poses.append(T)
            return
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            self.poses[i] = T
        else:
            self.stamps.insert(i, stamp_ns)
            self.poses.insert(i, T)

    def prune(self, before_ns: int) -> None:
        """Forget dynamic samples older than ``before_ns``, keeping one to interpolate from."""
        if self.static:
            return
        i = bisect.bisect_left(self.stamps, before_ns) - 1
        if i > 0:
            del self.stamps[:i]
            del self.poses[:i]

    def at(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        if self.static:
            return self.poses[0]
        stamps = self.stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.poses[i]
        if 0 < i < len(stamps):
            t0, t1 = stamps[i - 1], stamps[i]
            return interpolate_pose(self.poses[i - 1], self.poses[i], (stamp_ns - t0) / (t1 - t0))
        nearest = 0 if i == 0 else len(stamps) - 1
        if abs(stamps[nearest] - stamp_ns) <= tolerance_ns:
            return self.poses[nearest]
        return None


class TransformBuffer:
    """The frame tree of a log; ``lookup(a, b, t)`` gives ``T_a_b`` at time ``t`` or None."""

    def __init__(self, cache_s: float = 30.0, extrapolation_s: float = 0.1) -> None:
        self._edges: dict[tuple[str, str], _Edge] = {}
        self._neighbours: dict[str, set[str]] = {}
        self._parent_of: dict[str, str] = {}
        self._cache_ns = int(cache_s * 1e9)
        self._tolerance_ns = int(extrapolation_s * 1e9)
        self._latest_ns = 0
        self._pruned_ns = 0

    def add(self, transform: TransformStamped) -> None:
        """Insert one transform; a child that changes parent is an error of the log."""
        parent, child = transform.parent_frame.lstrip("/"), transform.child_frame.lstrip("/")
        if not parent or not child or parent == child:
            raise BadDataError(f"transform '{parent}' -> '{child}': frames must be named and differ")
        known_parent = self._parent_of.get(child)
        if known_parent is not None and known_parent != parent:
            raise BadDataError(
                f"frame '{child}' has two parents in TF ('{known_parent}' and '{parent}'); a TF tree gives each frame one"
            )
        edge = self._edges.get((parent, child))
        if edge is None:
            edge = self._edges[(parent, child)] = _Edge(static=transform.static)
            self._parent_of[child] = parent
            self._neighbours.setdefault(parent, set()).add(child)
            self._neighbours.setdefault(child, set()).add(parent)
        edge.add(transform.stamp_ns, transform.T_parent_child)
        if not transform.static and transform.stamp_ns > self._latest_ns:
            self._latest_ns = transform.stamp_ns
            if self._latest_ns - self._pruned_ns > self._cache_ns // 4:
                for e in self._edges.values():
                    e.prune(self._latest_ns - self._cache_ns)
                self._pruned_ns = self._latest_ns

    @property
    def frames(self) -> list[str]:
        return sorted(self._neighbours)

    def _path(self, a: str, b: str) -> list[str] | None:
        """Frames from ``a`` to ``b`` through the tree (breadth-first), or None if unconnected."""
        if a == b:
            return [a]
        previous: dict[str, str] = {a: a}
        queue = deque([a])
        while queue:
            here = queue.popleft()
            for nxt in self._neighbours.get(here, ()):
                if nxt not in previous:
                    previous[nxt] = here
                    if nxt == b:
                        path = [b]
                        while path[-1] != a:
                            path.append(previous[path[-1]])
                        return path[::-1]
                    queue.append(nxt)
        return None

    def lookup(self, a: str, b: str, stamp_ns: int) -> np.ndarray | None:
        """``T_a_b`` at ``stamp_ns``: maps points of frame ``b`` into frame ``a``."""
        a, b = a.lstrip("/"), b.lstrip("/")
        path = self._path(a, b)
        if path is None:
            return None
        T = np.eye(4)
        for here, nxt in zip(path, path[1:]):
            if (here, nxt) in self._edges:  # walking down: here is nxt's parent
                step = self._edges[(here, nxt)].at(stamp_ns, self._tolerance_ns)
            else:
                up = self._edges[(nxt, here)].at(stamp_ns, self._tolerance_ns)
                step = None if up is None else invert_pose(up)
            if step is None:
                return None
            T = T @ step
        return T
