"""The config root: one model per stage composed here; YAML files and ``--set key=value`` overrides.

Unknown keys are errors that name the key and list the valid ones; every field has a default and a
one-line description, which ``slamkit config`` prints as comments.
"""

from __future__ import annotations

from pathlib import Path
from collections.abc import Mapping
from typing import Any, TypeVar, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from backends.config import (BackendConfig, EkfConfig, FastSlamConfig, GraphConfig, NoBackendConfig, SeifConfig,
                             with_sensor_defaults)
from features.config import FeaturesConfig
from pipeline.errors import BadConfigError
from pipeline.mapping.config import MappingConfig
from pipeline.odometry.config import OdometryConfig
from pipeline.output_config import OutputConfig
from pipeline.sources.config import SourceConfig
from pipeline.types import SensorKind

M = TypeVar("M", bound=BaseModel)


class SlamkitConfig(BaseModel):
    """Everything a run can be told, one section per stage."""

    model_config = ConfigDict(extra="forbid")

    source: SourceConfig = Field(default_factory=SourceConfig, description="Reading the log")
    odometry: OdometryConfig = Field(default_factory=OdometryConfig, description="Scan-matching odometry")
    features: FeaturesConfig = Field(default_factory=FeaturesConfig, description="Landmark extraction")
    backend: BackendConfig = Field(default_factory=NoBackendConfig,
                                   description="The estimator, by kind: none, ekf, graph, fastslam or seif (--backend KIND)")
    mapping: MappingConfig = Field(default_factory=MappingConfig, description="Point-cloud map and occupancy grid")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Which files the run folder gets")


def _field_model(model: Any, name: str) -> Any:
    """What field ``name`` of ``model`` holds: a model, the list of a union's models, or None (a value)."""
    if not (isinstance(model, type) and issubclass(model, BaseModel)) or name not in model.model_fields:
        return None
    annotation = model.model_fields[name].annotation
    members = [m for m in get_args(annotation) if isinstance(m, type) and issubclass(m, BaseModel)]
    if members:
        return members
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def _describe(error: Mapping[str, Any], model: type[BaseModel]) -> str:
    """One line for one validation error: the dotted key, and for an unknown key the valid ones
    (for ``backend``, those of the chosen kind: pydantic's location names the union member by it)."""
    section: Any = model
    parent: Any = model
    parts: list[str] = []
    for part in (str(p) for p in error["loc"]):
        if isinstance(section, list):  # the member of a union, named by its kind
            section = next((m for m in section if m.model_fields["kind"].default == part), None)
            continue
        parts.append(part)
        parent, section = section, _field_model(section, part)
    key = ".".join(parts)
    if error["type"] == "extra_forbidden" and isinstance(parent, type) and issubclass(parent, BaseModel):
        kind = parent.model_fields.get("kind")
        where = "" if kind is None else f" of backend {kind.default}" + (
            " (choose a backend first: --backend ekf, graph or fastslam)" if kind.default == "none" else "")
        return f"unknown key '{key}'{where} (valid keys here: {', '.join(parent.model_fields)})"
    if error["type"] == "union_tag_invalid":
        tag = error.get("ctx", {}).get("tag", "?")
        return f"'{key}.kind' is {tag!r}: available backends: none, ekf, graph, fastslam (--backend)"
    return f"'{key}': {error['msg']}"


def build_config(data: dict[str, Any], origin: str, model: type[M]) -> M:
    """Validate a nested dict into ``model``; errors name ``origin`` and each bad key."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(_describe(e, model) for e in exc.errors())
        raise BadConfigError(f"{origin}: {problems}; `slamkit config` prints every key with its default") from exc


def _parse_override(item: str) -> tuple[list[str], Any]:
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise BadConfigError(f"--set '{item}': expected key=value, e.g. --set source.primary_topic=/lidar/points")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


def load_config(
    path: str | Path | None = None, overrides: list[str] | None = None, model: type[M] = SlamkitConfig,  # type: ignore[assignment]
    backend: str | None = None,
) -> M:
    """A config of ``model`` (the run's root by default): defaults, then the YAML file, then each
    ``key=value`` override; ``backend`` (``--backend``) sets ``backend.kind`` last."""
    data: dict[str, Any] = {}
    origin = "defaults"
    if path is not None:
        path = Path(path)
        origin = str(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except FileNotFoundError as exc:
            raise BadConfigError(f"{path}: config file not found") from exc
        except IsADirectoryError as exc:
            raise BadConfigError(f"{path} is a folder; give a YAML config file (e.g. a run folder's config.yaml)") from exc
        except yaml.YAMLError as exc:
            raise BadConfigError(f"{path}: not valid YAML: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise BadConfigError(f"{path}: not UTF-8 text (byte {exc.start}); give a YAML config file") from exc
        if loaded is not None and not isinstance(loaded, dict):
            raise BadConfigError(f"{path}: the config must be a mapping of sections, got {type(loaded).__name__}")
        data = loaded or {}
    for item in overrides or []:
        keys, value = _parse_override(item)
        node = data
        for part in keys[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise BadConfigError(f"--set {item}: '{part}' is a value, not a section")
            node = child
        node[keys[-1]] = value
        origin = f"{origin} with --set overrides" if "--set" not in origin else origin
    if backend is not None:
        data.setdefault("backend", {})["kind"] = backend
    if model is SlamkitConfig and isinstance(data.get("backend"), dict):
        data["backend"].setdefault("kind", "none")  # keys of another backend are then named as such
    return build_config(data, origin, model)


def resolve(config: SlamkitConfig, kind: SensorKind) -> SlamkitConfig:
    """The config with every default that depends on the log's sensor made explicit, once, before
    the run: what the run folder's config.yaml then holds is exactly what ran (and re-runs the same).

    The estimator's correspondence (auto: the log's ids for a landmark log, the odometry's tracks for a
    camera, else unknown), its view and control scale for a spinning LiDAR and its control scale for
    a camera (``backends.config.with_sensor_defaults``), and KISS-ICP's voxel size (max_range / 100
    unless given).
    """
    backend = config.backend
    if isinstance(backend, EkfConfig | GraphConfig | FastSlamConfig | SeifConfig):
        if backend.association == "auto":
            known = kind in (SensorKind.LANDMARKS, SensorKind.CAMERA)  # a camera's ids: its odometry's tracks
            backend = backend.model_copy(update={"association": "known" if known else "unknown"})
        backend = with_sensor_defaults(backend, kind is SensorKind.LIDAR, config.features.poles.max_range_m,
                                       camera=kind is SensorKind.CAMERA)
    odometry = config.odometry
    if odometry.voxel_size_m is None:
        odometry = odometry.model_copy(update={"voxel_size_m": odometry.max_range_m / 100.0})
    return config.model_copy(update={"backend": backend, "odometry": odometry})


def config_as_yaml(config: BaseModel, with_descriptions: bool = True) -> str:
    """YAML of a config; with descriptions, each key is preceded by its one-line description."""
    lines: list[str] = []

    def emit(model: BaseModel, indent: int) -> None:
        for name, info in type(model).model_fields.items():
            value = getattr(model, name)
            pad = "  " * indent
            if with_descriptions and info.description:
                lines.append(f"{pad}# {info.description}")
            if isinstance(value, BaseModel):
                lines.append(f"{pad}{name}:")
                emit(value, indent + 1)
            elif isinstance(value, tuple | list) and value and all(isinstance(v, int | float) for v in value):
                lines.append(f"{pad}{name}: [{', '.join(str(v) for v in value)}]")
            else:
                if isinstance(value, Path):
                    value = str(value)
                dumped = yaml.safe_dump({name: value}, default_flow_style=True, sort_keys=False).strip()
                lines.append(f"{pad}{dumped[1:-1] if dumped.startswith('{') else dumped}")

    emit(config, 0)
    return "\n".join(lines) + "\n"
