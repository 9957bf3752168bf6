"""Every FastSLAM particle's landmark map, shared between particles until one of them writes.

Each map is a row of chunk ids; a chunk holds ``chunk`` landmarks (2D mean, 2x2 covariance,
existence log-odds, sightings). Resampling copies the rows of chunk ids, not the landmarks, and a
particle that updates a landmark in a chunk it shares first gets its own copy of that chunk (copy
on write): a resample costs O(particles x chunks) integers instead of O(particles x landmarks)
Gaussians, and an update copies one chunk. Montemerlo et al. share maps through a balanced tree;
the chunk table is the same idea flattened for numpy (written here: no library offers it).
Slot j of a particle's map is its j-th landmark for good; a removed landmark keeps its slot, dead.
"""

from __future__ import annotations

import numpy as np

_EMPTY = 0  # chunk 0 is never written: every unallocated column points at it
DEAD = -np.inf  # the existence of a removed landmark (and of empty slots)


class ParticleMaps:
    """The landmark maps of ``particles`` particles, in shared chunks of ``chunk`` landmarks."""

    def __init__(self, particles: int, chunk: int = 16, capacity: int = 64) -> None:
        self.chunk = chunk
        self.table = np.zeros((particles, 0), dtype=np.int64)  # chunk id of each particle's column
        self.counts = np.zeros(particles, dtype=np.int64)  # slots used per particle
        self.means = np.zeros((capacity, chunk, 2))
        self.covariances = np.zeros((capacity, chunk, 2, 2))
        self.existence = np.full((capacity, chunk), DEAD)
        self.sightings = np.zeros((capacity, chunk), dtype=np.int64)
        self.references = np.zeros(capacity, dtype=np.int64)
        self._free = list(range(capacity - 1, 0, -1))

    @property
    def particles(self) -> int:
        return len(self.counts)

    @property
    def chunks_in_use(self) -> int:
        return int(np.count_nonzero(self.references))

    def slots(self) -> int:
        """The widest map's slot count (every particle's map is read as this many slots)."""
        return self.table.shape[1] * self.chunk

    def gather(self, particles: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Means (n, 2), covariances (n, 2, 2) and existence (n,) of one slot of each listed particle."""
        c, s = self.table[particles, slots // self.chunk], slots % self.chunk
        return self.means[c, s], self.covariances[c, s], self.existence[c, s]

    def all_landmarks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every particle's every slot: means (P, S, 2), covariances (P, S, 2, 2), existence (P, S)."""
        P, S = self.particles, self.slots()
        t = self.table
        return (self.means[t].reshape(P, S, 2), self.covariances[t].reshape(P, S, 2, 2),
                self.existence[t].reshape(P, S))

    def sightings_of(self, particle: int) -> np.ndarray:
        return self.sightings[self.table[particle]].reshape(-1)[: self.counts[particle]]

    def sightings_at(self, particles: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """The sightings of one slot of each listed particle."""
        return self.sightings[self.table[particles, slots // self.chunk], slots % self.chunk]

    def write(self, particles: np.ndarray, slots: np.ndarray, means: np.ndarray | None = None,
              covariances: np.ndarray | None = None, existence: np.ndarray | None = None,
              sightings: np.ndarray | None = None) -> None:
        """Set the listed (particle, slot) pairs (each pair at most once), copying shared chunks first."""
        if len(particles) == 0:
            return
        columns = slots // self.chunk
        c = self._owned(particles, columns)
        s = slots % self.chunk
        if means is not None:
            self.means[c, s] = means
        if covariances is not None:
            self.covariances[c, s] = covariances
        if existence is not None:
            self.existence[c, s] = existence
        if sightings is not None:
            self.sightings[c, s] = sightings

    def add(self, particles: np.ndarray, means: np.ndarray, covariances: np.ndarray, existence: float) -> np.ndarray:
        """A new landmark in each listed particle's map (each at most once); the slots it took."""
        slots = self.counts[particles].copy()
        needed = int(slots.max()) // self.chunk + 1 if len(slots) else 0
        if needed > self.table.shape[1]:
            widened = np.full((self.particles, needed), _EMPTY, dtype=np.int64)
            widened[:, : self.table.shape[1]] = self.table
            self.table = widened
        self.write(particles, slots, means, covariances, np.full(len(particles), existence),
                   np.ones(len(particles), dtype=np.int64))
        self.counts[particles] += 1
        return slots

    def resample(self, parents: np.ndarray) -> None:
        """The particles become copies of ``parents``: rows of chunk ids copied, references recounted."""
        self.table = self.table[parents]
        self.counts = self.counts[parents]
        self.references[:] = 0
        np.add.at(self.references, self.table.reshape(-1), 1)
        self.references[_EMPTY] = 0
        in_free = set(self._free)
        self._free.extend(int(c) for c in np.flatnonzero(self.references == 0) if c != _EMPTY and c not in in_free)

    def _owned(self, particles: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """The chunk ids of the given (particle, column) pairs after giving each particle its own copy
        where it shares (a pair listed twice gets one copy)."""
        pairs, inverse = np.unique(particles * self.table.shape[1] + columns, return_inverse=True)
        return self._owned_unique(pairs // self.table.shape[1], pairs % self.table.shape[1])[inverse.reshape(-1)]

    def _owned_unique(self, particles: np.ndarray, columns: np.ndarray) -> np.ndarray:
        c = self.table[particles, columns]
        shared = (c == _EMPTY) | (self.references[c] > 1)
        if not np.any(shared):
            return c
        old = c[shared]
        new = self._allocate(len(old))
        self.means[new], self.covariances[new] = self.means[old], self.covariances[old]
        self.existence[new], self.sightings[new] = self.existence[old], self.sightings[old]
        np.subtract.at(self.references, old, 1)
        self.references[_EMPTY] = 0
        self.references[new] = 1
        self._free.extend(int(o) for o in np.unique(old) if o != _EMPTY and self.references[o] == 0)
        self.table[particles[shared], columns[shared]] = new
        c = c.copy()
        c[shared] = new
        return c

    def _allocate(self, n: int) -> np.ndarray:
        while len(self._free) < n:
            self._grow()
        taken = [self._free.pop() for _ in range(n)]
        return np.array(taken, dtype=np.int64)

    def _grow(self) -> None:
        capacity = len(self.references)
        grown = capacity * 2
        self.means = np.concatenate((self.means, np.zeros((capacity, self.chunk, 2))))
        self.covariances = np.concatenate((self.covariances, np.zeros((capacity, self.chunk, 2, 2))))
        self.existence = np.concatenate((self.existence, np.full((capacity, self.chunk), DEAD)))
        self.sightings = np.concatenate((self.sightings, np.zeros((capacity, self.chunk), dtype=np.int64)))
        self.references = np.concatenate((self.references, np.zeros(capacity, dtype=np.int64)))
        self._free.extend(range(grown - 1, capacity - 1, -1))
