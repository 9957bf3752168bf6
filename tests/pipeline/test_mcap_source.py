"""SensorFrames: one per primary message, with IMU/odometry since the last frame, TF extrinsics, truth."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadConfigError
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from pipeline.types import CameraInfo, Image, LaserScan, PixelFormat, PoseStamped, SensorKind
from tests.conftest import T0, cloud_points, planar_pose


def test_lidar_frames_carry_samples_extrinsics_and_truth(make_log: Callable[..., Path]) -> None:
    source = McapSource(make_log(frames=5), SourceConfig())
    frames = list(source)
    assert source.primary_topic == "/lidar/points" and source.imu_topic == "/imu" and source.odometry_topic == "/odom"
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [f.stamp_ns for f in frames] == [T0 + k * 100_000_000 for k in range(5)]
    assert all(f.kind is SensorKind.LIDAR for f in frames)
    # IMU at 100 Hz, each sweep 0.1 s long: the first frame gets the samples from its stamp to its last
    # point, every later one the 10 since the previous sweep's last point.
    assert [len(f.imu) for f in frames] == [11, 10, 10, 10, 10]
    for previous, frame in zip(frames, frames[1:]):
        stamps = [s.stamp_ns for s in frame.imu]
        assert min(stamps) > previous.stamp_ns + 100_000_000 and max(stamps) == frame.stamp_ns + 100_000_000
    assert [len(f.wheel_odometry) for f in frames] == [3, 2, 2, 2, 2]
    expected_extrinsics = planar_pose(0.5, 0.0, 0.0, 1.5)
    for frame in frames:
        np.testing.assert_allclose(frame.T_base_sensor, expected_extrinsics, atol=1e-12)
        t = (frame.stamp_ns - T0) / 1e9
        np.testing.assert_allclose(frame.ground_truth.T, planar_pose(t, 0.0, 0.1 * t), atol=1e-9)
        assert frame.data.times is not None and len(frame.data) == 1000
        # The truth at the sweep's last point too, for odometry reporting its poses there (reference_time=end).
        end = frame.stamp_ns + 100_000_000
        np.testing.assert_allclose(frame.truth_at(end).T, planar_pose(t + 0.1, 0.0, 0.1 * (t + 0.1)), atol=1e-9)
        assert frame.truth_at(frame.stamp_ns) is frame.ground_truth and frame.truth_at(end - 1) is None
    assert source.stats.frames == 5 and source.stats.read.truncated_at is None


def test_ground_truth_is_interpolated_between_samples(tmp_path: Path) -> None:
    path = tmp_path / "gt.mcap"
    with Ros2LogWriter(path) as w:
        w.write_pose("/ground_truth", PoseStamped(T0, "map", planar_pose(0.0, 0.0, 0.0)))
        w.write_pointcloud("/points", cloud_points(100), T0 + 250_000_000, "base_link")
        w.write_pose("/ground_truth", PoseStamped(T0 + 1_000_000_000, "map", planar_pose(4.0, 0.0, 0.4)))
    [frame] = list(McapSource(path, SourceConfig()))
    np.testing.assert_allclose(frame.ground_truth.T, planar_pose(1.0, 0.0, 0.1), atol=1e-9)
    np.testing.assert_array_equal(frame.T_base_sensor, np.eye(4))  # the cloud is in the base frame


def test_several_primary_candidates_need_a_choice(make_log: Callable[..., Path]) -> None:
    def add_scan(w: Ros2LogWriter) -> None:
        w.write_scan("/scan", LaserScan(T0, "laser", -1.0, 0.01, 0.1, 30.0, np.ones(200, np.float32)))

    path = make_log(extra=add_scan)
    with pytest.raises(BadConfigError, match=r"several primary sensor topics: /lidar/points, /scan; pick one with --topic"):
        McapSource(path, SourceConfig())
    frames = list(McapSource(path, SourceConfig(primary_topic="/scan")))
    assert len(frames) == 1 and frames[0].kind is SensorKind.SCAN


def test_unknown_topic_lists_the_valid_ones(make_log: Callable[..., Path]) -> None:
    with pytest.raises(BadConfigError, match=r"topic '/velodyne_points'.*not in the log.*/imu, /lidar/points, /odom"):
        McapSource(make_log(), SourceConfig(primary_topic="/velodyne_points"))


def test_primary_of_the_wrong_type_is_refused(make_log: Callable[..., Path]) -> None:
    with pytest.raises(BadConfigError, match=r"'/imu' is a sensor_msgs/msg/Imu, not a primary sensor"):
        McapSource(make_log(), SourceConfig(primary_topic="/imu"))


def test_camera_frames_pair_depth_and_intrinsics(tmp_path: Path) -> None:
    path = tmp_path / "rgbd.mcap"
    K = np.array([[525.0, 0, 32], [0, 525, 24], [0, 0, 1]])
    with Ros2LogWriter(path) as w:
        for k in range(3):
            stamp = T0 + k * 33_000_000
            w.write_camera_info("/camera/camera_info", CameraInfo(stamp, "cam", 64, 48, K, np.zeros(5), "plumb_bob",
                                                                   np.hstack((K, np.zeros((3, 1))))))
            w.write_image("/camera/color", Image(stamp, "cam", PixelFormat.RGB8, np.full((48, 64, 3), k, np.uint8)))
            w.write_image("/camera/depth", Image(stamp + 2_000_000, "cam", PixelFormat.DEPTH_16UC1,
                                                 np.full((48, 64), 1000 + k, np.uint16)))
    source = McapSource(path, SourceConfig())
    frames = list(source)
    assert source.primary_topic == "/camera/color" and source.depth_topic == "/camera/depth"
    assert len(frames) == 3
    for k, frame in enumerate(frames):
        assert frame.kind is SensorKind.CAMERA
        assert frame.depth is not None and frame.depth.pixels[0, 0] == 1000 + k
        np.testing.assert_array_equal(frame.camera_info.K, K)


def test_out_of_order_and_empty_frames_are_skipped_and_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "messy.mcap"
    empty = np.zeros(0, dtype=cloud_points(1).dtype)
    all_nan = cloud_points(10)
    all_nan["x"] = np.nan
    with Ros2LogWriter(path) as w:
        w.write_pointcloud("/points", cloud_points(100), T0 + 200_000_000, "lidar", log_time_ns=T0 + 200_000_000)
        # Logged later, but stamped before the previous frame (a driver's clock jumped back).
        w.write_pointcloud("/points", cloud_points(100), T0 + 100_000_000, "lidar", log_time_ns=T0 + 300_000_000)
        w.write_pointcloud("/points", empty, T0 + 400_000_000, "lidar")
        w.write_pointcloud("/points", all_nan, T0 + 500_000_000, "lidar")
        w.write_pointcloud("/points", cloud_points(100), T0 + 600_000_000, "lidar")
    source = McapSource(path, SourceConfig())
    frames = list(source)
    assert [f.stamp_ns for f in frames] == [T0 + 200_000_000, T0 + 600_000_000]
    assert source.stats.out_of_order_frames_skipped == 1
    assert source.stats.empty_frames_skipped == 2
    assert "is not after the previous one" in caplog.text and "empty frame" in caplog.text


def test_late_imu_samples_are_dropped_not_misfiled(tmp_path: Path) -> None:
    from pipeline.types import ImuSample

    path = tmp_path / "late.mcap"
    imu = lambda stamp: ImuSample(stamp, "imu", np.zeros(3), np.array([0, 0, 9.81]))  # noqa: E731
    with Ros2LogWriter(path) as w:
        w.write_imu("/imu", imu(T0))
        w.write_pointcloud("/points", cloud_points(50), T0 + 10_000_000, "lidar")
        w.write_pointcloud("/points", cloud_points(50), T0 + 500_000_000, "lidar")
        w.write("/imu", "sensor_msgs/Imu", _imu_dict(T0 + 5_000_000), T0 + 520_000_000)  # arrives after both frames
    source = McapSource(path, SourceConfig())
    frames = list(source)
    assert [len(f.imu) for f in frames] == [1, 0]
    assert source.stats.late_samples_dropped == 1


def _imu_dict(stamp_ns: int) -> dict:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    vec = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "imu"},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}, "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": vec, "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": vec, "linear_acceleration_covariance": [0.0] * 9}
