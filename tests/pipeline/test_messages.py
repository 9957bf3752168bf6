"""Every supported message type written with mcap-ros2-support reads back as the same slamkit object."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap_ros2.decoder import DecoderFactory

from pipeline.ros2.convert import CONVERTERS, normalize_schema_name
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.sources.mcap_records import McapMessageStream
from pipeline.types import (
    CameraInfo,
    Image,
    ImuSample,
    LaserScan,
    PixelFormat,
    PoseStamped,
    TransformStamped,
    WheelOdometry,
)
from tests.conftest import T0, planar_pose


def decode_all(path: Path) -> list[tuple[str, Any]]:
    """(topic, converted object) for every message of a log, in log-time order."""
    factory = DecoderFactory()
    out = []
    for m in McapMessageStream(path):
        decoded = factory.decoder_for(m.channel.message_encoding, m.schema)(bytes(m.data))
        out.append((m.channel.topic, CONVERTERS[normalize_schema_name(m.schema.name)](decoded, m.channel.topic)))
    return out


def roundtrip(tmp_path: Path, write: Any) -> list[tuple[str, Any]]:
    path = tmp_path / "one.mcap"
    with Ros2LogWriter(path) as w:
        write(w)
    return decode_all(path)


def test_laser_scan(tmp_path: Path) -> None:
    ranges = np.linspace(0.5, 20, 360).astype(np.float32)
    ranges[10] = np.inf
    scan = LaserScan(T0, "laser", -np.pi, 2 * np.pi / 360, 0.1, 30.0, ranges, np.arange(360, dtype=np.float32),
                     time_increment=1e-4, scan_time=0.1)
    [(topic, got)] = roundtrip(tmp_path, lambda w: w.write_scan("/scan", scan))
    assert topic == "/scan" and got.stamp_ns == T0 and got.frame_id == "laser"
    np.testing.assert_array_equal(got.ranges, ranges)
    np.testing.assert_array_equal(got.intensities, scan.intensities)
    assert got.angle_increment == pytest.approx(scan.angle_increment)
    assert got.valid.sum() == 359 and got.points_xy().shape == (359, 2)


@pytest.mark.parametrize(
    ("encoding", "dtype", "shape"),
    [("mono8", np.uint8, (48, 64)), ("rgb8", np.uint8, (48, 64, 3)), ("bgr8", np.uint8, (48, 64, 3)),
     ("16UC1", np.uint16, (48, 64)), ("32FC1", np.float32, (48, 64))],
)
def test_raw_images(tmp_path: Path, encoding: str, dtype: Any, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    pixels = (rng.uniform(0, 5000, shape)).astype(dtype) if dtype != np.uint8 else rng.integers(0, 255, shape, dtype)
    image = Image(T0, "camera", PixelFormat(encoding), pixels)
    [(_, got)] = roundtrip(tmp_path, lambda w: w.write_image("/camera/image", image))
    assert got.encoding.value == encoding
    np.testing.assert_array_equal(got.pixels, pixels)


def test_depth_in_metres() -> None:
    mm = Image(T0, "depth", PixelFormat.DEPTH_16UC1, np.array([[0, 1500]], np.uint16))
    m = Image(T0, "depth", PixelFormat.DEPTH_32FC1, np.array([[np.nan, 1.5]], np.float32))
    for image in (mm, m):
        depth = image.depth_m()
        assert np.isnan(depth[0, 0]) and depth[0, 1] == pytest.approx(1.5)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_images(tmp_path: Path, fmt: str) -> None:
    yy, xx = np.mgrid[0:48, 0:64]
    bgr = np.stack([(xx * 4) % 256, (yy * 5) % 256, ((xx + yy) * 2) % 256], axis=-1).astype(np.uint8)
    image = Image(T0, "camera", PixelFormat.BGR8, bgr)
    [(_, got)] = roundtrip(tmp_path, lambda w: w.write_compressed_image("/camera/compressed", image, fmt))
    assert got.encoding is PixelFormat.BGR8 and got.pixels.shape == bgr.shape
    error = np.abs(got.pixels.astype(int) - bgr.astype(int)).mean()
    assert error == 0 if fmt == "png" else error < 8


def test_compressed_png_depth_stays_16_bit(tmp_path: Path) -> None:
    depth = Image(T0, "depth", PixelFormat.DEPTH_16UC1, np.arange(48 * 64, dtype=np.uint16).reshape(48, 64))
    [(_, got)] = roundtrip(tmp_path, lambda w: w.write_compressed_image("/depth/compressed", depth, "png"))
    assert got.encoding is PixelFormat.DEPTH_16UC1
    np.testing.assert_array_equal(got.pixels, depth.pixels)


def test_camera_info_with_stereo_baseline(tmp_path: Path) -> None:
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    P = np.hstack((K, np.array([[-500.0 * 0.12], [0], [0]])))
    info = CameraInfo(T0, "right", 640, 480, K, np.zeros(5), "plumb_bob", P)
    [(_, got)] = roundtrip(tmp_path, lambda w: w.write_camera_info("/right/camera_info", info))
    np.testing.assert_array_equal(got.K, K)
    np.testing.assert_array_equal(got.P, P)
    assert got.stereo_baseline_m == pytest.approx(0.12)
    assert (got.width, got.height, got.distortion_model) == (640, 480, "plumb_bob")


def test_imu_with_and_without_orientation(tmp_path: Path) -> None:
    with_q = ImuSample(T0, "imu", np.array([0.1, 0.2, 0.3]), np.array([0, 0, 9.81]), np.array([0.0, 0.0, 0.0, 1.0]))
    without = ImuSample(T0 + 1, "imu", np.array([0.1, 0.2, 0.3]), np.array([0, 0, 9.81]))
    [(_, a), (_, b)] = roundtrip(tmp_path, lambda w: (w.write_imu("/imu", with_q), w.write_imu("/imu", without)))
    np.testing.assert_array_equal(a.angular_velocity, with_q.angular_velocity)
    np.testing.assert_array_equal(a.linear_acceleration, with_q.linear_acceleration)
    np.testing.assert_allclose(np.abs(a.quat_wxyz), [0, 0, 0, 1])
    assert b.quat_wxyz is None


def test_odometry(tmp_path: Path) -> None:
    T = planar_pose(1.0, 2.0, 0.5)
    cov = np.diag([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    odom = WheelOdometry(T0, "odom", "base_link", T, np.array([1.0, 0, 0]), np.array([0, 0, 0.2]), cov, cov * 2)
    [(_, got)] = roundtrip(tmp_path, lambda w: w.write_odometry("/odom", odom))
    np.testing.assert_allclose(got.T_odom_base, T, atol=1e-12)
    np.testing.assert_array_equal(got.pose_covariance, cov)
    np.testing.assert_array_equal(got.twist_covariance, cov * 2)
    assert got.child_frame_id == "base_link"


def test_pose_stamped_and_with_covariance(tmp_path: Path) -> None:
    T = planar_pose(3.0, -1.0, 2.0, 0.5)
    plain = PoseStamped(T0, "map", T)
    with_cov = PoseStamped(T0 + 1, "map", T, np.eye(6) * 0.05)
    [(_, a), (_, b)] = roundtrip(tmp_path, lambda w: (w.write_pose("/gt", plain), w.write_pose("/amcl", with_cov)))
    np.testing.assert_allclose(a.T, T, atol=1e-12)
    assert a.covariance is None
    np.testing.assert_array_equal(b.covariance, np.eye(6) * 0.05)


def test_transform_stamped_and_tf_message(tmp_path: Path) -> None:
    t1 = TransformStamped(T0, "base_link", "lidar", planar_pose(0.5, 0, 0.1, 1.0), static=True)
    t2 = TransformStamped(T0, "odom", "base_link", planar_pose(1.0, 2.0, 0.3))

    def write(w: Ros2LogWriter) -> None:
        w.write_tf([t1], static=True)
        w.write_tf([t2, t2])
        w.write_transform_stamped("/some_transform", t2)

    [(_, static), (_, dynamic), (_, single)] = roundtrip(tmp_path, write)
    assert len(static) == 1 and static[0].static and static[0].child_frame == "lidar"
    np.testing.assert_allclose(static[0].T_parent_child, t1.T_parent_child, atol=1e-12)
    assert len(dynamic) == 2 and not dynamic[0].static
    assert single[0].parent_frame == "odom"


def test_unsupported_image_encoding_names_the_topic(tmp_path: Path) -> None:
    from pipeline.errors import BadDataError

    path = tmp_path / "bayer.mcap"
    with Ros2LogWriter(path) as w:
        w.write("/camera/bayer", "sensor_msgs/Image", {
            "header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}, "height": 2, "width": 2,
            "encoding": "bayer_rggb8", "is_bigendian": 0, "step": 2, "data": bytes(4)}, T0)
    with pytest.raises(BadDataError, match=r"/camera/bayer.*bayer_rggb8"):
        decode_all(path)


def test_image_step_padding_is_removed(tmp_path: Path) -> None:
    path = tmp_path / "padded.mcap"
    pixels = np.arange(12, dtype=np.uint8).reshape(3, 4)
    padded = np.hstack((pixels, np.full((3, 4), 255, np.uint8)))
    with Ros2LogWriter(path) as w:
        w.write("/camera/image", "sensor_msgs/Image", {
            "header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}, "height": 3, "width": 4,
            "encoding": "mono8", "is_bigendian": 0, "step": 8, "data": padded.tobytes()}, T0)
    [(_, got)] = decode_all(path)
    np.testing.assert_array_equal(got.pixels, pixels)
    assert cv2.countNonZero(got.pixels) == 11
