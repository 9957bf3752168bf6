"""The run folder: one RunRecord of what a run computed, every output written from it, and the
record saved beside them (``record.npz``, the ``scans/`` chunks) so ``slamkit export`` can write any output
again, with other settings, without running the log again.

Outputs: ``trajectory.{tum,kitti,csv}`` (the estimate; the CSV with the planar covariance when an
estimator gives one), ``odometry.{tum,kitti}``, ``ground_truth.{tum,kitti}``, ``landmarks.{csv,json,ply}``,
``map.{ply,pcd}``, ``occupancy.{pgm,yaml}``, ``pose_graph.g2o``, ``results.mcap``, ``consistency.csv``,
``trajectory.png``, ``errors.png``, ``metrics.json`` and ``report.md``. Each file is complete or
absent: all are written to a temporary name and renamed.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import BadConfigError
from pipeline.g2o import write_planar_graph, write_se3_graph
from pipeline.geometry import invert_pose, planar_from_pose
from pipeline.mapping.cloud_map import assemble, write_point_cloud
from pipeline.mapping.config import MappingConfig
from pipeline.mapping.dense import KeyframeImages
from pipeline.mapping.occupancy import OccupancyGrid, build_grid, write_map_server
from pipeline.mapping.scan_store import INDEX, KeptScan, ScanStore
from pipeline.output_config import FORMATS
from pipeline.outputs import (atomic_write_bytes, write_json, write_kitti, write_landmarks, write_coloured_points, write_text,
                              write_trajectory_csv, write_tum)
from pipeline.plot_worker import Drawing
from pipeline.types import LandmarkObservation, OdometryStep, Trajectory


@dataclass
class RunRecord:
    """Everything the outputs are made from."""

    steps: list[OdometryStep]
    planar: bool  # the poses live in the plane (a 2D laser or a landmark log)
    estimate_poses: np.ndarray | None = None  # (F, 4, 4) the estimator's poses (None: odometry is the estimate)
    estimate_covariances: np.ndarray | None = None  # (F, 3, 3) planar covariance per pose
    truth: list[tuple[int, np.ndarray]] = field(default_factory=list)
    landmarks: list[dict] = field(default_factory=list)
    observations: list[tuple[int, int, LandmarkObservation]] = field(default_factory=list)  # (frame, landmark id, z)
    nees: list[float] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    scans: ScanStore | None = None
    metrics: dict = field(default_factory=dict)
    loop_closures: list[tuple[int, int, np.ndarray, np.ndarray]] = field(default_factory=list)  # (old, new, T, 6x6 cov)
    sparse_points: np.ndarray | None = None  # (N, 3) a visual map's points, with their RGB colours
    sparse_colours: np.ndarray | None = None
    images: KeyframeImages | None = None  # an RGB-D log's keyframes for the dense map

    @property
    def stamps(self) -> np.ndarray:
        return np.array([s.stamp_ns for s in self.steps], dtype=np.int64)

    def odometry(self) -> Trajectory:
        return Trajectory(self.stamps, np.stack([s.T_odom_base for s in self.steps]), "odom")

    def estimate(self) -> Trajectory:
        poses = self.estimate_poses if self.estimate_poses is not None else np.stack([s.T_odom_base for s in self.steps])
        return Trajectory(self.stamps, poses, "map")

    def ground_truth(self) -> Trajectory | None:
        if not self.truth:
            return None
        stamps, poses = zip(*self.truth)
        return Trajectory(np.array(stamps), np.stack(poses), "map")


def write_outputs(folder: Path, record: RunRecord, mapping: MappingConfig, formats: Iterable[str] = FORMATS) -> list[Path]:
    """Write the chosen outputs of ``record`` into ``folder``; returns the files written."""
    formats = set(formats)
    written: list[Path] = []
    if not record.steps:
        return written
    estimate, odometry, truth = record.estimate(), record.odometry(), record.ground_truth()
    if "tum" in formats:
        written += [write_tum(folder / "trajectory.tum", estimate), write_tum(folder / "odometry.tum", odometry)]
        written += [write_tum(folder / "ground_truth.tum", truth)] if truth is not None else []
    if "kitti" in formats:
        written += [write_kitti(folder / "trajectory.kitti", estimate), write_kitti(folder / "odometry.kitti", odometry)]
        written += [write_kitti(folder / "ground_truth.kitti", truth)] if truth is not None else []
    if "csv" in formats:
        written.append(write_trajectory_csv(folder / "trajectory.csv", estimate, record.estimate_covariances))
        if record.nees or record.nis:
            written.append(_write_consistency(folder / "consistency.csv", record.nees, record.nis))
    if "landmarks" in formats and record.landmarks:
        written += write_landmarks(folder, record.landmarks)
    # The figures go to the drawing process first, so it draws while the maps are built here.
    figures = [_error_figure(folder, record, estimate, odometry)] if "plots" in formats else []
    poses = {i: T for i, T in enumerate(estimate.poses)}
    cloud = grid = None
    if record.scans is not None and len(record.scans) and formats & {"occupancy", "mcap", "plots"}:
        grid = build_grid(record.scans, poses, mapping)
        if grid is not None and "occupancy" in formats:
            written += write_map_server(folder, grid)
    if "plots" in formats:
        figures.append(_map_figure(folder, record, estimate, odometry, grid))
    if record.scans is not None and len(record.scans) and formats & {"ply", "pcd", "mcap"}:
        cloud = assemble(record.scans, poses, mapping.map_voxel_m)
        written += [write_point_cloud(folder / f"map.{suffix}", cloud) for suffix in ("ply", "pcd") if suffix in formats]
    if "ply" in formats and record.sparse_points is not None and len(record.sparse_points):
        colours = record.sparse_colours if record.sparse_colours is not None else np.zeros_like(record.sparse_points)
        written.append(write_coloured_points(folder / "sparse_map.ply", record.sparse_points, colours.astype(np.uint8)))
    if "ply" in formats and mapping.dense and record.images is not None and record.images.kept:
        from pipeline.mapping.dense import fuse

        dense = fuse(record.images, poses, mapping)
        written.append(write_coloured_points(folder / "dense_map.ply", dense[:, :3], dense[:, 3:].round().astype(np.uint8)))
    if "g2o" in formats:
        written.append(_write_graph(folder / "pose_graph.g2o", record, estimate))
    if "mcap" in formats:
        # Here, not at the top: Foxglove's protobuf schemas take 40 ms to import, before the first frame otherwise.
        from pipeline.mapping.results_mcap import write_results_mcap

        # The truth where the estimate starts, so both begin together in Foxglove's map frame.
        written.append(write_results_mcap(folder / "results.mcap", estimate, _truth_from_start(record), record.landmarks,
                                          cloud, grid))
    return written + [figure.path() for figure in figures if figure is not None]


def _write_graph(path: Path, record: RunRecord, estimate: Trajectory) -> Path:
    landmarks = {lm["id"]: np.array([lm["x"], lm["y"]]) for lm in record.landmarks}
    observations = [o for o in record.observations if o[1] in landmarks]
    if not record.planar:
        return write_se3_graph(path, estimate.poses, record.steps, record.loop_closures, observations, landmarks)
    planar = np.array([planar_from_pose(T) for T in estimate.poses])
    return write_planar_graph(path, planar, record.steps, observations, landmarks, record.loop_closures)


def _write_consistency(path: Path, nees: list[float], nis: list[float]) -> Path:
    """NEES per frame (when truth was given) and NIS per correction, one column each."""
    rows = max(len(nees), len(nis))
    lines = ["index,nees,nis"] + [f"{i},{nees[i] if i < len(nees) else ''},{nis[i] if i < len(nis) else ''}"
                                  for i in range(rows)]
    return write_text(path, "\n".join(lines) + "\n")


def _truth_from_start(record: RunRecord) -> Trajectory | None:
    """The log's truth expressed from its first pose: the frame the estimate starts in."""
    truth = record.ground_truth()
    if truth is None:
        return None
    return Trajectory(truth.stamps_ns, invert_pose(truth.poses[0]) @ truth.poses, truth.frame_id)


def _xy(trajectory: Trajectory | None) -> np.ndarray | None:
    return None if trajectory is None else trajectory.poses[:, :2, 3]


def _map_figure(folder: Path, record: RunRecord, estimate: Trajectory, odometry: Trajectory,
                grid: OccupancyGrid | None) -> Drawing:
    """trajectory.png: the estimate (the odometry beside it when an estimator ran, the truth from the
    first frame), the landmarks with their ellipses, over the occupancy grid."""
    lms = record.landmarks
    means = np.array([[lm["x"], lm["y"]] for lm in lms]) if lms else None
    covs = np.array([[[lm["cov_xx"], lm["cov_xy"]], [lm["cov_xy"], lm["cov_yy"]]] for lm in lms]) if lms else None
    occupancy = None
    if grid is not None:  # the map under the path: free white, occupied black, unobserved left blank
        height, width = grid.log_odds.shape
        x0, y0 = grid.origin_xy
        occupancy = (np.where(grid.observed, grid.probabilities(), np.nan),
                     (x0, x0 + width * grid.resolution, y0, y0 + height * grid.resolution))
    return Drawing("plot_map", folder / "trajectory.png", _xy(estimate),
                   _xy(odometry) if record.estimate_poses is not None else None, _xy(_truth_from_start(record)), means, covs,
                   occupancy=occupancy)


def _error_figure(folder: Path, record: RunRecord, estimate: Trajectory, odometry: Trajectory) -> Drawing | None:
    """errors.png: the distance to the truth over time (the odometry's too when an estimator ran);
    None without truth at the frames."""
    if record.truth is None or not record.truth:
        return None
    origin = invert_pose(record.truth[0][1])  # the estimate starts at the origin of the first frame
    truth_at = dict(record.truth)
    stamps = record.stamps  # made from the steps at each use: once here, not once per frame
    keep = [i for i, s in enumerate(stamps) if int(s) in truth_at]
    if not keep:
        return None
    T_truth = origin @ np.stack([truth_at[int(stamps[i])] for i in keep])
    times = (stamps[keep] - stamps[keep[0]]) / 1e9
    curves = {"estimate": np.linalg.norm(estimate.poses[keep, :3, 3] - T_truth[:, :3, 3], axis=1)}
    if record.estimate_poses is not None:
        curves["odometry only"] = np.linalg.norm(odometry.poses[keep, :3, 3] - T_truth[:, :3, 3], axis=1)
    return Drawing("plot_errors", folder / "errors.png", times, curves)


def save_record(folder: Path, record: RunRecord) -> list[Path]:
    """``record.npz`` (steps, estimate, truth, observations, consistency), ``landmarks.json`` and
    ``scans/`` (the kept points per frame, in chunks, with their index): what ``load_record`` reads
    back; nothing for a run that stopped before its first frame."""
    steps = record.steps
    if not steps:
        return []
    arrays = {
        "stamps": record.stamps, "T_odom_base": np.stack([s.T_odom_base for s in steps]),
        "T_delta": np.stack([s.T_delta for s in steps]), "covariance": np.stack([s.covariance for s in steps]),
        "planar": np.array(record.planar), "nees": np.asarray(record.nees, float), "nis": np.asarray(record.nis, float),
        "truth_stamps": np.array([t for t, _ in record.truth], dtype=np.int64),
        "truth_poses": np.stack([T for _, T in record.truth]) if record.truth else np.zeros((0, 4, 4)),
        "obs_frame": np.array([o[0] for o in record.observations], dtype=np.int64),
        "obs_landmark": np.array([o[1] for o in record.observations], dtype=np.int64),
        "obs_z": np.array([o[2].z for o in record.observations]).reshape(-1, 2),
        "obs_R": np.array([o[2].R for o in record.observations]).reshape(-1, 2, 2),
        "loop_frames": np.array([(a, b) for a, b, _, _ in record.loop_closures], dtype=np.int64).reshape(-1, 2),
        "loop_T": np.array([T for _, _, T, _ in record.loop_closures]).reshape(-1, 4, 4),
        "loop_covariance": np.array([C for _, _, _, C in record.loop_closures]).reshape(-1, 6, 6),
    }
    if record.sparse_points is not None:
        arrays["sparse_points"] = record.sparse_points
        arrays["sparse_colours"] = (record.sparse_colours if record.sparse_colours is not None
                                    else np.zeros_like(record.sparse_points, np.uint8))
    if record.estimate_poses is not None:
        arrays["estimate_poses"] = record.estimate_poses
    if record.estimate_covariances is not None:
        arrays["estimate_covariances"] = record.estimate_covariances
    paths = [_save_npz(folder / "record.npz", arrays)]
    if record.landmarks:
        paths.append(write_json(folder / "landmarks.json", {"landmarks": record.landmarks}))
    if record.scans is not None and len(record.scans):
        if record.scans.folder is None:  # a store kept in memory (read from an older run folder): on disk now
            record.scans.folder = folder / SCANS
        index = record.scans.finish()
        assert index is not None
        paths.append(index)
    return paths


KEYFRAME_IMAGES = "keyframes"  # the run folder's RGB-D keyframes, for the dense map
SCANS = "scans"  # the run folder's kept scans, in chunks (pipeline.mapping.scan_store)


def load_record(folder: Path) -> RunRecord:
    """The record a run saved in ``folder`` (errors name the missing file)."""
    path = folder / "record.npz"
    if not path.is_file():
        raise BadConfigError(f"{folder}: not a run folder of this version (no record.npz); run the log again with slamkit run")
    with np.load(path) as data:
        steps = [OdometryStep(i, int(t), T, D, C) for i, (t, T, D, C) in
                 enumerate(zip(data["stamps"], data["T_odom_base"], data["T_delta"], data["covariance"]))]
        record = RunRecord(steps, bool(data["planar"]), data["estimate_poses"] if "estimate_poses" in data else None,
                           data["estimate_covariances"] if "estimate_covariances" in data else None,
                           list(zip(data["truth_stamps"].tolist(), data["truth_poses"])), nees=data["nees"].tolist(),
                           nis=data["nis"].tolist())
        record.observations = [(int(f), int(j), LandmarkObservation(z, R)) for f, j, z, R in
                               zip(data["obs_frame"], data["obs_landmark"], data["obs_z"], data["obs_R"])]
        if "loop_frames" in data:
            record.loop_closures = [(int(a), int(b), T, C) for (a, b), T, C in
                                    zip(data["loop_frames"], data["loop_T"], data["loop_covariance"])]
        if "sparse_points" in data:
            record.sparse_points, record.sparse_colours = data["sparse_points"], data["sparse_colours"]
    if (folder / KEYFRAME_IMAGES).is_dir():
        record.images = KeyframeImages.read(folder / KEYFRAME_IMAGES)
    if (folder / "landmarks.json").is_file():
        record.landmarks = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    if (folder / "metrics.json").is_file():
        record.metrics = json.loads((folder / "metrics.json").read_text())
    if (folder / SCANS / INDEX).is_file():
        record.scans = ScanStore.read(folder / SCANS)
    elif (folder / "scans.npz").is_file():  # a run folder from before the scans were kept in chunks
        with np.load(folder / "scans.npz") as data:
            store = ScanStore(float(data["voxel_m"]))
            starts = np.concatenate(([0], np.cumsum(data["counts"])))
            for i, a, b, o, p in zip(data["index"], starts[:-1], starts[1:], data["origins"], data["planar"]):
                store.pending.append(KeptScan(int(i), data["points"][a:b], o, bool(p)))
            store.scan_count, store.point_count = len(store.pending), int(starts[-1])
        record.scans = store
    return record


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)  # type: ignore[arg-type]  # numpy's stub reads **kwds as its allow_pickle
    return atomic_write_bytes(path, buffer.getvalue())
