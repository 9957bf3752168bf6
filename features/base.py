"""The one interface of every extractor and the registry that names them.

An extractor turns a SensorFrame into landmark observations in the base frame (z, R, signature).
Each has its own pydantic config model; ``FeaturesConfig`` composes them with the list of the
extractors a run uses, so ``--set features.poles.max_range_m=25`` reaches the right one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from pydantic import BaseModel

from pipeline.errors import BadConfigError
from pipeline.types import LandmarkObservation, SensorFrame, SensorKind


class Extractor(Protocol):
    """A SensorFrame in, observations in the base frame out."""

    name: str
    kinds: tuple[SensorKind, ...]  # the frames it can read
    point_landmarks: bool  # its observations are fixed points an estimator can map (lines' are not)

    def extract(self, frame: SensorFrame) -> list[LandmarkObservation]: ...


REGISTRY: dict[str, Callable[[BaseModel], Extractor]] = {}


def register(name: str) -> Callable[[type], type]:
    """Class decorator: make an extractor available under ``name``."""

    def add(cls: type) -> type:
        REGISTRY[name] = cls
        return cls

    return add


def build_extractors(names: list[str], configs: BaseModel) -> list[Extractor]:
    """The named extractors, each with its section of ``configs``."""
    import features.planes  # noqa: F401  (registers itself)
    import features.poles  # noqa: F401
    import features.scan2d  # noqa: F401
    import features.visual  # noqa: F401

    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise BadConfigError(f"features.extractors: unknown extractor(s) {', '.join(unknown)}; "
                             f"available: {', '.join(sorted(REGISTRY))}")
    return [REGISTRY[name](getattr(configs, name)) for name in names]
