"""The table of extractors: name -> (class, config model). ``features.extractors`` names the rows
a run uses, and ``FeaturesConfig`` holds one section per row, so ``--set features.poles.max_range_m=25``
reaches the right one."""

from __future__ import annotations

from pydantic import BaseModel

from features.planes import PlaneConfig, PlaneExtractor
from features.poles import PoleConfig, PoleExtractor
from features.scan2d import (CornerConfig, CornerExtractor, LineConfig, LineExtractor, MinimaConfig, MinimaExtractor,
                             SliceConfig, SliceExtractor)
from features.visual import OrbExtractor, SiftExtractor
from pipeline.vision.config import VisualConfig
from pipeline.errors import BadConfigError
from pipeline.stages import FeatureExtractor

EXTRACTORS: dict[str, tuple[type, type[BaseModel]]] = {
    "poles": (PoleExtractor, PoleConfig),
    "lines": (LineExtractor, LineConfig),
    "corners": (CornerExtractor, CornerConfig),
    "minima": (MinimaExtractor, MinimaConfig),
    "slice": (SliceExtractor, SliceConfig),
    "planes": (PlaneExtractor, PlaneConfig),
    "orb": (OrbExtractor, VisualConfig),
    "sift": (SiftExtractor, VisualConfig),
}


def build_extractors(names: list[str], configs: BaseModel) -> list[FeatureExtractor]:
    """The named extractors, each with its section of ``configs`` (a ``FeaturesConfig``)."""
    unknown = [n for n in names if n not in EXTRACTORS]
    if unknown:
        raise BadConfigError(f"features.extractors: unknown extractor(s) {', '.join(unknown)}; "
                             f"available: {', '.join(sorted(EXTRACTORS))}")
    return [EXTRACTORS[name][0](getattr(configs, name)) for name in names]
