"""Precision, recall and honesty of R for an extractor, against the true landmarks of a simulated log.

A detection is right when a true landmark lies within ``max_distance`` of it (in the base frame,
through the ground-truth pose); recall counts the true landmarks the sensor could see in that frame
(the extractor says which: occluded or too sparse ones are not held against it). The normalized
errors L^-1 (z - truth), with R = L L^T, have unit variance per axis when R is honest; their mean
along and across the line of sight is a bias R cannot hold (a fit that puts far trunks near).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.types import LandmarkObservation


@dataclass
class Score:
    max_distance: float = 0.3
    frames: int = 0  # frames scored
    detections: int = 0
    right: int = 0
    visible: int = 0
    found: int = 0
    errors: list[np.ndarray] = field(default_factory=list)
    normalized: list[np.ndarray] = field(default_factory=list)
    sight_errors: list[np.ndarray] = field(default_factory=list)  # along and across the line of sight

    def add(self, observations: list[LandmarkObservation], truth_xy: np.ndarray, visible: np.ndarray) -> None:
        """One frame: the detections, the true landmarks in its base frame and which of them were visible."""
        self.frames += 1
        self.detections += len(observations)
        self.visible += int(visible.sum())
        if len(truth_xy) == 0:
            return
        found = np.zeros(len(truth_xy), dtype=bool)
        for obs in observations:
            distance = np.linalg.norm(truth_xy - obs.z, axis=1)
            j = int(distance.argmin())
            if distance[j] <= self.max_distance:
                self.right += 1
                found[j] = True
                error = obs.z - truth_xy[j]
                self.errors.append(error)
                ray = truth_xy[j] / max(float(np.linalg.norm(truth_xy[j])), 1e-9)
                self.sight_errors.append(np.array([error @ ray, ray[0] * error[1] - ray[1] * error[0]]))
                self.normalized.append(np.linalg.solve(np.linalg.cholesky(obs.R), error))
        self.found += int((found & visible).sum())

    def summary(self) -> dict:
        errors, normalized = np.array(self.errors).reshape(-1, 2), np.array(self.normalized).reshape(-1, 2)
        out = {"detections": self.detections, "precision": self.right / max(self.detections, 1),
               "recall": self.found / max(self.visible, 1), "visible_landmarks": self.visible,
               "max_distance_m": self.max_distance}
        if len(errors):
            out.update({"error_rms_m": float(np.sqrt((errors ** 2).sum(axis=1).mean())),
                        "error_mean_along_across_m": np.mean(self.sight_errors, axis=0).tolist(),
                        "normalized_error_variance": normalized.var(axis=0).tolist()})
        return out
