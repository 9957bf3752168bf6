"""Decoded ROS 2 messages (mcap-ros2-support objects) to slamkit's vocabulary.

Each converter takes the decoded message and returns slamkit types; arrays are numpy views or one
vectorized copy of the message bytes. ``CONVERTERS`` maps a ROS 2 schema name to its converter.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from pipeline.errors import BadDataError
from pipeline.geometry import pose_from_translation_quat
from pipeline.ros2.pointcloud2 import decode_pointcloud2
from pipeline.types import (
    CameraInfo,
    Image,
    ImuSample,
    LaserScan,
    PixelFormat,
    PointCloud,
    PoseStamped,
    TransformStamped,
    WheelOdometry,
)


def stamp_ns(header: Any) -> int:
    """Nanoseconds of a ``std_msgs/Header`` stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def normalize_schema_name(name: str) -> str:
    """``pkg/msg/Type`` for either ``pkg/msg/Type`` or the ROS 1 style ``pkg/Type``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _vector(v: Any) -> np.ndarray:
    return np.array((v.x, v.y, v.z), dtype=np.float64)


def _quat_wxyz(q: Any) -> np.ndarray:
    return np.array((q.w, q.x, q.y, q.z), dtype=np.float64)


def _pose_matrix(pose: Any) -> np.ndarray:
    return pose_from_translation_quat(_vector(pose.position), _quat_wxyz(pose.orientation))


def to_pointcloud(msg: Any, topic: str) -> PointCloud:
    return decode_pointcloud2(msg, stamp_ns(msg.header), topic)


def to_laser_scan(msg: Any, topic: str) -> LaserScan:
    return LaserScan(
        stamp_ns=stamp_ns(msg.header),
        frame_id=msg.header.frame_id,
        angle_min=float(msg.angle_min),
        angle_increment=float(msg.angle_increment),
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        ranges=np.asarray(msg.ranges, dtype=np.float32),
        intensities=np.asarray(msg.intensities, dtype=np.float32) if len(msg.intensities) else None,
        time_increment=float(msg.time_increment),
        scan_time=float(msg.scan_time),
    )


_RAW_LAYOUT: dict[str, tuple[str, int]] = {
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "16UC1": ("u2", 1),
    "mono16": ("u2", 1),
    "32FC1": ("f4", 1),
}
_PIXEL_FORMAT_OF = {"8UC1": PixelFormat.MONO8, "mono16": PixelFormat.DEPTH_16UC1}


def to_image(msg: Any, topic: str) -> Image:
    """An Image from ``sensor_msgs/Image``; honours ``step`` padding and big-endian depth."""
    where = f"Image on {topic} at {stamp_ns(msg.header)} ns"
    if msg.encoding not in _RAW_LAYOUT:
        raise BadDataError(f"{where}: unsupported encoding '{msg.encoding}' (supported: {', '.join(_RAW_LAYOUT)})")
    code, channels = _RAW_LAYOUT[msg.encoding]
    dtype = np.dtype(code).newbyteorder(">" if msg.is_bigendian else "<")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes or len(msg.data) < height * step:
        raise BadDataError(f"{where}: {len(msg.data)} bytes with step {step} cannot hold {height}x{width} {msg.encoding}")
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=height * step).reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype).reshape((height, width) if channels == 1 else (height, width, channels))
    fmt = _PIXEL_FORMAT_OF.get(msg.encoding, msg.encoding)
    return Image(stamp_ns(msg.header), msg.header.frame_id, PixelFormat(fmt), pixels.astype(dtype.newbyteorder("=")))


def to_compressed_image(msg: Any, topic: str) -> Image:
    """An Image from ``sensor_msgs/CompressedImage`` (JPEG or PNG), decoded by OpenCV."""
    where = f"CompressedImage on {topic} at {stamp_ns(msg.header)} ns"
    fmt = msg.format.lower()
    if "compresseddepth" in fmt:
        raise BadDataError(f"{where}: format '{msg.format}' (compressedDepth) is not supported; record raw depth images")
    import cv2  # only for compressed images: importing OpenCV costs a fifth of a second

    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    decoded = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED) if len(buffer) else None
    if decoded is None:
        raise BadDataError(f"{where}: the {len(buffer)} bytes are not a JPEG or PNG image OpenCV can decode")
    if decoded.ndim == 2:
        encoding = PixelFormat.DEPTH_16UC1 if decoded.dtype == np.uint16 else PixelFormat.MONO8
    else:
        decoded = decoded[:, :, :3]
        encoding = PixelFormat.BGR8  # OpenCV decodes colour as BGR
    return Image(stamp_ns(msg.header), msg.header.frame_id, encoding, decoded)


def to_camera_info(msg: Any, topic: str) -> CameraInfo:
    return CameraInfo(
        stamp_ns=stamp_ns(msg.header),
        frame_id=msg.header.frame_id,
        width=int(msg.width),
        height=int(msg.height),
        K=np.asarray(msg.k, dtype=np.float64).reshape(3, 3),
        D=np.asarray(msg.d, dtype=np.float64),
        distortion_model=msg.distortion_model,
        P=np.asarray(msg.p, dtype=np.float64).reshape(3, 4),
        R=_rectification(msg.r),
    )


def _rectification(r: Any) -> np.ndarray:
    """CameraInfo's R, or the identity where a driver left it all zeros (an unrectified mono camera)."""
    R = np.asarray(r, dtype=np.float64).reshape(3, 3)
    return np.eye(3) if not R.any() else R


def to_imu(msg: Any, topic: str) -> ImuSample:
    # ROS marks "no orientation" with orientation_covariance[0] == -1.
    has_orientation = len(msg.orientation_covariance) and msg.orientation_covariance[0] != -1.0
    quat = _quat_wxyz(msg.orientation)
    return ImuSample(
        stamp_ns=stamp_ns(msg.header),
        frame_id=msg.header.frame_id,
        angular_velocity=_vector(msg.angular_velocity),
        linear_acceleration=_vector(msg.linear_acceleration),
        quat_wxyz=quat if has_orientation and np.linalg.norm(quat) > 0 else None,
    )


def to_odometry(msg: Any, topic: str) -> WheelOdometry:
    return WheelOdometry(
        stamp_ns=stamp_ns(msg.header),
        frame_id=msg.header.frame_id,
        child_frame_id=msg.child_frame_id,
        T_odom_base=_pose_matrix(msg.pose.pose),
        twist_linear=_vector(msg.twist.twist.linear),
        twist_angular=_vector(msg.twist.twist.angular),
        pose_covariance=np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6),
        twist_covariance=np.asarray(msg.twist.covariance, dtype=np.float64).reshape(6, 6),
    )


def to_pose_stamped(msg: Any, topic: str) -> PoseStamped:
    return PoseStamped(stamp_ns(msg.header), msg.header.frame_id, _pose_matrix(msg.pose))


def to_pose_with_covariance(msg: Any, topic: str) -> PoseStamped:
    return PoseStamped(
        stamp_ns(msg.header),
        msg.header.frame_id,
        _pose_matrix(msg.pose.pose),
        np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6),
    )




def _transform(t: Any, static: bool) -> TransformStamped:
    return TransformStamped(
        stamp_ns=stamp_ns(t.header),
        parent_frame=t.header.frame_id,
        child_frame=t.child_frame_id,
        T_parent_child=pose_from_translation_quat(_vector(t.transform.translation), _quat_wxyz(t.transform.rotation)),
        static=static,
    )


def to_transforms(msg: Any, topic: str) -> list[TransformStamped]:
    """Every transform of a ``tf2_msgs/TFMessage``; those on ``/tf_static`` are marked static."""
    static = topic.rstrip("/").endswith("tf_static")
    return [_transform(t, static) for t in msg.transforms]


def to_transform(msg: Any, topic: str) -> list[TransformStamped]:
    return [_transform(msg, static=False)]


Converter = Callable[[Any, str], Any]

# The messages a pose can be read from (ground truth, evaluation); nav_msgs/Odometry carries its
# pose as a PoseWithCovariance, so it reads like PoseWithCovarianceStamped.
POSE_CONVERTERS: dict[str, Converter] = {
    "geometry_msgs/msg/PoseStamped": to_pose_stamped,
    "geometry_msgs/msg/PoseWithCovarianceStamped": to_pose_with_covariance,
    "nav_msgs/msg/Odometry": to_pose_with_covariance,
}

CONVERTERS: dict[str, Converter] = {
    "sensor_msgs/msg/PointCloud2": to_pointcloud,
    "sensor_msgs/msg/LaserScan": to_laser_scan,
    "sensor_msgs/msg/Image": to_image,
    "sensor_msgs/msg/CompressedImage": to_compressed_image,
    "sensor_msgs/msg/CameraInfo": to_camera_info,
    "sensor_msgs/msg/Imu": to_imu,
    "nav_msgs/msg/Odometry": to_odometry,
    "geometry_msgs/msg/PoseStamped": to_pose_stamped,
    "geometry_msgs/msg/PoseWithCovarianceStamped": to_pose_with_covariance,
    "geometry_msgs/msg/TransformStamped": to_transform,
    "tf2_msgs/msg/TFMessage": to_transforms,
}
