"""The config root: one model per stage composed here; YAML files and ``--set key=value`` overrides.

Unknown keys are errors that name the key and list the valid ones; every field has a default and a
one-line description, which ``slamkit config`` prints as comments.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from backends.config import BackendConfig
from features.config import FeaturesConfig
from pipeline.errors import BadConfigError
from pipeline.mapping.config import MappingConfig
from pipeline.odometry.config import OdometryConfig
from pipeline.output_config import OutputConfig
from pipeline.sources.config import SourceConfig

M = TypeVar("M", bound=BaseModel)


class SlamkitConfig(BaseModel):
    """Everything a run can be told, one section per stage."""

    model_config = ConfigDict(extra="forbid")

    source: SourceConfig = Field(default_factory=SourceConfig, description="Reading the log")
    odometry: OdometryConfig = Field(default_factory=OdometryConfig, description="Scan-matching odometry")
    features: FeaturesConfig = Field(default_factory=FeaturesConfig, description="Landmark extraction")
    backend: BackendConfig = Field(default_factory=BackendConfig, description="The estimator (EKF-SLAM)")
    mapping: MappingConfig = Field(default_factory=MappingConfig, description="Point-cloud map and occupancy grid")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Which files the run folder gets")


def _describe(error: dict[str, Any], model: type[BaseModel]) -> str:
    key = ".".join(str(p) for p in error["loc"])
    if error["type"] == "extra_forbidden":
        section: Any = model
        for part in error["loc"][:-1]:
            section = section.model_fields[part].annotation
        valid = ", ".join(section.model_fields)
        return f"unknown key '{key}' (valid keys here: {valid})"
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
    path: str | Path | None = None, overrides: list[str] | None = None, model: type[M] = SlamkitConfig  # type: ignore[assignment]
) -> M:
    """A config of ``model`` (the run's root by default): defaults, then the YAML file, then each
    ``key=value`` override."""
    data: dict[str, Any] = {}
    origin = "defaults"
    if path is not None:
        path = Path(path)
        origin = str(path)
        try:
            loaded = yaml.safe_load(path.read_text())
        except FileNotFoundError as exc:
            raise BadConfigError(f"{path}: config file not found") from exc
        except yaml.YAMLError as exc:
            raise BadConfigError(f"{path}: not valid YAML: {exc}") from exc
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
    return build_config(data, origin, model)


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
