"""The ``slamkit`` command line: the only code that parses arguments, sets up logging and exits.

Every SlamkitError becomes a one-line message and its exit code; anything else becomes an
"internal error" line (the traceback only with ``--debug``); Ctrl-C exits with 130.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypeVar, cast

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from pipeline.errors import INTERNAL_ERROR_EXIT, BadConfigError, SlamkitError

# numpy's OpenBLAS starts a thread per core for every product. slamkit's are small (a SEIF block of 83, an EKF's
# rank-6 correction), gain nothing from threads, and two runs side by side (slamkit batch --jobs 2) spin against each
# other: 3 to 14 times the time (benchmarks/blas_threads.py). Set before numpy loads (the commands import it); a
# user's own setting wins, and the runs a batch starts inherit it. The same for OpenMP, which only pykdtree's k-d
# trees use here: their threads, idle between queries, slowed KISS-ICP's registration (the city's odometry stage
# 1.18 times as long with two threads, 0.93 times with one, against scipy's k-d tree; docs/measuring.md).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

if TYPE_CHECKING:  # the commands import what they use: `slamkit --help` should not load pydantic's models or numpy
    from pipeline.config import SlamkitConfig
    from pipeline.sources.inspect import FrameSummary, LogInfo

try:  # typer 0.2x vendors click; older releases raise the click package's exceptions
    from typer._click.exceptions import ClickException as _UsageError
except ImportError:  # pragma: no cover - depends on the installed typer
    from click.exceptions import ClickException as _UsageError  # type: ignore[assignment]  # the same class, elsewhere
_USAGE_ERRORS = (_UsageError,)

app = typer.Typer(add_completion=False, no_args_is_help=True, help="LiDAR scan matching and landmark SLAM over recorded logs.")
console = Console(width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True, soft_wrap=True)
T = TypeVar("T")

ConfigOption = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config file")]
SetOption = Annotated[list[str] | None, typer.Option("--set", help="Override a config key: --set section.key=value")]


def _version(shown: bool) -> None:
    if shown:
        from importlib.metadata import version

        console.print(f"slamkit {version('slamkit')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Log everything and show tracebacks of internal errors")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print slamkit's version and exit")] = False,
) -> None:
    level = logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING
    if err.is_terminal:
        handler: logging.Handler = RichHandler(console=err, show_path=False)
        logging.basicConfig(level=level, format="%(message)s", handlers=[handler], force=True)
    else:  # one plain line per record, so logs and CI output stay greppable
        logging.basicConfig(level=level, format="%(levelname)s: %(message)s", stream=sys.stderr, force=True)


class _SpeedColumn(ProgressColumn):
    """Frames per second to one decimal, blank until there is a rate (rich shows None and every digit)."""

    def render(self, task: Task) -> Text:
        return Text("" if task.speed is None else f"{task.speed:.1f} frames/s")


def _progress(items: Iterable[T], total: int | None, label: str) -> Iterator[T]:
    """Iterate with a progress bar on a terminal; silently elsewhere (CI, pipes)."""
    if not err.is_terminal:
        yield from items
        return
    columns = (TextColumn(label), BarColumn(), MofNCompleteColumn(), _SpeedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=err, transient=True) as progress:
        task = progress.add_task(label, total=total)
        for item in items:
            yield item
            progress.advance(task)


@contextmanager
def _progress_seconds(total_s: float) -> Iterator[Callable[[float], None]]:
    """A progress bar over simulated seconds on a terminal; a no-op elsewhere."""
    if not err.is_terminal:
        yield lambda _t: None
        return
    with Progress(TextColumn("simulating"), BarColumn(), TextColumn("{task.completed:.1f}/{task.total:.0f} s"),
                  TimeRemainingColumn(), console=err, transient=True) as progress:
        task = progress.add_task("simulating", total=total_s)
        yield lambda t: progress.update(task, completed=t)


def _config(config: Path | None, overrides: list[str] | None, topic: str | None = None,
            skip_corrupt: bool = False, backend: str | None = None) -> SlamkitConfig:
    """The run config from a file and overrides, then the shortcuts --backend, --topic and --skip-corrupt."""
    from pipeline.config import load_config

    cfg: SlamkitConfig = load_config(config, overrides, backend=backend)
    if topic is not None:
        cfg.source.primary_topic = topic
    if skip_corrupt:
        cfg.source.skip_corrupt = True
    return cfg


def _print_info(info: LogInfo) -> None:
    console.print(f"[bold]{info.path}[/]  {info.size_bytes / 1e6:.1f} MB  profile '{info.profile}'  ({info.library})")
    console.print(
        f"duration {info.duration_s:.3f} s   start {info.start_ns} ns   end {info.end_ns} ns   "
        f"{info.message_count} messages" + ("" if info.indexed else "   (no summary: read whole)")
    )
    table = Table(show_edge=False)
    for column in ("topic", "type", "messages", "rate (Hz)", "role"):
        table.add_column(column, justify="right" if column in ("messages", "rate (Hz)") else "left")
    for t in info.topics:
        table.add_row(t.topic, t.type, str(t.message_count), f"{t.rate_hz:.2f}", t.role)
    console.print(table)
    for warning in info.warnings:
        err.print(f"[yellow]warning:[/] {warning}")


def _print_frames(summary: FrameSummary) -> None:
    s = summary
    console.print(f"\n[bold]frames of {s.primary_topic}[/] ({s.kind}): {s.frames}")
    if s.frames:
        span = (s.last_stamp_ns - s.first_stamp_ns) / 1e9
        console.print(f"  span {span:.3f} s; points per frame min {s.points_min}, mean {s.points_mean:.0f}, max {s.points_max}")
        console.print(f"  per-point time in {s.frames_with_point_times}; IMU samples {s.imu_samples}; "
                  f"odometry samples {s.odometry_samples}")
        console.print(f"  extrinsics from TF in {s.frames_with_extrinsics}; ground truth in {s.frames_with_ground_truth}")
    stats = s.source_stats
    dropped = {k: v for k, v in stats.items() if k not in ("messages", "frames", "read", "unsupported_topics") and v}
    if dropped:
        console.print("  dropped: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in dropped.items()))


@app.command()
def info(
    log: Annotated[Path, typer.Argument(help="MCAP log, ROS 1 or ROS 2 bag, or a folder of scans or camera images")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables")] = False,
    frames: Annotated[bool, typer.Option("--frames", help="Also stream the log into SensorFrames and summarise them")] = False,
    topic: Annotated[str | None, typer.Option("--topic", help="Primary sensor topic for --frames")] = None,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help="Skip corrupt chunks instead of stopping")] = False,
    config: ConfigOption = None,
    overrides: SetOption = None,
) -> None:
    """Print the duration, start, end and every topic of a log with its type, count, rate and role."""
    from pipeline.sources import open_source
    from pipeline.sources.inspect import inspect_log, summarize_frames
    from pipeline.types import SensorFrame, SensorKind

    cfg = _config(config, overrides, topic, skip_corrupt)
    log_info = inspect_log(log, cfg.source)
    frame_summary = None
    if frames or topic is not None:
        source = open_source(log, cfg.source)
        if source.kind is SensorKind.LANDMARKS:
            raise BadConfigError(f"{log}: --frames summarises sensor frames; a landmark log has none (slamkit run reads it)")
        sensor_frames = cast(Iterable[SensorFrame], source)
        frame_summary = summarize_frames(source, _progress(sensor_frames, source.frame_count, "reading"))
    if as_json:
        result = log_info.to_dict()
        if frame_summary is not None:
            result["frames"] = frame_summary.to_dict()
        console.print_json(json.dumps(result))
        return
    _print_info(log_info)
    if frame_summary is not None:
        _print_frames(frame_summary)


@app.command("config")
def show_config(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of commented YAML")] = False,
    backend: Annotated[str | None, typer.Option("--backend",
                                                help="Show this estimator's keys: none, ekf, graph, fastslam or seif")] = None,
    config: ConfigOption = None,
    overrides: SetOption = None,
) -> None:
    """Print the config (the defaults, or a file with overrides applied) with each key's description."""
    from pipeline.config import config_as_yaml

    cfg = _config(config, overrides, backend=backend)
    if as_json:
        console.print_json(cfg.model_dump_json())
    else:
        sys.stdout.write(config_as_yaml(cfg))


@app.command("run")
def run_log(
    log: Annotated[Path | None, typer.Argument(help="MCAP log, ROS 1 or ROS 2 bag, folder of scans, CARMEN or "
                                                    "landmark log")] = None,
    backend: Annotated[str | None, typer.Option("--backend", help="Estimator after odometry: none, ekf, graph, fastslam or seif "
                                                "(sets backend.kind; default none)")] = None,
    out: Annotated[Path, typer.Option("--out", help="Folder the run folder is made in")] = Path("runs"),
    topic: Annotated[str | None, typer.Option("--topic", help="Primary sensor topic")] = None,
    skip_corrupt: Annotated[bool, typer.Option("--skip-corrupt", help="Skip corrupt chunks instead of stopping")] = False,
    config: ConfigOption = None,
    overrides: SetOption = None,
    start: Annotated[float | None, typer.Option("--start", help="Start this many seconds after the first frame")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Take this many seconds of frames")] = None,
    max_frames: Annotated[int | None, typer.Option("--max-frames", help="Take at most this many frames")] = None,
    every: Annotated[int | None, typer.Option("--every", help="Keep every K-th frame (keyframe thinning)")] = None,
    resume_folder: Annotated[Path | None, typer.Option(
        "--resume", help="Go on with a killed or interrupted run from its folder's last checkpoint (its log and "
                         "config; no other option)")] = None,
) -> None:
    """Run the pipeline over a log and write a run folder (runs/<log>-<time>/, runs/latest)."""
    from pipeline.checkpoint import CHECKPOINT_DIR
    from pipeline.report import metric_rows
    from pipeline.runner import resume, run

    def progress(frames: Iterator, total: int | None) -> Iterator:
        return _progress(frames, total, "odometry")

    if resume_folder is not None:
        given = [flag for flag, value in (("LOG", log), ("--backend", backend), ("--topic", topic), ("-c", config),
                                          ("--set", overrides), ("--skip-corrupt", skip_corrupt), ("--start", start),
                                          ("--duration", duration), ("--max-frames", max_frames), ("--every", every))
                 if value not in (None, False, [])]
        if given:
            raise BadConfigError(f"--resume goes on with the run's own log and config: drop {', '.join(given)}")
        result = resume(resume_folder, progress)
    elif log is None:
        raise BadConfigError("slamkit run needs a LOG (or --resume RUN_FOLDER): e.g. slamkit run data/sample.mcap")
    else:
        part = [f"source.{key}={value}" for key, value in (("start_s", start), ("duration_s", duration),
                                                           ("max_frames", max_frames), ("every", every)) if value is not None]
        result = run(log, _config(config, [*(overrides or []), *part], topic, skip_corrupt, backend), out,
                     progress=progress)
    m = result.metrics
    console.print(f"{m['frames']} frames in {m['runtime_s']:.1f} s ({m['frames_per_second']:.1f} frames/s), "
                  f"backend {m['backend']}", highlight=False)
    _print_lost_frames(m["odometry"].get("robustness", {}))
    table = Table("figure", "value", title="run figures (report.md)", title_justify="left")
    for label, value in metric_rows(m):
        table.add_row(escape(label), value)
    console.print(table)
    console.print(f"run folder: {result.folder}", highlight=False)
    if result.interrupted:
        again = (f"; go on with: slamkit run --resume {result.folder}"
                 if (result.folder / CHECKPOINT_DIR).exists() and result.exit_code == 130 else "")
        err.print(f"[yellow]warning:[/] {result.interrupted}; the run folder holds the frames processed{again}",
                  highlight=False)
        raise typer.Exit(result.exit_code)  # 130 interrupted; a stop by bad data 4, by a bad log 3


def _print_lost_frames(robust: dict) -> None:
    """A warning line when the odometry judged frames lost: how many it recovered, which it did not."""
    if not (robust.get("lost_frames") or robust.get("recovered_frames")):
        return
    lost = robust["lost_frame_indices"]
    reasons = ", ".join(f"{reason} {count}" for reason, count in robust["lost_reasons"].items())
    shown = f" (frames {', '.join(map(str, lost[:20]))}{', ...' if len(lost) > 20 else ''})" if lost else ""
    console.print(f"[yellow]odometry judged {len(lost) + robust['recovered_frames']} frames lost[/] ({reasons}): "
                  f"{robust['recovered_frames']} recovered by global registration, {len(lost)} not{shown}", highlight=False)


@app.command("features")
def extract_features(
    log: Annotated[Path, typer.Argument(help="MCAP log")],
    score: Annotated[bool, typer.Option("--score", help="Precision and recall against the log's true landmarks")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON (with the count of every frame)")] = False,
    topic: Annotated[str | None, typer.Option("--topic", help="Primary sensor topic")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="PNG of one 2D scan with its features")] = None,
    plot_frame: Annotated[int, typer.Option("--plot-frame", help="Which scan --plot draws")] = 0,
    config: ConfigOption = None,
    overrides: SetOption = None,
) -> None:
    """Run the feature extractors over a log: counts per extractor and per frame; --score on a simulated log."""
    import json

    from pipeline.feature_survey import survey

    result = survey(log, _config(config, overrides, topic), score,
                    progress=lambda frames, total: _progress(frames, total, "features"), plot=plot, plot_frame=plot_frame)
    if as_json:
        console.print_json(json.dumps(result))
        return
    table = Table("extractor", "total", "per frame (min / mean / max)", "precision", "recall", "error RMS (m)",
                  "bias along / across the ray (m)", "normalized error variance",
                  title=f"{result['frames']} frames of {result['primary_topic']}, "
                  f"{result['extract_ms_per_frame']:.1f} ms per frame", title_justify="left")
    for name, e in result["extractors"].items():
        s = e.get("score", {})
        table.add_row(name, str(e["total"]), f"{e['per_frame_min']} / {e['per_frame_mean']:.1f} / {e['per_frame_max']}",
                      f"{s['precision']:.3f}" if s else "", f"{s['recall']:.3f}" if s else "",
                      f"{s['error_rms_m']:.3f}" if "error_rms_m" in s else "",
                      " / ".join(f"{v:+.3f}" for v in s.get("error_mean_along_across_m", [])),
                      " / ".join(f"{v:.2f}" for v in s.get("normalized_error_variance", [])))
    console.print(table)


@app.command("optimize")
def optimize_graph(
    graph: Annotated[Path, typer.Argument(help="Pose graph: g2o (2D or 3D) or TORO 2D (.graph)")],
    out: Annotated[Path, typer.Option("--out", help="Where to write the solved graph (g2o)")],
    method: Annotated[str, typer.Option("--method", help="lm, gn or isam2")] = "lm",
    kernel: Annotated[str, typer.Option("--kernel", help="Robust kernel on every edge: none, huber or tukey")] = "none",
    marginals: Annotated[Path | None, typer.Option("--marginals", help="CSV of every pose's marginal covariance")] = None,
) -> None:
    """Solve a pose graph with GTSAM and print its cost before and after."""
    import numpy as np

    from backends.pose_graph import load_graph, marginal_covariances, optimize, write_graph

    for flag, value, allowed in (("--method", method, ("lm", "gn", "isam2")), ("--kernel", kernel, ("none", "huber", "tukey"))):
        if value not in allowed:
            raise BadConfigError(f"{flag} {value}: choose one of {', '.join(allowed)}")
    pose_graph = load_graph(graph, kernel)  # type: ignore[arg-type]
    solution = optimize(pose_graph, method)  # type: ignore[arg-type]
    out.parent.mkdir(parents=True, exist_ok=True)
    write_graph(out, pose_graph, solution.values)
    landmarks = pose_graph.landmarks
    console.print(f"{graph}: {pose_graph.initial.size() - landmarks} poses, {landmarks} landmarks, "
                  f"{pose_graph.graph.size() - 1} edges "
                  f"({pose_graph.file_format}, {'3D' if pose_graph.is3d else '2D'}); {method}, kernel {kernel}", highlight=False)
    console.print(f"cost before {solution.initial_error:.6f}, after {solution.final_error:.6f} "
                  f"(GTSAM's 0.5 sum of squared whitened residuals, gauge prior on the first pose included; "
                  f"g2o's chi2 is twice this: {2 * solution.final_error:.6f}); "
                  f"{solution.iterations} iterations, {solution.seconds:.2f} s", highlight=False)
    if marginals is not None:
        covariances = marginal_covariances(pose_graph, solution.values)
        dim = 6 if pose_graph.is3d else 3
        upper = np.triu_indices(dim)
        lines = ["key," + ",".join(f"c{i}{j}" for i, j in zip(*upper))]
        lines += [f"{key}," + ",".join(f"{v:.9e}" for v in cov[upper]) for key, cov in sorted(covariances.items())]
        from pipeline.outputs import write_text

        write_text(marginals, "\n".join(lines) + "\n")
        console.print(f"marginal covariances: {marginals}", highlight=False)
    console.print(f"wrote {out}", highlight=False)


EXPORT_FILES = {"tum": ["trajectory.tum"], "kitti": ["trajectory.kitti"], "ply": ["map.ply"], "pcd": ["map.pcd"],
                "g2o": ["pose_graph.g2o"], "mcap": ["results.mcap"], "occupancy": ["occupancy.pgm", "occupancy.yaml"]}


@app.command("export")
def export_run(
    run_folder: Annotated[Path, typer.Argument(help="A run folder (runs/latest, runs/<log>-<time>)")],
    file_format: Annotated[str, typer.Option("--format", help="ply, pcd, tum, kitti, g2o, mcap or occupancy")],
    out: Annotated[Path | None, typer.Option("--out", help="Folder to write into (default: the run folder)")] = None,
    config: ConfigOption = None,
    overrides: SetOption = None,
) -> None:
    """Write one output of a finished run again, e.g. a finer occupancy grid with --set mapping.grid_resolution_m=0.05."""
    import shutil
    import tempfile

    from pipeline.run_folder import load_record, write_outputs

    if file_format not in EXPORT_FILES:
        raise BadConfigError(f"--format {file_format}: choose one of {', '.join(EXPORT_FILES)}")
    if not run_folder.is_dir():
        raise BadConfigError(f"{run_folder}: no such run folder")
    cfg = _config(config, overrides)
    record = load_record(run_folder)
    if file_format in ("ply", "pcd", "occupancy") and (record.scans is None or not len(record.scans)):
        raise BadConfigError(f"{run_folder}: the run kept no scans (a landmark log, or mapping.enabled=false); "
                             f"there is no {file_format} map to export")
    target = out or run_folder
    target.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target) as scratch:
        written = write_outputs(Path(scratch), record, cfg.mapping, [file_format])
        wanted = [p for p in written if p.name in EXPORT_FILES[file_format]]
        for path in wanted:
            shutil.move(str(path), target / path.name)
    for path in wanted:
        console.print(f"wrote {target / path.name}", highlight=False)


@app.command("eval")
def evaluate_trajectory(
    estimate: Annotated[Path, typer.Argument(help="Estimated trajectory (TUM or KITTI)")],
    reference: Annotated[Path | None, typer.Argument(help="Reference trajectory (TUM, KITTI, EuRoC CSV or LOG:TOPIC of an "
                                                     "MCAP or a bag); omit with --relations")] = None,
    relations: Annotated[Path | None, typer.Option("--relations", help="Score against a Kümmerle et al. 2009 .relations "
                                                   "file instead of a reference trajectory")] = None,
    file_format: Annotated[str, typer.Option("--format", help="auto, tum, kitti or euroc")] = "auto",
    align: Annotated[str, typer.Option("--align", help="se3, sim3, origin or none")] = "se3",
    max_diff: Annotated[float | None, typer.Option("--max-diff", help="Largest timestamp difference to pair poses (s; "
                                                   "default 0.01, or 0.001 to the stamps of relations)")] = None,
    rpe_delta: Annotated[float, typer.Option("--delta", help="RPE step")] = 1.0,
    rpe_unit: Annotated[str, typer.Option("--delta-unit", help="RPE step unit: frames, m or s")] = "frames",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON")] = False,
) -> None:
    """APE and RPE (evo's metrics) and the KITTI devkit drift of an estimate against a reference, or
    the relation metric against a .relations file."""
    from pipeline.evaluation import EvaluationOptions, evaluate

    if relations is not None:
        _print_relation_errors(estimate, relations, 0.001 if max_diff is None else max_diff, as_json)
        return
    if reference is None:
        raise BadConfigError("slamkit eval ESTIMATE REFERENCE, or slamkit eval ESTIMATE --relations FILE.relations")

    choices = {"--format": (file_format, ("auto", "tum", "kitti", "euroc")),
               "--align": (align, ("se3", "sim3", "origin", "none")), "--delta-unit": (rpe_unit, ("frames", "m", "s"))}
    for flag, (value, allowed) in choices.items():
        if value not in allowed:
            raise BadConfigError(f"{flag} {value}: choose one of {', '.join(allowed)}")
    options = EvaluationOptions(file_format, align, 0.01 if max_diff is None else max_diff, rpe_delta, rpe_unit)
    result = evaluate(estimate, reference, options)
    if as_json:
        console.print_json(json.dumps(result))
        return
    table = Table(show_edge=False, title=f"{estimate.name} against {reference.name}: {result['matched_poses']} poses, "
                                         f"aligned {align}")
    for column in ("metric", "rmse", "mean", "median", "std", "min", "max"):
        table.add_column(column, justify="left" if column == "metric" else "right")
    for name, key in (("APE (m)", "ape_m"), (f"RPE (m per {rpe_delta:g} {rpe_unit})", "rpe_m")):
        stats = result[key]
        if "rmse" in stats:
            table.add_row(name, *(f"{stats[k]:.6f}" for k in ("rmse", "mean", "median", "std", "min", "max")))
    console.print(table)
    kitti = result["kitti"]
    if kitti["segments"]:
        console.print(f"KITTI drift: {kitti['drift_percent']:.3f}% translation, {kitti['rotation_deg_per_m']:.5f} deg/m "
                      f"rotation over {kitti['segments']} segments of 100-800 m", highlight=False)


def _print_relation_errors(estimate: Path, relations_file: Path, max_diff: float, as_json: bool) -> None:
    """The relation metric of ``estimate`` against ``relations_file``, as a table or JSON."""
    from pipeline.relations import read_relations, trajectory_relation_errors

    result = trajectory_relation_errors(estimate, read_relations(relations_file), max_difference_s=max_diff)
    if as_json:
        console.print_json(json.dumps(result))
        return
    table = Table(show_edge=False, title=f"{estimate.name} against {relations_file.name}: {result['relations']} relations"
                  + (f" ({result['unmatched']} without both poses within {max_diff} s)" if result["unmatched"] else ""))
    for column in ("error", "mean", "std", "max"):
        table.add_column(column, justify="left" if column == "error" else "right")
    table.add_row("translational (m)", *(f"{result[f'translation_{k}_m']:.4f}" for k in ("mean", "std", "max")))
    table.add_row("rotational (deg)", *(f"{result[f'rotation_{k}_deg']:.4f}" for k in ("mean", "std", "max")))
    table.add_row("squared translational (m²)", f"{result['translation_squared_mean_m2']:.5f}",
                  f"{result['translation_squared_std_m2']:.5f}", "")
    table.add_row("squared rotational (deg²)", f"{result['rotation_squared_mean_deg2']:.4f}",
                  f"{result['rotation_squared_std_deg2']:.4f}", "")
    console.print(table)


@app.command("batch")
def batch(
    plan: Annotated[Path | None, typer.Argument(help="Batch plan (YAML: logs, backends, configs, grid, set, truth)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Batch folder: one run folder per run, batch.csv, batch.md")] = None,
    jobs: Annotated[int, typer.Option("--jobs", help="Runs at once (KISS-ICP uses two cores by itself)")] = 1,
    ray: Annotated[bool, typer.Option("--ray", help="Run each run as a Ray task on a local Ray of --jobs CPUs")] = False,
    ray_address: Annotated[str | None, typer.Option("--ray-address", help="A Ray cluster to run on (implies --ray)")] = None,
    report: Annotated[Path | None, typer.Option("--report", help="Rebuild the table and plots of this batch folder")] = None,
) -> None:
    """Run many logs x many configs (skipping runs a previous batch completed) into one comparison table."""
    from pipeline.batch.runner import report as rebuild, run_batch

    if report is not None:
        table = rebuild(report)
        console.print(f"{len(table)} runs: {report / 'batch.csv'}, {report / 'batch.md'}", highlight=False)
        return
    if plan is None or out is None:
        raise BadConfigError("slamkit batch PLAN.yaml --out BATCH_FOLDER (or slamkit batch --report BATCH_FOLDER)")
    with _batch_progress(jobs) as advance:
        result = run_batch(plan, out, jobs, ray or ray_address is not None, ray_address, advance)
    console.print(f"{len(result.specs)} runs: {len(result.skipped)} complete already, {len(result.outcomes)} run, "
                  f"{len(result.failed)} not ok; table {out / 'batch.md'}", highlight=False)
    for outcome in result.failed:
        err.print(f"[yellow]run {outcome.name}:[/] {escape(outcome.status)}", highlight=False)
    if result.failed:
        raise typer.Exit(1)


@contextmanager
def _batch_progress(jobs: int) -> Iterator[Callable]:
    """One line per finished run; on a terminal also a bar with the runs done, running, failed and time left."""
    failed = 0

    def line(outcome, done: int, total: int) -> None:  # noqa: ANN001 - an Outcome; imported with the batch
        nonlocal failed
        failed += outcome.status != "ok"
        err.print(f"batch: {done}/{total} done, {min(jobs, total - done)} running, {failed} not ok: {outcome.name} "
                  f"{outcome.status} in {outcome.seconds:.1f} s", highlight=False, markup=False)

    if not err.is_terminal:
        yield line
        return
    with Progress(TextColumn("batch"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[running]} running"),
                  TextColumn("{task.fields[failed]} not ok"), TimeRemainingColumn(), console=err, transient=True) as progress:
        task = progress.add_task("batch", total=None, failed=0, running=jobs)

        def bar(outcome, done: int, total: int) -> None:  # noqa: ANN001
            line(outcome, done, total)
            progress.update(task, completed=done, total=total, failed=failed, running=min(jobs, total - done))

        yield bar


_SENSORS = ("lidar", "laser", "rgbd", "stereo", "imu", "odometry")


def _simulate_landmark_world(out: Path, landmarks: int, duration: float | None, seed: int | None,
                             config: Path | None, overrides: list[str] | None) -> None:
    """``slamkit simulate --landmarks N``: the world's landmark log, its truth and landmarks beside it."""
    from pipeline.config import load_config
    from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world

    sets = [f"landmarks={landmarks}"] + ([] if seed is None else [f"seed={seed}"]) + \
        ([] if duration is None else [f"steps={max(1, int(duration))}"])
    cfg = load_config(config, sets + list(overrides or []), model=LandmarkWorldConfig)
    if out.suffix.lower() != ".txt":
        raise BadConfigError(f"--out {out}: a landmark world is a text log; name it world.txt")
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True)
    world = simulate_landmark_world(cfg, out)
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {len(world.landmarks)} landmarks, "
                  f"{len(world.poses)} frames, {world.sightings} sightings; truth in {out.with_suffix('.truth.tum')} "
                  f"and {out.with_suffix('.landmarks.csv')}", highlight=False)


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file or, with --landmarks, text log to write")],
    world: Annotated[str | None, typer.Option("--world", help="city, campus, park, corridor or hallway")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Seconds to simulate")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the world and every noise")] = None,
    sensors: Annotated[str | None, typer.Option("--sensors", help=f"Comma-separated subset of {','.join(_SENSORS)}")] = None,
    trajectory: Annotated[Path | None, typer.Option("--trajectory", help="TUM or KITTI poses to follow")] = None,
    lidar_beams: Annotated[int | None, typer.Option("--lidar-beams", help="16, 32, 64 or 128")] = None,
    lidar_rate: Annotated[float | None, typer.Option(
        "--lidar-rate", help="LiDAR sweeps published per second (keyframe thinning; it still turns at lidar.rate_hz)")] = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Also save a top-down PNG of the world and path")] = None,
    landmarks: Annotated[int | None, typer.Option(
        "--landmarks", help="Instead: a world of this many point landmarks as a landmark log (--out world.txt; "
        "--duration: frames, one a second; keys: slamkit config does not list them, see docs/simulator.md)")] = None,
    config: ConfigOption = None,
    overrides: SetOption = None,
) -> None:
    """Write a simulated drive (LiDAR, laser, cameras, IMU, odometry, exact ground truth) as MCAP,
    or with --landmarks a landmark world in Victoria Park's text format with its truth beside it."""
    if landmarks is not None:
        others = {"--world": world, "--sensors": sensors, "--trajectory": trajectory, "--lidar-beams": lidar_beams,
                  "--lidar-rate": lidar_rate, "--plot": plot}
        given = [name for name, value in others.items() if value is not None]
        if given:
            raise BadConfigError(f"--landmarks writes a landmark world; {', '.join(given)} belong to a simulated drive")
        _simulate_landmark_world(out, landmarks, duration, seed, config, overrides)
        return
    from pipeline.config import load_config
    from pipeline.simulation.config import SimulationConfig
    from pipeline.simulation.simulate import simulate as run_simulation

    flags = {"world": world, "duration_s": duration, "seed": seed, "motion.trajectory_file": trajectory,
             "lidar.beams": lidar_beams, "lidar.frame_rate_hz": lidar_rate}
    sets = [f"{key}={value}" for key, value in flags.items() if value is not None]
    if sensors is not None:
        chosen = {s.strip() for s in sensors.split(",") if s.strip()}
        unknown = chosen - set(_SENSORS)
        if unknown:
            raise BadConfigError(f"--sensors: unknown {', '.join(sorted(unknown))}; choose from {', '.join(_SENSORS)}")
        sets += [f"{name}.enabled={name in chosen}" for name in _SENSORS]
    cfg = load_config(config, sets + list(overrides or []), model=SimulationConfig)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True)
    with _progress_seconds(cfg.duration_s) as advance:
        result = run_simulation(cfg, out, progress=advance)
    counts = ", ".join(f"{topic} {n}" for topic, n in sorted(result.messages.items()))
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): world '{result.world.name}', "
                  f"{result.track.duration_s:.1f} s, {result.distance_m:.0f} m, {len(result.world.landmarks)} landmarks")
    console.print(f"  messages: {counts}", highlight=False)
    if plot is not None:
        from pipeline.simulation.plot import plot_world

        plot_world(result.world, result.track, plot)
        console.print(f"  plot: {plot}")


_GLOBAL_FLAGS = ("--debug", "--verbose", "-v")


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM (timeout, docker stop, Slurm) ends a run as Ctrl-C does: the frames done are written."""
    raise KeyboardInterrupt


def main() -> None:
    """Entry point of the console script."""
    arguments = sys.argv[1:]
    debug = "--debug" in arguments
    # --debug and -v work wherever they are given (click reads them only before the command).
    flags = [a for a in arguments if a in _GLOBAL_FLAGS]
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        code = app(args=flags + [a for a in arguments if a not in _GLOBAL_FLAGS], standalone_mode=False,
                   prog_name="slamkit")  # click returns a typer.Exit's code here
        sys.exit(code if isinstance(code, int) else 0)
    except SlamkitError as exc:
        err.print(f"[red]error:[/] {exc}", highlight=False)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)
    except (typer.Abort, typer.Exit) as exc:
        sys.exit(getattr(exc, "exit_code", 1))
    except _USAGE_ERRORS as exc:  # a wrong option or argument: click's own message and usage line
        exc.show()
        sys.exit(exc.exit_code)
    except Exception as exc:  # the last line of defence: never a bare traceback
        if debug:
            err.print_exception()
        err.print(f"[red]internal error:[/] {type(exc).__name__}: {exc} (rerun with --debug for the traceback; please report it)")
        sys.exit(INTERNAL_ERROR_EXIT)


if __name__ == "__main__":
    main()
