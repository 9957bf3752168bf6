"""A batch plan: logs x config files x backends x a grid of settings, expanded into named runs.

Each run's config is built and validated as ``slamkit run`` builds it, before anything runs, and
the run is named by its log and a short hash of that config, so a rerun of the same plan finds
the runs it completed already.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field

from pipeline.config import SlamkitConfig, build_config, load_config
from pipeline.errors import BadConfigError


Backend = Literal["none", "ekf", "graph"]


def _every_log_odometry() -> list[Backend]:
    return ["none"]


def _defaults_only() -> list[str | None]:
    return [None]


class BatchPlan(BaseModel):
    """What ``slamkit batch PLAN.yaml`` runs; paths are relative to the plan file's folder."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    logs: list[str] = Field(min_length=1, description="Log files or glob patterns (runs/*.mcap)")
    backends: list[Backend] = Field(default_factory=_every_log_odometry, description="Estimators, each run with every log")
    configs: list[str | None] = Field(default_factory=_defaults_only,
                                      description="Config files (null: the defaults), each run with every log")
    grid: dict[str, list[Any]] = Field(
        default_factory=dict, description="Keys swept over their values, every combination: {odometry.voxel_size_m: [0.5, 1]}")
    overrides: dict[str, Any] = Field(default_factory=dict, alias="set",
                                      description="Keys set in every run: {mapping.enabled: false}")
    truth: dict[str, str] = Field(
        default_factory=dict, description="Reference trajectory (TUM) per log, by its file name, for logs that carry none")


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: what it reads, how it is configured, and its folder's name."""

    name: str
    log: Path
    backend: str
    config_file: Path | None
    overrides: tuple[str, ...]
    changed: dict[str, Any] = field(hash=False)  # what sets this run apart: backend, config file, grid values
    truth: Path | None = None

    def config(self) -> SlamkitConfig:
        return load_config(self.config_file, list(self.overrides), backend=self.backend)


def read_plan(path: Path) -> BatchPlan:
    """The plan in ``path``; errors name the file and the key."""
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError as exc:
        raise BadConfigError(f"{path}: no such batch plan") from exc
    except yaml.YAMLError as exc:
        raise BadConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise BadConfigError(f"{path}: a batch plan is a mapping with logs, backends, configs, grid, set, truth")
    return build_config(data, str(path), BatchPlan)


def _logs(plan: BatchPlan, base: Path) -> list[Path]:
    found: list[Path] = []
    for pattern in plan.logs:
        full = pattern if Path(pattern).is_absolute() else str(base / pattern)
        matches = sorted(Path(p) for p in glob.glob(full)) if glob.has_magic(full) else [Path(full)]
        if not matches or not all(m.exists() for m in matches):
            raise BadConfigError(f"logs: {pattern} matches no file (paths are relative to the plan's folder {base})")
        found += [m for m in matches if m not in found]
    return found


def _value(value: Any) -> str:
    """A value as ``--set`` reads it (YAML, of which JSON is a subset)."""
    return json.dumps(value)


def expand(plan: BatchPlan, base: Path) -> list[RunSpec]:
    """Every run of the plan, each config built and validated now (errors name the run)."""
    keys = list(plan.grid)
    fixed = tuple(f"{k}={_value(v)}" for k, v in plan.overrides.items())
    specs: list[RunSpec] = []
    for log in _logs(plan, base):
        truth = plan.truth.get(log.name)
        for config_file, backend in itertools.product(plan.configs, plan.backends):
            config_path = None if config_file is None else (base / config_file)
            for values in itertools.product(*(plan.grid[k] for k in keys)):
                overrides = fixed + tuple(f"{k}={_value(v)}" for k, v in zip(keys, values))
                changed: dict[str, Any] = {"backend": backend, **dict(zip(keys, values))}
                if len(plan.configs) > 1:
                    changed["config"] = config_file
                spec = RunSpec("", log, backend, config_path, overrides, changed, None if truth is None else base / truth)
                specs.append(_named(spec))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise BadConfigError("batch plan: two runs would share a folder (logs of one file name in different folders, "
                             "or the same settings twice); give each log its own name")
    return specs


def _named(spec: RunSpec) -> RunSpec:
    try:
        config = spec.config()
    except BadConfigError as exc:
        raise BadConfigError(f"batch run of {spec.log.name} with {', '.join(spec.overrides) or 'the defaults'} "
                             f"(backend {spec.backend}): {exc}") from exc
    digest = hashlib.sha256(config.model_dump_json().encode()).hexdigest()[:8]
    return RunSpec(f"{spec.log.stem}-{digest}", spec.log, spec.backend, spec.config_file, spec.overrides, spec.changed,
                   spec.truth)
