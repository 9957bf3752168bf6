"""Which earlier keyframes look like a new one: descriptor voting through locality-sensitive hashing.

Every keyframe's descriptors are hashed into short binary words, in several tables: an ORB
descriptor's word is a fixed random choice of its bits, a SIFT descriptor's the signs of fixed
random projections. A new keyframe's descriptors vote for the keyframes whose descriptors fell in
the same words; the most voted are the places to verify geometrically. It is a bag of words whose
vocabulary needs no training, so it works on a log nobody prepared a vocabulary for (DBoW's
vocabularies are trained offline on other images).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

_HAMMING = 6  # cv2.NORM_HAMMING, without importing OpenCV for its constant


class PlaceIndex:
    """Keyframes' descriptors in ``tables`` hash tables of ``bits``-bit words."""

    def __init__(self, tables: int = 8, bits: int = 16, seed: int = 0) -> None:
        self.tables, self.bits = tables, bits
        self.rng = np.random.default_rng(seed)
        self._bit_choice: np.ndarray | None = None  # ORB: (tables, bits) positions among the descriptor's bits
        self._planes: np.ndarray | None = None  # SIFT: (width, tables * bits) random directions
        self._buckets: list[defaultdict[int, list[int]]] = [defaultdict(list) for _ in range(tables)]
        self._sizes: list[int] = []

    def __len__(self) -> int:
        return len(self._sizes)

    def words(self, descriptors: np.ndarray, norm: int) -> np.ndarray:
        """(N, tables) words of the descriptors."""
        if norm == _HAMMING:
            bits = np.unpackbits(descriptors, axis=1)
            if self._bit_choice is None:
                self._bit_choice = np.stack([self.rng.choice(bits.shape[1], self.bits, replace=False)
                                             for _ in range(self.tables)])
            chosen = bits[:, self._bit_choice]  # (N, tables, bits)
        else:
            if self._planes is None:
                self._planes = self.rng.standard_normal((descriptors.shape[1], self.tables * self.bits))
            centred = descriptors.astype(np.float64) - descriptors.mean(axis=1, keepdims=True)
            chosen = (centred @ self._planes > 0).reshape(len(descriptors), self.tables, self.bits)
        weights = (1 << np.arange(self.bits)).astype(np.int64)
        return (chosen.astype(np.int64) * weights).sum(axis=2)

    def add(self, descriptors: np.ndarray, norm: int) -> int:
        """Index a keyframe's descriptors; returns its number in the index."""
        number = len(self._sizes)
        for table, column in zip(self._buckets, self.words(descriptors, norm).T):
            for word in np.unique(column).tolist():
                table[word].append(number)
        self._sizes.append(len(descriptors))
        return number

    def most_alike(self, descriptors: np.ndarray, norm: int, before: int, count: int) -> list[tuple[int, float]]:
        """The ``count`` indexed keyframes numbered below ``before`` whose words the descriptors share
        most (votes over the square root of their descriptor count), best first."""
        if before <= 0 or not len(descriptors):
            return []
        votes = np.zeros(len(self._sizes))
        for table, column in zip(self._buckets, self.words(descriptors, norm).T):
            hits = [table[word] for word in np.unique(column).tolist() if word in table]
            if hits:
                votes += np.bincount(np.concatenate(hits), minlength=len(votes))
        scores = votes[:before] / np.sqrt(np.maximum(np.array(self._sizes[:before]), 1))
        best = np.argsort(-scores)[:count]
        return [(int(k), float(scores[k])) for k in best if scores[k] > 0]
