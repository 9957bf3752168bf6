"""The true landmarks a simulated log carries (attachment ``landmarks.json``, schema ``slamkit.landmarks/1``)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from pipeline.errors import BadLogError

SCHEMA = "slamkit.landmarks/1"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrueLandmarks:
    """Landmarks in the ground truth's frame: ids, kinds, positions (N, 3), radii (N,)."""

    ids: np.ndarray
    kinds: list[str]
    positions: np.ndarray
    radii: np.ndarray

    def in_base(self, T_world_base: np.ndarray) -> np.ndarray:
        """Positions (N, 3) in the base frame of a ground-truth pose."""
        return (self.positions - T_world_base[:3, 3]) @ T_world_base[:3, :3]


def read_true_landmarks(path: str | Path) -> TrueLandmarks | None:
    """The log's true landmarks, or None when it has none (a real recording, or a log that is not
    MCAP: only the simulator attaches them)."""
    path = Path(path)
    if path.suffix.lower() != ".mcap":
        return None
    try:
        with open(path, "rb") as stream:
            for attachment in make_reader(stream).iter_attachments():
                if attachment.name == "landmarks.json":
                    data = json.loads(attachment.data)
                    break
            else:
                return None
    except (McapError, OSError, ValueError) as exc:  # a truncated log loses its attachments first: go on without
        log.warning("%s: the true landmarks (attachment landmarks.json) cannot be read (%s); the log is truncated or "
                    "damaged at its end: the run goes on without scoring the map against them", path, exc)
        return None
    if data.get("schema") != SCHEMA:
        raise BadLogError(f"{path}: landmarks.json has schema {data.get('schema')!r}, expected {SCHEMA!r}")
    try:
        items = data["landmarks"]
        return TrueLandmarks(np.array([i["id"] for i in items], dtype=np.int64), [str(i["kind"]) for i in items],
                             np.array([i["position"] for i in items], dtype=np.float64).reshape(-1, 3),
                             np.array([i.get("radius", 0.0) for i in items], dtype=np.float64))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BadLogError(f"{path}: the landmarks.json attachment is damaged ({type(exc).__name__}: {exc}); each landmark "
                          "needs id, kind, position and radius") from exc
