"""The one place that wires the stages: source -> odometry -> features -> estimator -> outputs.

``run`` resolves the config for the log, builds and checks every stage (``pipeline.registry``)
before it makes the run folder, streams the log through them timing each, gathers the truth beside
the estimator (which never sees it), scores the estimate (``pipeline.evaluation``) and writes the
run folder, also with whatever was computed when the run is interrupted or a stage fails (a fault
of slamkit's own is raised once the folder is written). While it streams it appends the odometry
and checkpoints the stages (``pipeline.checkpoint``); ``resume`` goes on from a killed or
interrupted run's last checkpoint.
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from backends.config import EkfConfig, FastSlamConfig, GraphConfig
from pipeline import plot_worker
from pipeline.config import SlamkitConfig, config_as_yaml, resolve
from pipeline.checkpoint import CheckpointSchedule, TumAppender, load_checkpoint, remove_checkpoint, save_checkpoint
from pipeline.errors import INTERNAL_ERROR_EXIT, BadConfigError, SlamkitError
from pipeline.evaluation import RunTruth, accuracy, folder_ape, hide_ids
from pipeline.geometry import with_planar_state
from pipeline.interrupts import InterruptGuard
from pipeline.mapping.dense import KeyframeImages
from pipeline.mapping.scan_store import ScanStore
from pipeline.outputs import make_run_folder, write_json, write_text
from pipeline.registry import Stages, build_stages
from pipeline.report import write_report
from pipeline.run_folder import KEYFRAME_IMAGES, SCANS, RunRecord, save_record, write_outputs
from pipeline.sources import open_source
from pipeline.sources.truth_landmarks import read_true_landmarks
from pipeline.sources.window import check_window, takes_everything, window
from pipeline.stages import Estimator, Odometry, Source
from pipeline.types import (Estimate, EstimatorInput, LandmarkFrame, LandmarkObservation, OdometryStep, SensorFrame,
                            SensorKind)

if TYPE_CHECKING:
    from pipeline.feature_stage import FeatureStage

log = logging.getLogger(__name__)
Progress = Callable[[Iterator, int | None], Iterator]
T = TypeVar("T")


@dataclass
class RunResult:
    """What a run produced: its folder, the record its outputs were written from, its metrics."""

    folder: Path
    record: RunRecord
    metrics: dict
    interrupted: str | None = None
    estimator: object | None = None  # the estimator itself, for callers that probe it further
    exit_code: int = 0  # 0 complete, 130 interrupted, else the exit code of the error that stopped it

    @property
    def steps(self) -> list[OdometryStep]:
        return self.record.steps

    @property
    def truth(self) -> list[tuple[int, np.ndarray]]:
        return self.record.truth


@dataclass
class _Streamed:
    """What streaming the log through the stages gave (carried by checkpoints)."""

    steps: list[OdometryStep] = field(default_factory=list)
    scans: ScanStore | None = None
    images: KeyframeImages | None = None  # an RGB-D log's keyframes, for the dense map
    interrupted: str | None = None
    exit_code: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: {"odometry": 0.0, "features": 0.0, "estimator": 0.0})
    wall_s: float = 0.0
    first_frame_s: float | None = None  # the process's age when its first frame joined the record
    complete: bool = False  # every frame of the log went through
    resumed_at: list[int] = field(default_factory=list)  # the frames done when each resume began


@dataclass
class _Checkpoint:
    """A run's state at a frame boundary: what ``--resume`` goes on from."""

    log_path: Path
    config: SlamkitConfig
    odometry: Odometry
    features: FeatureStage | None
    estimator: Estimator | None
    truth: RunTruth
    streamed: _Streamed


def run(log_path: str | Path, config: SlamkitConfig, out_root: str | Path = "runs",
        progress: Progress | None = None, folder: Path | None = None) -> RunResult:
    """Run the pipeline over one log and write its run folder: ``out_root/<log>-<time>/`` (with
    ``out_root/latest``), or exactly ``folder`` when given (a batch names its runs)."""
    log_path = Path(log_path)
    source = open_source(log_path, config.source)
    config = resolve(config, source.kind)
    check_window(config.source, source.kind)
    stages = build_stages(config, source)
    truth = RunTruth(read_true_landmarks(log_path) if stages.features is not None else None)
    if folder is None:
        folder = make_run_folder(Path(out_root), log_path)
    else:
        folder.mkdir(parents=True, exist_ok=True)
    write_text(folder / "config.yaml", config_as_yaml(config))
    streamed = _Streamed()
    if config.mapping.enabled and source.kind is not SensorKind.LANDMARKS:
        streamed.scans = ScanStore(config.mapping.frame_voxel_m, folder / SCANS)
    if config.mapping.enabled and config.mapping.dense and source.kind is SensorKind.CAMERA:
        streamed.images = KeyframeImages(folder / KEYFRAME_IMAGES)
    # The log's absolute path: a resume from another folder still finds it.
    return _go(folder, _Checkpoint(log_path.resolve(), config, stages.odometry, stages.features, stages.estimator,
                                   truth, streamed), source, progress)


def resume(folder: Path, progress: Progress | None = None) -> RunResult:
    """Go on with a run from its folder's last checkpoint, with its config, and write its run
    folder as an uninterrupted run would have."""
    state = load_checkpoint(folder)
    if not isinstance(state, _Checkpoint):
        raise BadConfigError(f"--resume {folder}: its checkpoint holds no run state: run the log again")
    if not state.log_path.exists():
        raise BadConfigError(f"--resume {folder}: the log it read, {state.log_path}, is gone; put it back there")
    source = open_source(state.log_path, state.config.source)
    state.streamed.interrupted, state.streamed.exit_code = None, 0
    state.streamed.resumed_at.append(len(state.streamed.steps))
    log.info("resuming %s at frame %d", folder, len(state.streamed.steps))
    return _go(folder, state, source, progress)


def _go(folder: Path, state: _Checkpoint, source: Source, progress: Progress | None) -> RunResult:
    """Stream the frames not yet done, then estimate, score and write the run folder; Ctrl-C and
    SIGTERM end it at a frame boundary with a checkpoint to resume from."""
    guard = InterruptGuard()
    stages = Stages(source, state.odometry, state.features, state.estimator)
    streamed, config, truth = state.streamed, state.config, state.truth
    if "plots" in config.output.formats:
        plot_worker.start()  # matplotlib loads in the drawing process while the frames go through
    failure: Exception | None = None
    with guard.installed():
        try:
            whole = streamed.complete or _stream(folder, state, stages, guard, progress)
        except Exception as exc:  # a fault of slamkit's own: the folder is written from the frames before, then it is raised
            whole, failure = False, exc
            streamed.interrupted = (f"stopped by an internal error at frame {len(streamed.steps)}: "
                                    f"{type(exc).__name__}: {exc}")
            streamed.exit_code = INTERNAL_ERROR_EXIT
        with guard.holding():
            if whole:  # what remains (the estimate, the outputs) can be redone from here after a kill
                save_checkpoint(folder, state, _progress_of(state))
            finishing = time.perf_counter()
            estimate = _estimate(stages.estimator, failure)
            finish_s = time.perf_counter() - finishing
            record = _record(streamed, estimate, truth, source.kind in (SensorKind.LANDMARKS, SensorKind.SCAN))
            record.metrics = _metrics(state.log_path, config, stages, streamed, estimate)
            if estimate is not None:  # the final solve after the frames (joins, batch, marginals)
                record.metrics["estimator_finish_s"] = finish_s
            scored, record.nees = accuracy(streamed.steps, estimate, truth, record.planar)
            record.metrics["accuracy"] = scored.as_dict()
            _write(folder, record, config)
            if streamed.interrupted is None:
                remove_checkpoint(folder)
    if streamed.interrupted and not streamed.interrupted.startswith("interrupted"):
        log.error("%s; the run folder %s holds the %d frames processed", streamed.interrupted, folder, len(record.steps))
    if failure is not None:
        raise failure
    return RunResult(folder, record, record.metrics, streamed.interrupted, stages.estimator, streamed.exit_code)


def _stream(folder: Path, state: _Checkpoint, stages: Stages, guard: InterruptGuard, progress: Progress | None) -> bool:
    """The frames not yet done through odometry, features and the estimator (each timed), the truth
    beside them; a frame joins the record only once every stage has taken it, and a checkpoint is
    written at a frame boundary when due. True when it ended at a frame boundary (the stages' state
    is whole), False when a frame was cut short."""
    out, config, truth = state.streamed, state.config, state.truth
    planar = stages.source.kind is SensorKind.SCAN
    hidden = isinstance(config.backend, EkfConfig | GraphConfig | FastSlamConfig) and config.backend.association == "unknown"
    done = len(out.steps)
    frames: Iterator = itertools.islice(window(iter(stages.source), config.source), done, None)
    if progress is not None:
        total = stages.source.frame_count if takes_everything(config.source) else config.source.max_frames
        frames = progress(frames, None if total is None else max(total - done, 0))
    schedule = CheckpointSchedule(config.output.checkpoint_every_s, config.output.checkpoint_every_frames)
    appender = TumAppender(folder / "odometry.tum", out.steps)
    started = time.perf_counter()
    in_frame = False  # between taking a frame and its joining the record
    try:
        for frame in frames:
            in_frame = True
            step = _timed(out, "odometry", stages.odometry.step, frame)
            points = stages.odometry.last_points_base if out.scans is not None else None  # only the maps need them
            observations = _timed(out, "features", _observations, frame, step, stages)
            if stages.estimator is not None:
                _timed(out, "estimator", stages.estimator.step,
                       _estimator_input(frame, step, hide_ids(observations) if hidden else observations, stages))
            if out.scans is not None and points is not None:
                out.scans.add(len(out.steps), points, stages.odometry.sensor_origin_base, planar)
            keyframe = stages.odometry.last_keyframe
            if out.images is not None and keyframe is not None and isinstance(frame, SensorFrame):
                out.images.add(len(out.steps), frame, keyframe.T_base_cam)
            out.steps.append(step)
            if out.first_frame_s is None:
                out.first_frame_s = _process_age_s()
            truth.add(frame, step, observations)
            appender.append(step)
            in_frame = False
            if guard.requested:
                out.interrupted, out.exit_code = "interrupted by the user", 130
                return True
            if schedule.due(len(out.steps)):
                with guard.holding():
                    out.wall_s += time.perf_counter() - started
                    started = time.perf_counter()
                    schedule.done(len(out.steps), save_checkpoint(folder, state, _progress_of(state)))
        out.complete = True
        return True
    except KeyboardInterrupt:  # a second signal (or one without the guard): inside a frame, or between two
        out.interrupted, out.exit_code = f"interrupted by the user{' inside a frame' if in_frame else ''}", 130
        if not in_frame:
            return True
    except SlamkitError as exc:
        out.interrupted, out.exit_code = f"stopped by an error: {exc}", exc.exit_code
    finally:
        appender.close()
        out.wall_s += time.perf_counter() - started
    return False


def _estimate(estimator: Estimator | None, failure: Exception | None) -> Estimate | None:
    """The estimator's result; after an internal error, None where its state cannot give one (the
    folder then holds the odometry alone)."""
    if estimator is None:
        return None
    try:
        return estimator.result()
    except Exception as exc:  # after a fault, the state it left behind: the odometry is still worth writing
        if failure is None:
            raise
        log.error("the estimator's state after the internal error gives no estimate (%s: %s); writing the odometry",
                  type(exc).__name__, exc)
        return None


def _progress_of(state: _Checkpoint) -> dict:
    steps = state.streamed.steps
    return {"log": str(state.log_path), "frames_done": len(steps), "last_stamp_ns": steps[-1].stamp_ns if steps else None,
            "complete": state.streamed.complete, "runtime_s": state.streamed.wall_s}


def _timed(out: _Streamed, stage: str, call: Callable[..., T], *args: Any) -> T:
    started = time.perf_counter()
    try:
        return call(*args)
    finally:
        out.seconds[stage] += time.perf_counter() - started


def _observations(frame: SensorFrame | LandmarkFrame, step: OdometryStep, stages: Stages) -> tuple[LandmarkObservation, ...]:
    """The frame's landmark observations: a landmark log's own, or the extractors' on a sensor frame."""
    if isinstance(frame, LandmarkFrame):
        return frame.observations
    if stages.features is None:
        return ()
    return stages.features.landmarks(frame, stages.odometry, step)


def _estimator_input(frame: SensorFrame | LandmarkFrame, step: OdometryStep,
                     observations: tuple[LandmarkObservation, ...], stages: Stages) -> EstimatorInput:
    if isinstance(frame, LandmarkFrame):
        return EstimatorInput(frame.index, frame.stamp_ns, frame.control, observations, scanned=frame.scanned)
    return EstimatorInput(step.index, step.stamp_ns, step, observations, stages.odometry.last_points_base,
                          keyframe=stages.odometry.last_keyframe)


def _record(streamed: _Streamed, estimate: Estimate | None, truth: RunTruth, planar: bool) -> RunRecord:
    """What the run folder's outputs are made from."""
    record = RunRecord(streamed.steps, planar, truth=truth.poses, scans=streamed.scans, images=streamed.images)
    if estimate is not None and streamed.steps and len(estimate.trajectory) == len(streamed.steps):
        # A planar estimator's poses keep the odometry's height, roll and pitch (flat on a 3D log otherwise).
        record.estimate_poses = np.stack([r.T if r.T is not None else with_planar_state(step.T_odom_base, *r.pose)
                                          for r, step in zip(estimate.trajectory, streamed.steps)])
        record.estimate_covariances = np.stack([r.covariance for r in estimate.trajectory])
        record.landmarks = estimate.landmarks
        record.observations = estimate.associations
        record.nis = estimate.nis
        record.loop_closures = estimate.loop_closures
        record.sparse_points, record.sparse_colours = estimate.sparse_points, estimate.sparse_colours
    return record


def _process_age_s() -> float | None:
    """Seconds since this process started, start-up and imports included (Linux's /proc), else None."""
    try:
        started_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - started_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def _metrics(log_path: Path, config: SlamkitConfig, stages: Stages, streamed: _Streamed,
             estimate: Estimate | None) -> dict:
    """The run's own figures and each stage's; accuracy against truth is added by evaluation."""
    steps = streamed.steps
    positions = np.array([s.T_odom_base[:3, 3] for s in steps]).reshape(-1, 3)
    odometry = {"distance_m": float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()),
                "initial_guess": dict(Counter(str(step.guess) for step in steps)), **stages.odometry.metrics()}
    metrics = {"log": str(log_path), "primary_topic": stages.source.primary_topic, "backend": config.backend.kind,
               "frames": len(steps), "runtime_s": streamed.wall_s, "first_frame_after_start_s": streamed.first_frame_s,
               "frames_per_second": len(steps) / max(streamed.wall_s, 1e-9),
               "stage_seconds": dict(streamed.seconds), "interrupted": streamed.interrupted,
               "resumed_at_frames": list(streamed.resumed_at), "odometry": odometry}
    if estimate is not None:
        estimator = dict(estimate.metrics)
        if stages.source.kind is SensorKind.LIDAR and any(r.T is None for r in estimate.trajectory):
            estimator["pose_3d"] = "x, y and yaw estimated; z, roll and pitch from the odometry"
        metrics["estimator"] = estimator
    return metrics


def _write(folder: Path, record: RunRecord, config: SlamkitConfig) -> None:
    """Every output, the record for ``slamkit export``, then metrics.json last: a folder with
    metrics.json is complete."""
    started = time.perf_counter()
    write_outputs(folder, record, config.mapping, {"tum", *config.output.formats})
    save_record(folder, record)
    if record.truth and record.steps:
        record.metrics["accuracy"]["ape"] = folder_ape(folder)
    record.metrics["output_seconds"] = time.perf_counter() - started
    if record.scans is not None:
        record.metrics["map_points_kept"] = record.scans.point_count
    write_report(folder, record.metrics)
    write_json(folder / "metrics.json", record.metrics)
