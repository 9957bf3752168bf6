"""Evaluation helpers: association, aligned ATE, and the KITTI devkit's segment metric."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import planar_pose
from pipeline.evaluation import aligned_ate_rmse, associate, kitti_drift, landmark_map_errors, rpe_by_seconds


def straight_line(n: int, step: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def test_kitti_metric_of_a_one_percent_scale_error_is_one_percent() -> None:
    reference = straight_line(1001, 1.0)  # 1 km, a pose every metre
    estimate = reference.copy()
    estimate[:, 0, 3] *= 1.01
    drift, rotation, segments = kitti_drift(estimate, reference)
    assert drift == pytest.approx(1.0, abs=1e-9) and rotation == pytest.approx(0.0, abs=1e-9)
    # Segments of 100..800 m starting every 10 frames that fit in 1 km, as the devkit counts them.
    assert segments == sum(len(range(0, 1001 - length, 10)) for length in range(100, 801, 100))


def test_kitti_metric_of_a_constant_yaw_rate_error() -> None:
    reference = straight_line(401, 1.0)
    estimate = reference.copy()
    for i in range(401):  # 0.01 degree of heading error gained per metre, applied in place
        estimate[i, :3, :3] = Rotation.from_euler("z", 0.01 * i, degrees=True).as_matrix()
    _, rotation, _ = kitti_drift(estimate, reference)
    assert rotation == pytest.approx(0.01, rel=1e-6)


def test_kitti_metric_needs_a_long_enough_drive() -> None:
    drift, _, segments = kitti_drift(straight_line(50, 1.0), straight_line(50, 1.0))
    assert segments == 0 and np.isnan(drift)


def test_association_and_aligned_ate() -> None:
    stamps = np.array([0, 100, 200, 300])
    mine, theirs = associate(stamps, np.array([-40, 95, 260, 1000]), max_difference_ns=45)
    assert mine.tolist() == [0, 1, 3] and theirs.tolist() == [0, 1, 2]
    rng = np.random.default_rng(0)
    reference = rng.uniform(-10, 10, (50, 2))
    c, s = np.cos(0.3), np.sin(0.3)
    moved = reference @ np.array([[c, -s], [s, c]]).T + (5.0, -2.0)
    assert aligned_ate_rmse(moved, reference) == pytest.approx(0.0, abs=1e-9)
    noisy = aligned_ate_rmse(moved + rng.normal(0, 0.1, moved.shape), reference)
    assert noisy == pytest.approx(0.1 * np.sqrt(2), rel=0.1)  # 0.1 m per axis in 2D


def test_rpe_by_seconds_equals_evo_by_frames_at_a_steady_rate() -> None:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit

    rng = np.random.default_rng(0)
    stamps = np.arange(200) * 0.1
    ref = np.stack([np.eye(4)] * 200)
    ref[:, 0, 3] = np.arange(200) * 0.5
    est = ref.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(0, 0.01, (200, 3)), axis=0)
    for k in range(200):
        est[k, :3, :3] = Rotation.from_euler("z", 0.002 * k).as_matrix()
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=10, delta_unit=Unit.frames, all_pairs=False)
    rpe.process_data((PoseTrajectory3D(poses_se3=list(ref), timestamps=stamps),
                      PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)))
    ours = rpe_by_seconds(est, ref, stamps, 1.0)
    assert ours["rmse"] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    assert ours["max"] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.max), rel=1e-9)


def test_landmark_map_errors_count_duplicates_and_spurious() -> None:
    true = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    mapped = np.array([[0.1, 0.0], [0.0, 0.2], [10.0, 0.1], [50.0, 50.0]])
    m = landmark_map_errors(mapped, true)
    assert m["mapped_true_landmarks"] == 2 and m["duplicates"] == 1 and m["spurious"] == 1
    assert m["landmark_rms_m"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.01) / 3))


def test_the_truth_is_taken_where_the_steps_poses_are() -> None:
    """Odometry reporting its poses at a sweep's last point, and its first one off the identity: the
    truth is read at each step's instant and expressed in the frame the first step's pose is in."""
    from pipeline.evaluation import RunTruth
    from pipeline.types import OdometryStep, PointCloud, PoseStamped, SensorFrame, SensorKind

    truth = RunTruth()
    first_pose = planar_pose(0.6, 0.0, 0.0)  # the sensor moved 0.6 m over the first sweep
    for k in range(3):
        stamp, end = k * 100, k * 100 + 99
        frame = SensorFrame(k, stamp, "/points", SensorKind.LIDAR, PointCloud(stamp, "base", np.zeros((1, 3))),
                            ground_truth=PoseStamped(stamp, "map", planar_pose(10.0 + 6.0 * k, 5.0, 0.0)),
                            sweep_truth=(PoseStamped(end, "map", planar_pose(10.6 + 6.0 * k, 5.0, 0.0)),))
        pose = planar_pose(0.6 + 6.0 * k, 0.0, 0.0)
        truth.add(frame, OdometryStep(k, end, pose, first_pose if k == 0 else planar_pose(6.0, 0.0, 0.0),
                                      np.eye(6)))
    assert [stamp for stamp, _ in truth.poses] == [99, 199, 299]
    for (_, T_world_base), k in zip(truth.poses, range(3)):
        np.testing.assert_allclose(truth.T_start_world @ T_world_base, planar_pose(0.6 + 6.0 * k, 0.0, 0.0), atol=1e-12)


def test_a_simulated_world_without_landmarks_labels_nothing() -> None:
    """A hallway's landmarks.json lists none: the observations of a frame are left unlabelled, not an error."""
    from pipeline.evaluation import RunTruth
    from pipeline.sources.truth_landmarks import TrueLandmarks
    from pipeline.types import (Image, LandmarkObservation, OdometryStep, PixelFormat, PoseStamped, SensorFrame,
                                SensorKind)

    truth = RunTruth(TrueLandmarks(np.zeros(0, np.int64), [], np.zeros((0, 3)), np.zeros(0)))
    frame = SensorFrame(0, 0, "/camera", SensorKind.CAMERA, Image(0, "camera", PixelFormat.MONO8, np.zeros((4, 4))),
                        ground_truth=PoseStamped(0, "map", np.eye(4)))
    step = OdometryStep(0, 0, np.eye(4), np.eye(4), np.zeros((6, 6)))
    truth.add(frame, step, (LandmarkObservation(np.array([1.0, 2.0]), np.eye(2)),))
    assert truth.labels == {} and len(truth.poses) == 1
