"""Candidate landmarks waiting outside the filter: probation for observations that are ambiguous.

An observation inside neither the gate of a known landmark nor clearly beyond every landmark may be
a near miss of a known one or a new landmark beside it. Putting it in the filter risks a duplicate,
dropping it loses a real landmark for good (it stays ambiguous as long as its neighbour is there).
So it waits here, as a point in the world frame: when enough later ambiguous observations agree
with it (Mahalanobis gate), it joins the map; if none comes within ``max_age`` frames, it expires.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)  # compared by identity: the buffer removes this very candidate
class Candidate:
    mean: np.ndarray
    covariance: np.ndarray
    hits: int
    last_frame: int
    refs: list[tuple[int, int]] = field(default_factory=list)  # (frame, observation) of each sighting, oldest first


class CandidateBuffer:
    """Candidates keyed by nothing: matched by position, promoted after ``needed`` consistent sightings."""

    def __init__(self, gate: float, needed: int, max_age: int) -> None:
        self.gate, self.needed, self.max_age = gate, needed, max_age
        self.items: list[Candidate] = []

    def offer(self, ref: tuple[int, int], mean: np.ndarray, covariance: np.ndarray) -> Candidate | None:
        """Add a world-frame sighting (``ref``: its frame and index there); returns the candidate (taken
        out of the buffer) once it has enough."""
        frame = ref[0]
        best, best_d2 = None, self.gate
        for candidate in self.items:
            d = mean - candidate.mean
            d2 = float(d @ np.linalg.solve(candidate.covariance + covariance, d))
            if d2 < best_d2:
                best, best_d2 = candidate, d2
        if best is None:
            best = Candidate(mean, covariance, 0, frame)
            self.items.append(best)
        else:  # fuse as independent estimates (they share the pose's error; good enough to decide)
            info_a, info_b = np.linalg.inv(best.covariance), np.linalg.inv(covariance)
            best.covariance = np.linalg.inv(info_a + info_b)
            best.mean = best.covariance @ (info_a @ best.mean + info_b @ mean)
        best.hits += 1
        best.last_frame = frame
        best.refs.append(ref)
        if best.hits >= self.needed:
            self.items.remove(best)
            return best
        return None

    def expire(self, frame: int) -> list[Candidate]:
        """Drop and return the candidates not seen for ``max_age`` frames."""
        old = [c for c in self.items if frame - c.last_frame > self.max_age]
        if old:
            self.items = [c for c in self.items if frame - c.last_frame <= self.max_age]
        return old
