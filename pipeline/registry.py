"""The tables the runner builds its stages from: odometry by the log's sensor, estimators by
``backend.kind``. Each row names its class (or builder) and config model; ``build_stages``
checks the whole combination before a run folder exists.

The backends, odometry classes and feature extractors are imported when chosen: gtsam costs a second
of start-up, the camera's odometry and extractors (OpenCV, scipy.optimize) a sixth, which a LiDAR run
need not pay.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import BaseModel

from backends.config import EkfConfig, FastSlamConfig, GraphConfig, NoBackendConfig, SeifConfig
from pipeline.config import SlamkitConfig
from pipeline.errors import BadConfigError
from pipeline.odometry.config import LaserMatcherConfig, OdometryConfig, VisualOdometryConfig
from pipeline.stages import Estimator, Odometry, Source
from pipeline.types import SensorKind

if TYPE_CHECKING:
    from pipeline.feature_stage import FeatureStage

# sensor -> (odometry class as "module:name", config model, the section of the run config it reads)
ODOMETRY: dict[SensorKind, tuple[str, type[BaseModel] | None, Callable[[SlamkitConfig], object]]] = {
    SensorKind.LIDAR: ("pipeline.odometry.kiss:KissOdometry", OdometryConfig, lambda c: c.odometry),
    SensorKind.SCAN: ("pipeline.odometry.laser:LaserOdometry", LaserMatcherConfig, lambda c: c.odometry.laser),
    SensorKind.LANDMARKS: ("pipeline.odometry.controls:ControlIntegrator", None, lambda c: None),
    SensorKind.CAMERA: ("pipeline.odometry.visual:VisualOdometry", VisualOdometryConfig, lambda c: c.odometry.visual),
}
_LEAN_ODOMETRY = "pipeline.odometry.lean:LeanKissOdometry"


def odometry_class(path: str) -> type:
    """The odometry class a row of ODOMETRY names, imported now."""
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def _banked(backend: EkfConfig | SeifConfig, known: bool, kind: SensorKind) -> bool:
    """Whether the estimator runs as a noise bank (backends.noise_bank): asked for, or by default on a
    landmark log whose ids are hidden, where the noise it states decides the association."""
    mode = backend.adaptive.mode
    if mode == "bank" and known:
        raise BadConfigError("backend.adaptive.mode=bank runs filters over hidden ids (backend.association=unknown), "
                             "not known ids: use auto or report")
    return mode == "bank" or (mode == "auto" and not known and kind is SensorKind.LANDMARKS)


def _ekf(config: SlamkitConfig, kind: SensorKind) -> Estimator:
    backend = config.backend
    assert isinstance(backend, EkfConfig)
    known = backend.association == "known"
    if kind is SensorKind.CAMERA:
        if backend.map is not None or backend.submaps.enabled:
            raise BadConfigError("a camera log's EKF maps its own points in a bounded local map: backend.map and "
                                 "backend.submaps are for landmark logs and the poles and corners of LiDAR and laser logs")
        from backends.visual_ekf import VisualEkfBackend

        return VisualEkfBackend(backend, known_correspondence=known)
    if backend.adaptive.mode == "bank" and (backend.map is not None or backend.submaps.enabled):
        raise BadConfigError("backend.adaptive.mode=bank runs EKF-SLAM filters over hidden ids, not localization or "
                             "submaps: use auto or report")
    if backend.map is not None:
        from backends.ekf_localization import EkfLocalizationBackend, read_landmark_map

        if backend.submaps.enabled:
            raise BadConfigError("backend.map localizes on a given map; backend.submaps.enabled=true builds one: choose one")
        return EkfLocalizationBackend(backend, read_landmark_map(Path(backend.map)), known)
    if backend.submaps.enabled:
        from backends.submaps import SubmapEkfBackend

        return SubmapEkfBackend(backend, known_correspondence=known)
    if _banked(backend, known, kind):
        from backends.noise_bank import NoiseBankBackend

        return NoiseBankBackend(backend, known_correspondence=known)
    from backends.ekf_backend import EkfSlamBackend

    return EkfSlamBackend(backend, known_correspondence=known)


def _graph(config: SlamkitConfig, kind: SensorKind) -> Estimator:
    backend = config.backend
    assert isinstance(backend, GraphConfig)
    if kind is SensorKind.LIDAR:
        from backends.lidar_graph import LidarGraphBackend

        return LidarGraphBackend(backend)
    if kind is SensorKind.SCAN:
        from backends.laser_graph import LaserGraphBackend

        return LaserGraphBackend(backend)
    if kind is SensorKind.CAMERA:
        from backends.visual_graph import VisualGraphBackend

        return VisualGraphBackend(backend)
    from backends.graph_backend import GraphSlamBackend

    return GraphSlamBackend(backend, known_correspondence=backend.association == "known")


def _fastslam(config: SlamkitConfig, kind: SensorKind) -> Estimator:
    backend = config.backend
    assert isinstance(backend, FastSlamConfig)
    from backends.fastslam import FastSlamBackend

    return FastSlamBackend(backend, known_correspondence=backend.association == "known")


def _seif(config: SlamkitConfig, kind: SensorKind) -> Estimator:
    backend = config.backend
    assert isinstance(backend, SeifConfig)
    known = backend.association == "known"
    if _banked(backend, known, kind):
        from backends.noise_bank import NoiseBankBackend

        return NoiseBankBackend(backend, known_correspondence=known)
    from backends.seif import SeifBackend

    return SeifBackend(backend, known_correspondence=known)


@dataclass(frozen=True)
class BackendRow:
    """One estimator: how to build it, its config model, the logs it runs on and why not others."""

    build: Callable[[SlamkitConfig, SensorKind], Estimator] | None
    model: type[BaseModel]
    kinds: tuple[SensorKind, ...]
    elsewhere: str = ""  # what to do on a log it does not run


BACKENDS: dict[str, BackendRow] = {
    "none": BackendRow(None, NoBackendConfig, tuple(SensorKind)),
    "ekf": BackendRow(_ekf, EkfConfig, tuple(SensorKind)),
    "fastslam": BackendRow(_fastslam, FastSlamConfig, (SensorKind.LIDAR, SensorKind.SCAN, SensorKind.LANDMARKS),
                           "FastSLAM needs landmark observations (a landmark log, or poles and corners extracted "
                           "from LiDAR and 2D laser logs; a camera's points are mapped by --backend ekf or graph): use "
                           "--backend ekf, graph or none"),
    "graph": BackendRow(_graph, GraphConfig, tuple(SensorKind)),
    "seif": BackendRow(_seif, SeifConfig, (SensorKind.LIDAR, SensorKind.SCAN, SensorKind.LANDMARKS),
                       "the SEIF needs landmark observations (a landmark log, or poles and corners extracted from LiDAR "
                       "and 2D laser logs; a camera's points are mapped by --backend ekf or graph): use --backend ekf, "
                       "graph or none"),
}


@dataclass
class Stages:
    """A run's stages, built and checked: the source, odometry, features (when the estimator maps
    landmarks of the sensor's frames) and the estimator (None: the odometry is the estimate)."""

    source: Source
    odometry: Odometry
    features: FeatureStage | None
    estimator: Estimator | None


def build_stages(config: SlamkitConfig, source: Source) -> Stages:
    """Every stage for ``source`` under a resolved ``config``; a combination that cannot run is a
    BadConfigError here, before anything is written."""
    kind, backend = source.kind, config.backend.kind
    row = BACKENDS[backend]
    if kind not in row.kinds:
        raise BadConfigError(f"--backend {backend}: {source.primary_topic} is a {kind.value} topic; {row.elsewhere}")
    odometry_path, _, section = ODOMETRY[kind]
    if kind is SensorKind.LIDAR and config.odometry.profile == "lean":
        if row.build is not None:
            raise BadConfigError(f"odometry.profile=lean reports poses without the step covariance --backend {backend} "
                                 "weighs: use --backend none with it, or the robust profile (the default)")
        odometry_path = _LEAN_ODOMETRY
    odometry = odometry_class(odometry_path)(section(config))
    estimator = None if row.build is None else row.build(config, kind)
    filters = EkfConfig | FastSlamConfig | SeifConfig
    observes = (kind in (SensorKind.LIDAR, SensorKind.SCAN) and isinstance(config.backend, filters)) or (
        kind is SensorKind.LIDAR and isinstance(config.backend, GraphConfig) and config.backend.loop.landmarks)
    if not observes:
        return Stages(source, odometry, None, estimator)
    from pipeline.feature_stage import FeatureStage

    return Stages(source, odometry, FeatureStage(config.features), estimator)
