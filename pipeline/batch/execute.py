"""Running a batch's runs: in a local process pool (one registration per core: KISS-ICP already
uses both of a 2-core machine), or as Ray tasks on a local Ray or a cluster. A run that fails
never stops the others; its error is its outcome. Completed runs are found and skipped."""

from __future__ import annotations

import io
import json
import logging
import multiprocessing
import tarfile
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.batch.plan import RunSpec
from pipeline.errors import SlamkitError

log = logging.getLogger(__name__)
OK = "ok"


@dataclass
class Outcome:
    """How one run ended: ``ok``, or why not; with its wall time and, given a reference, its ATE."""

    name: str
    status: str
    seconds: float = 0.0
    truth_ate_m: float | None = None


def completed(folder: Path) -> bool:
    """A run folder whose metrics.json says the run went through every frame and whose batch outcome
    was written after it: a batch killed between the two would otherwise skip the run on resuming
    and report it as not run."""
    metrics = folder / "metrics.json"
    if not metrics.is_file() or not (folder / "batch_outcome.json").is_file():
        return False
    try:
        return json.loads(metrics.read_text()).get("interrupted") is None
    except (OSError, ValueError):
        return False


def execute(spec: RunSpec, folder: Path) -> Outcome:
    """One run into ``folder``; every error becomes the outcome's status."""
    from pipeline.runner import run  # in the worker: the parent need not import the stages

    started = time.perf_counter()
    try:
        result = run(spec.log, spec.config(), folder=folder)
        status = OK if result.interrupted is None else result.interrupted
        ate = _truth_ate(folder, spec.truth) if spec.truth is not None and status == OK else None
    except SlamkitError as exc:
        status, ate = f"failed: {exc}", None
    except Exception as exc:  # noqa: BLE001 - a batch reports every run's end, even an internal error
        status, ate = f"internal error: {type(exc).__name__}: {exc}", None
    outcome = Outcome(spec.name, status, time.perf_counter() - started, ate)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "batch_outcome.json").write_text(json.dumps(asdict(outcome)))
    return outcome


def _truth_ate(folder: Path, truth: Path) -> float:
    """evo's ATE (SE(3)-aligned) of the run's trajectory against the plan's reference."""
    from pipeline.evaluation import evaluate

    return float(evaluate(folder / "trajectory.tum", truth)["ape_m"]["rmse"])


def run_locally(specs: list[RunSpec], batch: Path, jobs: int) -> Iterator[Outcome]:
    """The runs in a pool of ``jobs`` processes (forked: the workers share the parent's imports)."""
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        pending: dict[Future, RunSpec] = {pool.submit(execute, spec, batch / spec.name): spec for spec in specs}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                spec = pending.pop(future)
                try:
                    yield future.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died (killed, out of memory)
                    yield Outcome(spec.name, f"failed: the worker process ended ({type(exc).__name__}: {exc})")


def _execute_packed(spec: RunSpec) -> tuple[Outcome, bytes]:
    """A Ray task: the run into a folder on the worker, sent back whole as a tar archive."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch) / spec.name
        outcome = execute(spec, folder)
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w") as archive:
            archive.add(folder, arcname=spec.name)
        return outcome, buffer.getvalue()


def run_on_ray(specs: list[RunSpec], batch: Path, jobs: int, address: str | None = None) -> Iterator[Outcome]:
    """The runs as Ray tasks (one CPU each) on a local Ray of ``jobs`` CPUs, or on the cluster at
    ``address``; logs are read where the task runs (a shared path), run folders come back here."""
    try:
        import ray
    except ImportError as exc:
        raise SlamkitError("--ray needs the ray package: pip install 'slamkit[ray]' (or 'ray>=2.9')") from exc
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": jobs, "include_dashboard": False}
        ray.init(log_to_driver=False, **kwargs)
    try:
        task = ray.remote(num_cpus=1)(_execute_packed)
        pending = {task.remote(spec): spec for spec in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            spec = pending.pop(done[0])
            try:
                outcome, packed = ray.get(done[0])
            except Exception as exc:  # noqa: BLE001 - a task whose worker died
                yield Outcome(spec.name, f"failed: the Ray task ended ({type(exc).__name__}: {exc})")
                continue
            with tarfile.open(fileobj=io.BytesIO(packed)) as archive:
                archive.extractall(batch, filter="data")
            yield outcome
    finally:
        if started_here:
            ray.shutdown()
