"""Trajectory accuracy against a reference: association, aligned ATE, the KITTI devkit metric,
and ``evaluate`` (``slamkit eval``), whose APE and RPE are computed by evo's library.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import BadDataError


def associate(stamps: np.ndarray, reference_stamps: np.ndarray, max_difference_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into stamps, into reference_stamps) of the nearest pairs within ``max_difference_ns``.

    ``stamps`` must be sorted.
    """
    right = np.clip(np.searchsorted(stamps, reference_stamps), 1, max(len(stamps) - 1, 1))
    left = right - 1
    nearest = np.where(np.abs(stamps[left] - reference_stamps) <= np.abs(stamps[right] - reference_stamps), left, right)
    close = np.abs(stamps[nearest] - reference_stamps) <= max_difference_ns
    return nearest[close], np.flatnonzero(close)


def aligned_ate_rmse(positions: np.ndarray, reference: np.ndarray) -> float:
    """RMSE of positions after the rigid alignment (rotation and translation, no scale) that fits
    them best to the reference (Umeyama); works for 2D or 3D positions."""
    if len(positions) < 2 or positions.shape != reference.shape:
        raise BadDataError(f"ATE needs two matched trajectories of equal shape, got {positions.shape} and {reference.shape}")
    mean_p, mean_r = positions.mean(axis=0), reference.mean(axis=0)
    U, _, Vt = np.linalg.svd((reference - mean_r).T @ (positions - mean_p))
    D = np.eye(positions.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    aligned = (positions - mean_p) @ R.T + mean_r
    return float(np.sqrt(np.mean(np.sum((aligned - reference) ** 2, axis=1))))


KITTI_SEGMENTS_M = (100, 200, 300, 400, 500, 600, 700, 800)


def kitti_drift(poses: np.ndarray, reference: np.ndarray, step: int = 10,
                lengths: tuple[int, ...] = KITTI_SEGMENTS_M) -> tuple[float, float, int]:
    """The KITTI odometry devkit's metric: translation error in percent and rotation error in
    degrees per metre, averaged over every segment of the given lengths (starting every ``step``
    frames) that the reference trajectory covers; and how many segments there were.

    ``poses`` and ``reference`` are matched (N, 4, 4) arrays. As in the devkit, a segment runs
    from its first frame to the first frame at least ``length`` metres further along the reference.
    """
    if poses.shape != reference.shape or len(poses) < 2:
        raise BadDataError(f"KITTI drift needs matched trajectories, got {poses.shape} and {reference.shape}")
    travelled = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(reference[:, :3, 3], axis=0), axis=1))))
    t_errors, r_errors = [], []
    for first in range(0, len(poses), step):
        for length in lengths:
            last = int(np.searchsorted(travelled, travelled[first] + length))
            if last >= len(poses):
                continue
            delta_ref = np.linalg.inv(reference[first]) @ reference[last]
            delta_est = np.linalg.inv(poses[first]) @ poses[last]
            error = np.linalg.inv(delta_est) @ delta_ref
            t_errors.append(np.linalg.norm(error[:3, 3]) / length)
            angle = np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1.0, 1.0))
            r_errors.append(np.degrees(angle) / length)
    if not t_errors:
        return float("nan"), float("nan"), 0
    return 100 * float(np.mean(t_errors)), float(np.mean(r_errors)), len(t_errors)


def rpe_by_seconds(est: np.ndarray, ref: np.ndarray, stamps_s: np.ndarray, delta_s: float) -> dict[str, float]:
    """RPE (translation) over pose pairs ``delta_s`` apart: evo's definition, |trans((Q_i^-1 Q_j)^-1 (P_i^-1 P_j))|,
    with j the first pose at least ``delta_s`` after i and the next pair starting at j (evo's
    consecutive pairs, ``all_pairs=False``). Written here because evo's RPE has no time unit (its
    FilterException: "unsupported delta unit: Unit.seconds"); the statistics carry evo's names."""
    pairs, i = [], 0
    while True:
        j = int(np.searchsorted(stamps_s, stamps_s[i] + delta_s - 1e-9))
        if j >= len(stamps_s):
            break
        pairs.append((i, j))
        i = j
    if not pairs:
        return {"error": f"no pose pairs {delta_s} s apart"}
    i, j = (np.array(p) for p in zip(*pairs))
    inv = np.linalg.inv
    errors = np.linalg.norm((inv(inv(ref[i]) @ ref[j]) @ (inv(est[i]) @ est[j]))[:, :3, 3], axis=1)
    return {"rmse": float(np.sqrt(np.mean(errors ** 2))), "mean": float(errors.mean()), "median": float(np.median(errors)),
            "std": float(errors.std()), "min": float(errors.min()), "max": float(errors.max()), "sse": float(errors @ errors)}


def landmark_map_errors(estimated: np.ndarray, true: np.ndarray, radius: float = 1.0) -> dict:
    """A landmark map (N, 2) against the true landmarks (M, 2) in the same frame: each estimate goes
    to its nearest true landmark within ``radius``; duplicates are extra estimates of one landmark,
    spurious ones have no true landmark near."""
    if len(estimated) == 0 or len(true) == 0:
        return {}
    distance = np.linalg.norm(estimated[:, None, :] - true[None, :, :], axis=2)
    nearest = distance.argmin(axis=1)
    near = distance[np.arange(len(estimated)), nearest] <= radius
    matched, counts = np.unique(nearest[near], return_counts=True)
    errors = distance[np.arange(len(estimated)), nearest][near]
    return {"mapped_true_landmarks": int(len(matched)), "duplicates": int((counts - 1).sum()),
            "spurious": int((~near).sum()), "landmark_rms_m": float(np.sqrt(np.mean(errors ** 2))) if errors.size else None}


@dataclass(frozen=True)
class EvaluationOptions:
    """How ``slamkit eval`` compares an estimate with a reference."""

    file_format: str = "auto"  # auto, tum or kitti
    align: str = "se3"  # se3, sim3, origin or none
    max_difference_s: float = 0.01  # timestamp association (TUM)
    rpe_delta: float = 1.0
    rpe_unit: str = "frames"  # frames, m or s


def _read_mcap_topic(path: Path, topic: str) -> Any:
    """An evo trajectory from the poses on one topic of an MCAP log (header stamps)."""
    from evo.core.trajectory import PoseTrajectory3D
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.geometry import quat_wxyz_from_matrix
    from pipeline.ros2.convert import POSE_CONVERTERS, normalize_schema_name
    from pipeline.sources.mcap_records import McapMessageStream

    stream = McapMessageStream(path)
    factory, stamps, poses, seen = DecoderFactory(), [], [], set()
    for message in stream:
        seen.add(message.channel.topic)
        if message.channel.topic != topic:
            continue
        name = normalize_schema_name(message.schema.name) if message.schema else ""
        if name not in POSE_CONVERTERS:
            raise BadDataError(f"{path}:{topic} carries {name or 'schemaless messages'}, not poses "
                               f"({', '.join(POSE_CONVERTERS)})")
        decoded = factory.decoder_for(message.channel.message_encoding, message.schema)(bytes(message.data))
        pose = POSE_CONVERTERS[name](decoded, topic)
        if stamps and pose.stamp_ns <= stamps[-1]:
            continue  # repeated or out-of-order stamps cannot be associated
        stamps.append(pose.stamp_ns)
        poses.append(pose.T)
    if not poses:
        raise BadDataError(f"{path}: no messages on topic '{topic}'; its topics are: {', '.join(sorted(seen)) or 'none'}")
    T = np.stack(poses)
    return PoseTrajectory3D(T[:, :3, 3], quat_wxyz_from_matrix(T[:, :3, :3]),
                            np.array(stamps, dtype=np.float64) / 1e9)


def _read(path: Path, file_format: str) -> Any:
    """An evo trajectory (TUM or an MCAP topic, timed) or path (KITTI, untimed), with clear errors.

    An MCAP topic is named ``log.mcap:/topic``.
    """
    from evo.tools import file_interface

    log_name, sep, topic = str(path).partition(".mcap:")
    if sep:
        return _read_mcap_topic(Path(log_name + ".mcap"), topic)
    if not path.exists():
        raise BadDataError(f"{path}: no such trajectory file")
    if file_format == "auto":
        with open(path) as f:
            first = next((line for line in f if line.strip() and not line.startswith("#")), "")
        columns = len(first.replace(",", " ").split())
        file_format = {8: "tum", 12: "kitti"}.get(columns, "")
        if not file_format:
            raise BadDataError(f"{path}: {columns} columns per line; TUM has 8, KITTI 12 (or pass --format)")
    try:
        if file_format == "tum":
            return file_interface.read_tum_trajectory_file(str(path))
        return file_interface.read_kitti_poses_file(str(path))
    except Exception as exc:  # evo raises its own FileInterfaceException and numpy's errors
        raise BadDataError(f"{path}: not a valid {file_format.upper()} trajectory: {exc}") from exc


def evaluate(estimate: str | Path, reference: str | Path, options: EvaluationOptions | None = None) -> dict[str, Any]:
    """APE (after alignment) and RPE computed by evo's metrics, and the KITTI devkit drift.

    TUM files and MCAP topics (``log.mcap:/topic``) are associated by timestamp
    (``max_difference_s``); KITTI files pose by pose. The numbers are evo's own: the same library
    ``evo_ape`` and ``evo_rpe`` run on.
    """
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit

    options = options or EvaluationOptions()
    est, ref = _read(Path(estimate), options.file_format), _read(Path(reference), options.file_format)
    if isinstance(est, PoseTrajectory3D) and isinstance(ref, PoseTrajectory3D):
        try:
            ref, est = sync.associate_trajectories(ref, est, max_diff=options.max_difference_s)
        except sync.SyncException as exc:
            raise BadDataError(f"{estimate} and {reference}: no poses within {options.max_difference_s} s of each "
                               f"other ({exc}); check both use the same clock, or raise --max-diff") from exc
    elif est.num_poses != ref.num_poses:
        raise BadDataError(f"{estimate} has {est.num_poses} poses and {reference} {ref.num_poses}; untimed (KITTI) "
                           "trajectories are compared pose by pose and must be equally long")
    if est.num_poses < 3:
        raise BadDataError(f"only {est.num_poses} matched poses; at least 3 are needed to align and compare")
    try:
        if options.align in ("se3", "sim3"):
            est.align(ref, correct_scale=options.align == "sim3")
        elif options.align == "origin":
            est.align_origin(ref)
    except Exception as exc:  # evo's GeometryException: degenerate (e.g. collinear or static) trajectories
        raise BadDataError(f"cannot align {estimate} to {reference} ({options.align}): {exc}") from exc
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    if options.rpe_unit == "s":
        if not isinstance(est, PoseTrajectory3D):
            raise BadDataError(f"{estimate}: RPE by seconds needs timestamps; KITTI files have none (use frames or m)")
        rpe_stats = rpe_by_seconds(np.array(est.poses_se3), np.array(ref.poses_se3), np.asarray(ref.timestamps),
                                   options.rpe_delta)
    else:
        unit = Unit.frames if options.rpe_unit == "frames" else Unit.meters
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=options.rpe_delta, delta_unit=unit, all_pairs=False)
        try:
            rpe.process_data((ref, est))
            rpe_stats = rpe.get_all_statistics()
        except metrics.MetricsException as exc:
            rpe_stats = {"error": str(exc)}
    kitti_t, kitti_r, segments = kitti_drift(np.array(est.poses_se3), np.array(ref.poses_se3))
    return {
        "estimate": str(estimate), "reference": str(reference), "matched_poses": est.num_poses, "align": options.align,
        "ape_m": ape.get_all_statistics(),
        "rpe_m": {"delta": options.rpe_delta, "unit": options.rpe_unit, **rpe_stats},
        "kitti": {"drift_percent": kitti_t, "rotation_deg_per_m": kitti_r, "segments": segments},
    }
