"""The one place that wires the stages: source -> odometry -> (backend) -> outputs.

``run`` streams the log, times each stage, reports progress through a callback, and writes the
run folder at the end, or with whatever was computed when it is interrupted or a stage fails.
A landmark log (controls and observations, e.g. Victoria Park) skips odometry: its controls are
integrated as the odometry-only trajectory and fed to the backend with the observations.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from backends.config import BackendConfig
from pipeline.config import SlamkitConfig, config_as_yaml
from pipeline.errors import BadConfigError, SlamkitError
from pipeline.evaluation import evaluate, kitti_drift, landmark_map_errors
from pipeline.feature_stage import FeatureStage
from pipeline.geometry import invert_pose, planar_from_pose, planar_pose
from pipeline.odometry.kiss import KissOdometry
from pipeline.odometry.laser import LaserOdometry
from pipeline.mapping.scan_store import ScanStore
from pipeline.outputs import make_run_folder, write_json, write_text
from pipeline.report import write_report
from pipeline.run_folder import RunRecord, save_record, write_outputs
from pipeline.sources import open_source
from pipeline.sources.truth_landmarks import TrueLandmarks, read_true_landmarks
from pipeline.types import LandmarkFrame, LandmarkObservation, OdometryStep, SensorFrame, SensorKind

if TYPE_CHECKING:  # the backends are imported when chosen: gtsam, open3d and scipy.stats cost seconds of start-up
    from backends.ekf_backend import EkfSlamBackend
    from backends.ekf_localization import EkfLocalizationBackend
    from backends.graph_backend import GraphSlamBackend
    from backends.lidar_graph import LidarGraphBackend

log = logging.getLogger(__name__)
BACKENDS = ("none", "ekf", "graph")
_LIDAR_CONTROL_SCALE = 3.0


@dataclass
class RunResult:
    """What a run produced: its folder, the odometry steps, truth where the log had it, metrics."""

    folder: Path
    steps: list[OdometryStep] = field(default_factory=list)
    truth: list[tuple[int, np.ndarray]] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    interrupted: str | None = None
    estimator: EkfSlamBackend | EkfLocalizationBackend | GraphSlamBackend | LidarGraphBackend | None = None
    scans: ScanStore | None = None
    planar: bool = False
    sweep_graph: bool = False  # the estimator is the LiDAR pose graph: it takes whole sweeps, and has loop closures


def drift_metrics(steps: list[OdometryStep], truth: list[tuple[int, np.ndarray]]) -> dict:
    """Distance travelled and, against truth at the same stamps, final and mean translation error.

    Both trajectories are expressed from their first pose (origin alignment), as odometry starts
    where the robot stood; ``drift_percent`` is the final error over the distance, and
    ``kitti_drift_percent`` the KITTI devkit's mean relative error over 100-800 m segments (when the
    drive is at least 100 m long).
    """
    if len(steps) < 2:
        return {}
    est = np.stack([s.T_odom_base for s in steps])
    out: dict = {"distance_m": float(np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1).sum())}
    truth_at = dict(truth)
    paired = [(s.T_odom_base, truth_at[s.stamp_ns]) for s in steps if s.stamp_ns in truth_at]
    if len(paired) >= 2:
        e0, g0 = invert_pose(paired[0][0]), invert_pose(paired[0][1])
        errors = np.array([np.linalg.norm((e0 @ e)[:3, 3] - (g0 @ g)[:3, 3]) for e, g in paired])
        est_matched, gt = np.stack([e for e, _ in paired]), np.stack([g for _, g in paired])
        distance = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
        out.update({"truth_distance_m": distance, "final_error_m": float(errors[-1]),
                    "mean_error_m": float(errors.mean()), "drift_percent": 100 * float(errors[-1]) / max(distance, 1e-9)})
        kitti_t, kitti_r, segments = kitti_drift(est_matched, gt)
        if segments:
            out.update({"kitti_drift_percent": kitti_t, "kitti_rotation_deg_per_m": kitti_r, "kitti_segments": segments})
    return out


def run(log_path: str | Path, config: SlamkitConfig, backend: str = "none", out_root: str | Path = "runs",
        progress: Callable[[Iterator, int | None], Iterator] | None = None) -> RunResult:
    """Run the pipeline over one log and write its run folder."""
    if backend not in BACKENDS:
        raise BadConfigError(f"--backend {backend}: available backends: {', '.join(BACKENDS)}")
    log_path = Path(log_path)
    source = open_source(log_path, config.source)
    odometry: KissOdometry | LaserOdometry | ControlIntegrator
    if source.kind is SensorKind.LANDMARKS:
        odometry = ControlIntegrator()
    elif backend == "graph" and source.kind is not SensorKind.LIDAR:
        raise BadConfigError(f"--backend graph runs landmark logs (victoria_park.txt) and LiDAR logs; {source.primary_topic} "
                             f"is a {source.kind.value} topic: use --backend none")
    elif backend == "ekf" and source.kind is not SensorKind.LIDAR:
        raise BadConfigError(f"--backend ekf needs landmark observations; {source.primary_topic} is a "
                             f"{source.kind.value} topic and landmark extraction from it is not built yet "
                             "(run a LiDAR log, a landmark log such as victoria_park.txt, or --backend none)")
    elif source.kind is SensorKind.LIDAR:
        odometry = KissOdometry(config.odometry)
    elif source.kind is SensorKind.SCAN:
        odometry = LaserOdometry(config.odometry.laser)
    else:
        raise BadConfigError(f"primary topic {source.primary_topic} is a camera; visual odometry is not built yet: "
                             "pick a PointCloud2 or LaserScan topic with --topic")
    folder = make_run_folder(Path(out_root), log_path)
    result = RunResult(folder, planar=source.kind in (SensorKind.LANDMARKS, SensorKind.SCAN))
    if config.mapping.enabled and source.kind is not SensorKind.LANDMARKS:
        result.scans = ScanStore(config.mapping.frame_voxel_m)
    true_landmarks = read_true_landmarks(log_path) if source.kind is SensorKind.LIDAR and backend != "none" else None
    result.estimator, result.sweep_graph = _estimator(config, backend, source.kind)
    observes = result.estimator is not None and source.kind is SensorKind.LIDAR and (
        backend == "ekf" or config.backend.loop.landmarks)
    features = FeatureStage(config.features) if observes else None
    write_text(folder / "config.yaml", config_as_yaml(config))
    frames: Iterator = iter(source)
    if progress is not None:
        frames = progress(frames, source.frame_count)
    started = time.perf_counter()
    try:
        for frame in frames:
            step = odometry.step(frame)
            if result.scans is not None and odometry.last_points_base is not None:
                result.scans.add(len(result.steps), odometry.last_points_base, odometry.sensor_origin_base, result.planar)
            result.steps.append(step)
            if isinstance(frame, LandmarkFrame):
                if result.estimator is not None:
                    result.estimator.process(frame.index, frame.stamp_ns, frame.control, frame.observations,
                                             frame.scanned, frame.ground_truth)
                if frame.ground_truth is not None:
                    result.truth.append((step.stamp_ns, planar_pose(*frame.ground_truth)))
            else:
                if frame.ground_truth is not None and frame.T_base_sensor is not None:
                    result.truth.append((step.stamp_ns, frame.ground_truth.T))
                if result.sweep_graph:
                    poles = () if features is None else tuple(
                        o for found in features.observe(frame, odometry, landmarks_only=True).values() for o in found)
                    result.estimator.process_sweep(step.stamp_ns, step, odometry.last_points_base, poles)
                elif features is not None and result.estimator is not None:
                    observations = tuple(o for found in features.observe(frame, odometry, landmarks_only=True).values()
                                         for o in found)
                    if true_landmarks is not None and frame.ground_truth is not None:
                        observations = _label(observations, true_landmarks.in_base(frame.ground_truth.T)[:, :2],
                                              true_landmarks.ids)
                    result.estimator.process(len(result.steps) - 1, step.stamp_ns, step, observations, True,
                                             _truth_in_odometry_frame(result.truth, frame))
    except KeyboardInterrupt:
        result.interrupted = "interrupted by the user"
    except SlamkitError as exc:
        result.interrupted = f"stopped by an error: {exc}"
    elapsed = time.perf_counter() - started
    result.metrics = {
        "log": str(log_path), "primary_topic": source.primary_topic, "backend": backend,
        "frames": len(result.steps), "runtime_s": elapsed, "frames_per_second": len(result.steps) / max(elapsed, 1e-9),
        "initial_guess": dict(Counter(step.guess for step in result.steps)),
        **_odometry_metrics(odometry),
        "interrupted": result.interrupted, **drift_metrics(result.steps, result.truth),
    }
    if result.estimator is not None:
        result.metrics["estimator"] = _estimator_metrics(result, true_landmarks)
    _write(result, config)
    if result.interrupted and not result.interrupted.startswith("interrupted"):
        log.error("%s; the run folder %s holds the %d frames processed", result.interrupted, folder, len(result.steps))
    return result


def _estimator_metrics(result: RunResult, true_landmarks: TrueLandmarks | None) -> dict:
    """The estimator's own figures, and against truth (in the frame it started in): its position
    error beside the odometry's, and its map against the true landmarks."""
    estimator = result.estimator
    assert estimator is not None
    metrics = estimator.metrics()
    if not (estimator.trajectory and result.truth):
        return metrics
    origin = invert_pose(result.truth[0][1])
    truth_here = [(stamp, origin @ T) for stamp, T in result.truth]
    metrics.update(_estimate_errors([(p.stamp_ns, planar_pose(*p.pose)) for p in estimator.trajectory], truth_here))
    odometry_only = _estimate_errors([(st.stamp_ns, st.T_odom_base) for st in result.steps], truth_here)
    if odometry_only and "position_rmse_m" in metrics:
        metrics.update({"odometry_position_rmse_m": odometry_only["position_rmse_m"],
                        "error_ratio_to_odometry": metrics["position_rmse_m"] / max(odometry_only["position_rmse_m"], 1e-9)})
    if true_landmarks is not None:
        mapped = np.array([[lm["x"], lm["y"]] for lm in estimator.landmark_table()]).reshape(-1, 2)
        true_xy = (true_landmarks.positions @ origin[:3, :3].T + origin[:3, 3])[:, :2]
        metrics.update(landmark_map_errors(mapped, true_xy))
    return metrics


def _estimator(config: SlamkitConfig, backend: str, kind: SensorKind
               ) -> tuple[EkfSlamBackend | EkfLocalizationBackend | GraphSlamBackend | LidarGraphBackend | None, bool]:
    """The chosen backend (imported only now), and whether it is the LiDAR pose graph fed whole sweeps."""
    known = {"known": True, "unknown": False}.get(config.backend.association, kind is SensorKind.LANDMARKS)
    if backend == "graph" and kind is SensorKind.LIDAR:
        from backends.lidar_graph import LidarGraphBackend

        scale = config.backend.control_covariance_scale if "control_covariance_scale" in config.backend.model_fields_set \
            else _LIDAR_CONTROL_SCALE
        return LidarGraphBackend(config.backend.loop, scale, config.backend.observation_covariance_scale), True
    if backend == "graph":
        from backends.graph_backend import GraphSlamBackend

        return GraphSlamBackend(config.backend, known_correspondence=known), False
    if backend == "ekf":
        backend_config = _backend_config(config, kind)
        if backend_config.map is not None:
            from backends.ekf_localization import EkfLocalizationBackend, read_landmark_map

            return EkfLocalizationBackend(backend_config, read_landmark_map(Path(backend_config.map)), known), False
        from backends.ekf_backend import EkfSlamBackend

        return EkfSlamBackend(backend_config, known_correspondence=known), False
    return None, False


def _backend_config(config: SlamkitConfig, kind: SensorKind) -> BackendConfig:
    """The backend's config; for a spinning LiDAR the view where landmarks are expected is all
    around, out to a little short of the pole extractor's range, unless the user said otherwise."""
    backend = config.backend
    if kind is SensorKind.LIDAR:
        given = backend.model_fields_set
        changes = {"view_fov_deg": 360.0} if "view_fov_deg" not in given else {}
        if "view_range_m" not in given:
            changes["view_range_m"] = 0.8 * config.features.poles.max_range_m
        if "control_covariance_scale" not in given:
            # Each KISS-ICP step's covariance matches its own error, but consecutive errors are
            # correlated, which a filter taking them as white noise does not know: on the simulated
            # park (20 s) NEES fell from 6.6 to 2.5 (dof 3), 97% of frames in the band, with x3.
            changes["control_covariance_scale"] = _LIDAR_CONTROL_SCALE
        backend = backend.model_copy(update=changes)
    return backend


def _label(observations: tuple[LandmarkObservation, ...], true_xy: np.ndarray, ids: np.ndarray,
           max_distance: float = 0.3) -> tuple[LandmarkObservation, ...]:
    """Observations tagged with the id of the true landmark within ``max_distance`` (a simulated
    log's truth), so an unknown-correspondence run can be scored; the filter does not read them."""
    labelled = []
    for obs in observations:
        distance = np.linalg.norm(true_xy - obs.z, axis=1)
        j = int(distance.argmin())
        labelled.append(replace(obs, landmark_id=int(ids[j])) if distance[j] <= max_distance else obs)
    return tuple(labelled)


def _truth_in_odometry_frame(truth: list[tuple[int, np.ndarray]], frame: SensorFrame) -> np.ndarray | None:
    """The frame's true planar pose in the frame the estimator starts in (the base at the first truth)."""
    if frame.ground_truth is None or not truth:
        return None
    return planar_from_pose(invert_pose(truth[0][1]) @ frame.ground_truth.T)


class ControlIntegrator:
    """The odometry stage of a landmark log: its controls composed into the odometry-only trajectory."""

    def __init__(self) -> None:
        self.T = np.eye(4)

    def step(self, frame: LandmarkFrame) -> OdometryStep:
        self.T = self.T @ frame.control.T_delta
        return OdometryStep(frame.index, frame.stamp_ns, self.T, frame.control.T_delta, frame.control.covariance,
                            guess="log_control")


def _estimate_errors(estimate: list[tuple[int, np.ndarray]], truth: list[tuple[int, np.ndarray]]) -> dict:
    """Position error of the estimator against truth at the same stamps (no alignment: both start at the truth's origin)."""
    truth_at = dict(truth)
    errors = np.array([np.linalg.norm(T[:2, 3] - truth_at[stamp][:2, 3]) for stamp, T in estimate if stamp in truth_at])
    if errors.size == 0:
        return {}
    return {"position_rmse_m": float(np.sqrt(np.mean(errors ** 2))), "final_error_m": float(errors[-1])}


def _odometry_metrics(odometry: KissOdometry | LaserOdometry) -> dict:
    """How the LiDAR odometry deskewed, and which frames it judged lost, recovered or degenerate."""
    if isinstance(odometry, KissOdometry):
        return {"deskewed_frames": odometry.times.deskewed, "imu_deskewed_frames": odometry.times.imu_deskewed,
                "continuous_time_frames": odometry.times.continuous,
                "deskew_skipped": odometry.times.skipped, "robustness": odometry.robustness.metrics()}
    return {}


def record_of(result: RunResult) -> RunRecord:
    """What the run folder's outputs are made from."""
    record = RunRecord(result.steps, result.planar, truth=result.truth, scans=result.scans, metrics=result.metrics)
    estimator = result.estimator
    if estimator is not None and len(estimator.trajectory) == len(result.steps):
        record.estimate_poses = np.stack([r.T if r.T is not None else planar_pose(*r.pose) for r in estimator.trajectory])
        record.estimate_covariances = np.stack([r.covariance for r in estimator.trajectory])
        record.landmarks = estimator.landmark_table()
        record.observations = estimator.associations
        record.nees, record.nis = estimator.nees, estimator.nis
        if result.sweep_graph:
            record.loop_closures = [(c.old, c.new, c.T_old_new, c.covariance) for c in estimator.closures]
    return record


def _write(result: RunResult, config: SlamkitConfig) -> None:
    """Every output, the record for ``slamkit export``, then metrics.json last: a folder with
    metrics.json is complete."""
    record = record_of(result)
    started = time.perf_counter()
    write_outputs(result.folder, record, config.mapping, {"tum", *config.output.formats})
    save_record(result.folder, record)
    if record.truth and record.steps:
        result.metrics["evaluation"] = _evaluation(result.folder)
    result.metrics["output_seconds"] = time.perf_counter() - started
    if record.scans is not None:
        result.metrics["map_points_kept"] = record.scans.point_count
    write_report(result.folder, result.metrics)
    write_json(result.folder / "metrics.json", result.metrics)


def _evaluation(folder: Path) -> dict:
    """evo's APE (SE(3)-aligned) and the KITTI drift of the estimate against the log's ground truth."""
    try:
        report = evaluate(folder / "trajectory.tum", folder / "ground_truth.tum")
    except SlamkitError as exc:
        return {"error": str(exc)}
    return {"ape_rmse_m": report["ape_m"]["rmse"], "ape_max_m": report["ape_m"]["max"], "matched_poses": report["matched_poses"],
            "kitti_drift_percent": report["kitti"]["drift_percent"], "kitti_segments": report["kitti"]["segments"]}
