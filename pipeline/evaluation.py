"""Every accuracy figure of slamkit, in one place: a run's odometry and estimate against ground
truth, the estimator's consistency (NEES from its covariances, NIS statistics), its association
against labels it never saw, its map against the true landmarks, and ``evaluate`` (``slamkit eval``),
whose APE and RPE are computed by evo's library.

The estimators never see ground truth: ``RunTruth`` is fed beside them, frame by frame, and
``accuracy`` compares their ``Estimate`` with it afterwards.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.chi_square import chi2_quantile
from pipeline.errors import BadDataError, SlamkitError
from pipeline.geometry import invert_pose, planar_from_pose, planar_pose, wrap_angle
from pipeline.types import Estimate, LandmarkFrame, LandmarkObservation, OdometryStep, PoseRecord, SensorFrame


def nearest_stamps(stamps: np.ndarray, query: np.ndarray) -> np.ndarray:
    """The index of the stamp nearest each query; ``stamps`` must be sorted."""
    right = np.clip(np.searchsorted(stamps, query), 1, max(len(stamps) - 1, 1))
    left = right - 1
    return np.where(np.abs(stamps[left] - query) <= np.abs(stamps[right] - query), left, right)


def associate(stamps: np.ndarray, reference_stamps: np.ndarray, max_difference_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into stamps, into reference_stamps) of the nearest pairs within ``max_difference_ns``.

    ``stamps`` must be sorted.
    """
    nearest = nearest_stamps(stamps, reference_stamps)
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


def rpe_by_seconds(est: np.ndarray, ref: np.ndarray, stamps_s: np.ndarray, delta_s: float) -> dict[str, Any]:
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
    first, last = (np.array(p) for p in zip(*pairs))
    inv = np.linalg.inv
    errors = np.linalg.norm((inv(inv(ref[first]) @ ref[last]) @ (inv(est[first]) @ est[last]))[:, :3, 3], axis=1)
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

    file_format: str = "auto"  # auto, tum, kitti or euroc
    align: str = "se3"  # se3, sim3, origin or none
    max_difference_s: float = 0.01  # timestamp association (TUM)
    rpe_delta: float = 1.0
    rpe_unit: str = "frames"  # frames, m or s


def _read_log_topic(path: Path, topic: str) -> Any:
    """An evo trajectory from the poses on one topic of an MCAP log or a ROS 1 / ROS 2 bag (header stamps)."""
    from evo.core.trajectory import PoseTrajectory3D
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.geometry import quat_wxyz_from_matrix
    from pipeline.ros2.convert import POSE_CONVERTERS, normalize_schema_name
    from pipeline.sources.bag_records import BagMessageStream, bag_kind
    from pipeline.sources.mcap_records import McapMessageStream

    bag = bag_kind(path)
    stream = McapMessageStream(path) if bag is None else BagMessageStream(path, bag)
    factory, seen = DecoderFactory(), set()
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    for message in stream:
        seen.add(message.channel.topic)
        if message.channel.topic != topic:
            continue
        name = normalize_schema_name(message.schema.name) if message.schema else ""
        if name not in POSE_CONVERTERS:
            raise BadDataError(f"{path}:{topic} carries {name or 'schemaless messages'}, not poses "
                               f"({', '.join(POSE_CONVERTERS)})")
        decoder = factory.decoder_for(message.channel.message_encoding, message.schema)
        if decoder is None:
            raise BadDataError(f"{path}:{topic}: no decoder for {message.channel.message_encoding} messages")
        decoded = decoder(bytes(message.data))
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


def read_trajectory(path: Path, file_format: str = "auto") -> Any:
    """An evo trajectory (TUM, EuRoC CSV or a log's pose topic, timed) or path (KITTI, untimed),
    with clear errors.

    A topic of an MCAP log or a ROS 1 / ROS 2 bag is named ``LOG:TOPIC`` (``log.mcap:/gt``,
    ``run.bag:/odom``, ``bag_folder:/tf_pose``).
    """
    from evo.tools import file_interface

    log_name, sep, topic = str(path).rpartition(":")
    if sep and not path.exists() and Path(log_name).exists():
        return _read_log_topic(Path(log_name), topic)
    if not path.exists():
        raise BadDataError(f"{path}: no such trajectory file")
    if file_format == "auto":
        with open(path, errors="replace") as f:
            lines = (line for line in f if line.strip())
            header = next(lines, "")
            first = header if not header.startswith("#") else next((line for line in lines if not line.startswith("#")), "")
        columns = len(first.replace(",", " ").split())
        file_format = "euroc" if "p_RS_R_x" in header else {8: "tum", 12: "kitti"}.get(columns, "")
        if not file_format:
            raise BadDataError(f"{path}: {columns} columns per line; TUM has 8, KITTI 12, EuRoC's CSV a header "
                               "naming p_RS_R_x (or pass --format)")
    try:
        if file_format == "tum":
            return file_interface.read_tum_trajectory_file(str(path))
        if file_format == "euroc":
            return file_interface.read_euroc_csv_trajectory(str(path))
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
    est, ref = read_trajectory(Path(estimate), options.file_format), read_trajectory(Path(reference), options.file_format)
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


# -- a run's figures against its truth ---------------------------------------------------------------

LABEL_DISTANCE_M = 0.3  # an observation is of the true landmark within this (simulated logs)


@dataclass
class RunTruth:
    """What a run's log says is true, gathered beside the estimator: the base's pose by stamp, and
    the true id of each observation (the landmark log's own ids, or the nearest true landmark of a
    simulated log), keyed by (frame, index in the frame's observations)."""

    true_landmarks: Any = None  # pipeline.sources.truth_landmarks.TrueLandmarks, when the log has them
    poses: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (stamp_ns, T_world_base)
    labels: dict[tuple[int, int], int] = field(default_factory=dict)
    T_start_world: np.ndarray | None = None  # maps the truth's world frame into the frame estimators start in

    def add(self, frame: SensorFrame | LandmarkFrame, step: OdometryStep,
            observations: tuple[LandmarkObservation, ...] = ()) -> None:
        """The frame's true pose (at the odometry step's stamp) and its observations' labels."""
        if isinstance(frame, LandmarkFrame):  # its controls start from its own origin: the estimators' too
            if frame.ground_truth is not None:
                self.poses.append((step.stamp_ns, planar_pose(*frame.ground_truth)))
                self.T_start_world = np.eye(4)
            self.labels.update({(frame.index, i): o.landmark_id for i, o in enumerate(observations)
                                if o.landmark_id is not None})
            return
        # The truth at the instant the step's pose is of (its reference time), where the observations are too.
        truth = frame.truth_at(step.stamp_ns)
        if truth is None:  # without extrinsics the sensor is the base (the source warned), truth too
            return
        self.poses.append((step.stamp_ns, truth.T))
        if self.T_start_world is None:  # the estimators' frame: the first step's pose in it (LiDAR odometry's: I)
            self.T_start_world = step.T_odom_base @ invert_pose(truth.T)
        if self.true_landmarks is not None and len(self.true_landmarks.ids) and observations:
            true_xy = self.true_landmarks.in_base(truth.T)[:, :2]
            for i, obs in enumerate(observations):
                distance = np.linalg.norm(true_xy - obs.z, axis=1)
                j = int(distance.argmin())
                if distance[j] <= LABEL_DISTANCE_M:
                    self.labels[(frame.index, i)] = int(self.true_landmarks.ids[j])

    def in_start_frame(self) -> list[tuple[int, np.ndarray]]:
        """The true poses in the frame an estimator starts in: the base at the first true pose of a
        sensor log, the log's own origin for a landmark log (its first control starts there)."""
        if self.T_start_world is None:
            return []
        return [(stamp, self.T_start_world @ T) for stamp, T in self.poses]


def hide_ids(observations: tuple[LandmarkObservation, ...]) -> tuple[LandmarkObservation, ...]:
    """The observations without the log's ids: what an unknown-correspondence estimator is given."""
    return tuple(replace(o, landmark_id=None) if o.landmark_id is not None else o for o in observations)


@dataclass(frozen=True)
class Figures:
    """A result that renders itself for metrics.json: its fields by name, those not measured left out."""

    def as_dict(self) -> dict[str, Any]:
        return {name: value for name, value in asdict(self).items() if value is not None}


@dataclass(frozen=True)
class PositionAccuracy(Figures):
    """A path's position errors against truth at the same stamps, and the final one over the truth's distance."""

    rmse_m: float
    mean_error_m: float
    final_error_m: float
    truth_distance_m: float
    drift_percent: float
    kitti_drift_percent: float | None = None  # the odometry's, over 100-800 m segments, when the drive is that long
    kitti_rotation_deg_per_m: float | None = None
    kitti_segments: int | None = None
    odometry_rmse_m: float | None = None  # an estimate's: the odometry's RMSE in the same terms
    ratio_to_odometry: float | None = None


@dataclass(frozen=True)
class AssociationScores(Figures):
    """An unknown-correspondence association against the ids it did not see."""

    precision: float
    recall: float
    true_landmarks: int


@dataclass(frozen=True)
class MapAccuracy(Figures):
    """A landmark map against a simulated log's true landmarks (``landmark_map_errors``)."""

    mapped_true_landmarks: int
    duplicates: int
    spurious: int
    landmark_rms_m: float | None


@dataclass(frozen=True)
class Consistency(Figures):
    """NEES of the poses (dof 3) and NIS of the corrections: means and shares in the 95% band."""

    nees_mean: float | None = None
    nees_dof: int | None = None
    nees_in_95_band: float | None = None
    nees_count: int | None = None
    nis_mean: float | None = None
    nis_dof: int | None = None
    nis_in_95_band: float | None = None
    nis_count: int | None = None


@dataclass(frozen=True)
class RunAccuracy:
    """Every figure of a run against its truth: the ``accuracy`` section of metrics.json."""

    odometry: PositionAccuracy | None = None  # from the start: both paths from their first matched pose
    estimate: PositionAccuracy | None = None  # in the start frame, beside the odometry's in the same terms
    association: AssociationScores | None = None
    map: MapAccuracy | None = None
    consistency: Consistency | None = None

    def as_dict(self) -> dict[str, Any]:
        parts = {"odometry": self.odometry, "estimate": self.estimate, "association": self.association, "map": self.map,
                 "consistency": self.consistency}
        return {name: part.as_dict() for name, part in parts.items() if part is not None}


def position_errors(estimate: list[tuple[int, np.ndarray]], truth: list[tuple[int, np.ndarray]], dims: int,
                    align_start: bool) -> tuple[PositionAccuracy, np.ndarray, np.ndarray] | None:
    """Position errors of an estimate against truth at the same stamps, in ``dims`` (2: x, y; 3:
    x, y, z), and the matched poses. With ``align_start`` both are expressed from their first
    matched pose (odometry starts where the robot stood); without, the estimate is taken as already
    in the truth's frame (an estimator's map frame: the base at the first truth, see
    ``RunTruth.in_start_frame``). None with fewer than two matched poses."""
    truth_at = dict(truth)
    paired = [(T, truth_at[stamp]) for stamp, T in estimate if stamp in truth_at]
    if len(paired) < 2:
        return None
    est, ref = np.stack([e for e, _ in paired]), np.stack([g for _, g in paired])
    if align_start:
        est, ref = invert_pose(est[0]) @ est, invert_pose(ref[0]) @ ref
    errors = np.linalg.norm(est[:, :dims, 3] - ref[:, :dims, 3], axis=1)
    distance = float(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1).sum())
    figures = PositionAccuracy(float(np.sqrt(np.mean(errors ** 2))), float(errors.mean()), float(errors[-1]), distance,
                               100 * float(errors[-1]) / max(distance, 1e-9))
    return figures, est, ref


def odometry_accuracy(steps: list[OdometryStep], truth: RunTruth) -> PositionAccuracy | None:
    """The odometry against truth, both from their first matched pose, in 3D; with the KITTI
    devkit's drift over 100-800 m segments when the drive is long enough."""
    found = position_errors([(s.stamp_ns, s.T_odom_base) for s in steps], truth.poses, 3, align_start=True)
    if found is None:
        return None
    figures, est, ref = found
    kitti_t, kitti_r, segments = kitti_drift(est, ref)
    return replace(figures, kitti_drift_percent=kitti_t, kitti_rotation_deg_per_m=kitti_r,
                   kitti_segments=segments) if segments else figures


def estimate_accuracy(steps: list[OdometryStep], estimate: Estimate, truth: RunTruth, planar: bool) -> PositionAccuracy | None:
    """The estimator's path against truth in its start frame (x, y for a planar estimator or log),
    beside the odometry's in the same terms."""
    truth_here = truth.in_start_frame()
    dims = 2 if planar or any(p.T is None for p in estimate.trajectory[:1]) else 3  # a planar estimator: x, y
    poses = [(p.stamp_ns, p.T if p.T is not None else planar_pose(*p.pose)) for p in estimate.trajectory]
    found = position_errors(poses, truth_here, dims, align_start=False)
    if found is None:
        return None
    odometry = position_errors([(s.stamp_ns, s.T_odom_base) for s in steps], truth_here, dims, align_start=False)
    if odometry is None:
        return found[0]
    return replace(found[0], odometry_rmse_m=odometry[0].rmse_m,
                   ratio_to_odometry=found[0].rmse_m / max(odometry[0].rmse_m, 1e-9))


def pose_nees(trajectory: list[PoseRecord], truth: list[tuple[int, np.ndarray]]) -> list[float]:
    """NEES of each planar pose (x, y, yaw) against the truth at its stamp (NaN where the
    covariance is singular): e^T P^-1 e with e = truth - estimate, yaw wrapped."""
    truth_at = dict(truth)
    nees = []
    for record in trajectory:
        if record.stamp_ns not in truth_at:
            continue
        error = planar_from_pose(truth_at[record.stamp_ns]) - record.pose
        error[2] = wrap_angle(error[2])
        cov = record.covariance
        nees.append(float(error @ np.linalg.solve(cov, error)) if np.linalg.det(cov) > 0 else np.nan)
    return nees


def chi2_consistency(name: str, values: list[float], dof: int) -> dict:
    """Mean of a chi-square statistic and the share of values inside its two-sided 95% band."""
    data = np.asarray([v for v in values if np.isfinite(v)])
    if data.size == 0:
        return {}
    low, high = chi2_quantile(0.025, dof), chi2_quantile(0.975, dof)
    return {f"{name}_mean": float(data.mean()), f"{name}_dof": dof,
            f"{name}_in_95_band": float(np.mean((data >= low) & (data <= high))), f"{name}_count": int(data.size)}


def association_scores(decisions: list[tuple[int, int, int | None]], labels: dict[tuple[int, int], int],
                       mapped: set[int]) -> AssociationScores | None:
    """Precision and recall of an association against labels the estimator did not see.

    Each landmark of the final map (``mapped``) stands for the label most of its observations had;
    an observation is right when it went to a landmark standing for its own label. Precision: right
    over labelled observations given to a landmark; recall: right over all labelled observations.
    """
    labelled = [(labels[(f, i)], key) for f, i, key in decisions if (f, i) in labels]
    if not labelled:
        return None
    votes: dict[int, Counter] = {}
    for true, key in labelled:
        if key is not None and key in mapped:
            votes.setdefault(key, Counter())[true] += 1
    majority = {key: counter.most_common(1)[0][0] for key, counter in votes.items()}
    assigned = [(true, key) for true, key in labelled if key is not None]
    right = sum(1 for true, key in assigned if majority.get(key) == true)
    return AssociationScores(right / max(len(assigned), 1), right / len(labelled), len({true for true, _ in labelled}))


def accuracy(steps: list[OdometryStep], estimate: Estimate | None, truth: RunTruth,
             planar: bool) -> tuple[RunAccuracy, list[float]]:
    """Every figure of a run against its truth, and the NEES of each pose the estimator gave
    (for consistency.csv)."""
    odometry = odometry_accuracy(steps, truth)
    if estimate is None:
        return RunAccuracy(odometry), []
    association = None
    if estimate.metrics.get("association") not in (None, "known"):
        association = association_scores(estimate.decisions, truth.labels, {int(lm["id"]) for lm in estimate.landmarks})
    landmarks = None
    if truth.true_landmarks is not None and truth.T_start_world is not None and estimate.landmarks:
        origin = truth.T_start_world
        mapped_xy = np.array([[lm["x"], lm["y"]] for lm in estimate.landmarks]).reshape(-1, 2)
        true_xy = (truth.true_landmarks.positions @ origin[:3, :3].T + origin[:3, 3])[:, :2]
        errors = landmark_map_errors(mapped_xy, true_xy)
        landmarks = MapAccuracy(**errors) if errors else None
    nees = pose_nees(estimate.trajectory, truth.in_start_frame())
    consistency = {**chi2_consistency("nees", nees, 3), **chi2_consistency("nis", estimate.nis, estimate.nis_dof)}
    return RunAccuracy(odometry, estimate_accuracy(steps, estimate, truth, planar), association, landmarks,
                       Consistency(**consistency) if consistency else None), nees


def folder_ape(folder: Path) -> dict[str, Any]:
    """evo's APE (SE(3)-aligned) and the KITTI drift of a run folder's estimate against its truth."""
    try:
        report = evaluate(folder / "trajectory.tum", folder / "ground_truth.tum")
    except SlamkitError as exc:
        return {"error": str(exc)}
    return {"rmse_m": report["ape_m"]["rmse"], "max_m": report["ape_m"]["max"], "matched_poses": report["matched_poses"],
            "kitti_drift_percent": report["kitti"]["drift_percent"], "kitti_segments": report["kitti"]["segments"]}
