"""A batch from its plan to its table: expand the plan, skip the runs completed already, run the
rest (local pool or Ray), and write the comparison."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.batch.execute import OK, Outcome, completed, run_locally, run_on_ray
from pipeline.batch.plan import RunSpec, expand, read_plan
from pipeline.batch.table import rows, write_plots, write_tables
from pipeline.errors import BadConfigError
from pipeline.outputs import write_json

INDEX = "runs.json"
Progress = Callable[[Outcome, int, int], None]  # (the run that ended, runs ended, runs to do)


@dataclass
class BatchResult:
    """What a batch did: its runs, those skipped as complete, how the others ended, the table."""

    folder: Path
    specs: list[RunSpec]
    skipped: list[str] = field(default_factory=list)
    outcomes: list[Outcome] = field(default_factory=list)
    table: list[dict] = field(default_factory=list)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status != OK]


def run_batch(plan_path: Path, out: Path, jobs: int = 1, ray: bool = False, ray_address: str | None = None,
              progress: Progress | None = None) -> BatchResult:
    """Run every run of the plan not completed in ``out`` already, then write the comparison."""
    if jobs < 1:
        raise BadConfigError(f"--jobs {jobs}: at least 1")
    if out.exists() and not out.is_dir():
        raise BadConfigError(f"--out {out} is a file; give a folder for the batch")
    specs = expand(read_plan(plan_path), plan_path.parent)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(plan_path, out / "plan.yaml")
    write_json(out / INDEX, {"runs": [_indexed(s) for s in specs]})
    result = BatchResult(out, specs, skipped=[s.name for s in specs if completed(out / s.name)])
    todo = [s for s in specs if s.name not in set(result.skipped)]
    outcomes = run_on_ray(todo, out, jobs, ray_address) if ray else run_locally(todo, out, jobs)
    for outcome in outcomes:
        result.outcomes.append(outcome)
        if progress is not None:
            progress(outcome, len(result.outcomes), len(todo))
    result.table = report(out)
    return result


def _indexed(spec: RunSpec) -> dict:
    return {"name": spec.name, "log": str(spec.log), "backend": spec.backend, "changed": spec.changed,
            "overrides": list(spec.overrides), "config_file": None if spec.config_file is None else str(spec.config_file),
            "truth": None if spec.truth is None else str(spec.truth)}


def report(batch: Path) -> list[dict]:
    """Rebuild ``batch.csv``, ``batch.md`` and the plots from the run folders; the table's rows."""
    try:
        index = json.loads((batch / INDEX).read_text())["runs"]
    except (OSError, ValueError, KeyError) as exc:
        raise BadConfigError(f"{batch}: not a batch folder ({INDEX} is missing or unreadable: {exc})") from exc
    table = rows(index, batch)
    write_tables(batch, table)
    write_plots(batch, table, index)
    return table
