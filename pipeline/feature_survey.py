"""``slamkit features LOG``: the extractors over a whole log, counted per extractor and per frame,
and with ``score`` scored against the log's true landmarks (simulated logs)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import cast

import numpy as np

from features.scoring import Score
from pipeline.config import SlamkitConfig
from pipeline.errors import BadConfigError, BadLogError
from pipeline.feature_stage import FeatureStage
from pipeline.registry import ODOMETRY, odometry_class
from pipeline.sources import open_source
from pipeline.sources.truth_landmarks import TrueLandmarks, read_true_landmarks
from pipeline.stages import Odometry
from pipeline.types import LandmarkObservation, LaserScan, SensorFrame, SensorKind


# The kinds of true landmark each scored extractor finds: a detection is right near any of them
# (seen well or not), recall counts those the frame shows well enough (the extractor's visible()).
_FINDS = {"poles": ["pole", "trunk"], "corners": ["corner"]}


def survey(log_path: str | Path, config: SlamkitConfig, score: bool = False,
           progress: Callable[[Iterator, int | None], Iterator] | None = None,
           plot: Path | None = None, plot_frame: int = 0) -> dict:
    """Counts per extractor (total and per frame), seconds per frame, and scores when asked; with
    ``plot``, a picture of frame ``plot_frame`` of a 2D scan log with its features."""
    log_path = Path(log_path)
    source = open_source(log_path, config.source)
    if source.kind is SensorKind.LANDMARKS:
        raise BadConfigError(f"{log_path}: a landmark log has its features extracted already")
    stage = FeatureStage(config.features)
    usable = [e.name for e in stage.extractors if source.kind in e.kinds]
    if not usable:
        raise BadConfigError(f"{source.primary_topic} is a {source.kind.value} topic; none of the extractors "
                             f"{', '.join(config.features.extractors)} reads it")
    truth = read_true_landmarks(log_path) if score else None
    if score and truth is None:
        raise BadLogError(f"{log_path}: --score needs the true landmarks of a simulated log (attachment landmarks.json)")
    row = ODOMETRY.get(source.kind)
    odometry: Odometry | None = None if row is None else odometry_class(row[0])(row[2](config))
    counts: dict[str, list[int]] = {name: [] for name in usable}
    scores = {name: Score() for name in usable}
    seconds = 0.0
    plotted = False
    frames = cast(Iterator[SensorFrame], iter(source))  # not a landmark log: refused above
    if progress is not None:
        frames = progress(frames, source.frame_count)
    for frame in frames:
        # A 2D scan without beam times (CARMEN logs) has nothing to deskew: no odometry needed.
        skewed, step, true_pose = None, None, frame.ground_truth
        if odometry is not None and (not isinstance(frame.data, LaserScan) or frame.data.time_increment > 0):
            step = odometry.step(frame)
            true_pose = frame.truth_at(step.stamp_ns)  # the deskewed points' base is the step's
            skewed = odometry
        started = time.perf_counter()
        found = stage.observe(frame, skewed, step=step)
        seconds += time.perf_counter() - started
        for name, observations in found.items():
            counts[name].append(len(observations))
        if plot is not None and frame.index == plot_frame and source.kind is SensorKind.SCAN:
            _plot_scan(plot, stage.deskewed(frame, skewed, step), stage, found, log_path)
            plotted = True
        if truth is not None and true_pose is not None:
            _score(scores, stage, stage.deskewed(frame, skewed, step), found, truth, truth.in_base(true_pose.T))
    frames_seen = max((len(c) for c in counts.values()), default=0)
    if plot is not None and not plotted:
        raise BadConfigError(f"--plot-frame {plot_frame}: {log_path} has no such 2D scan (--plot draws a LaserScan "
                             f"frame; this log's {source.primary_topic} has {frames_seen} frames, from 0)")
    out: dict = {"log": str(log_path), "primary_topic": source.primary_topic, "frames": frames_seen,
                 "extract_ms_per_frame": 1000 * seconds / max(frames_seen, 1), "extractors": {}}
    for name, per_frame in counts.items():
        array = np.array(per_frame)
        entry = {"total": int(array.sum()), "per_frame_mean": float(array.mean()) if len(array) else 0.0,
                 "per_frame_min": int(array.min()) if len(array) else 0, "per_frame_max": int(array.max()) if len(array) else 0,
                 "per_frame": per_frame}
        if truth is not None and scores[name].frames:
            entry["score"] = scores[name].summary()
        out["extractors"][name] = entry
    return out


def _score(scores: dict[str, Score], stage: FeatureStage, deskewed: SensorFrame,
           found: dict[str, list[LandmarkObservation]], truth: TrueLandmarks, in_base: np.ndarray) -> None:
    """One frame's detections scored against the true landmarks it could show (in its base frame)."""
    kinds = np.asarray(truth.kinds)
    for name, observations in found.items():
        visible = stage.visible(name, deskewed, in_base[:, :2], truth.radii, kinds)
        if visible is not None:
            wanted = np.isin(kinds, _FINDS[name])
            scores[name].add(observations, in_base[wanted, :2], visible[wanted])


def _plot_scan(path: Path, frame, stage: FeatureStage, found: dict, log_path: Path) -> None:
    from features.scan2d import LineExtractor, scan_points
    from pipeline.plots import plot_scan_features

    points, _ = scan_points(frame, 80.0)
    segments: list = []
    for extractor in stage.extractors:
        if isinstance(extractor, LineExtractor):
            segments = extractor.segments(frame)
    plot_scan_features(path, points, segments, found, f"{log_path.name}, scan {frame.index}")
