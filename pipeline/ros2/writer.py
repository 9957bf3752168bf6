"""Writes slamkit's vocabulary as ROS 2 messages into an MCAP log, without ROS installed.

Used by the simulator, the sample log in ``data/`` and the tests: every message it writes is what a
ROS 2 recorder would write, so the MCAP source reads these logs like any recording.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from mcap.records import Schema
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

from pipeline.geometry import quat_wxyz_from_matrix
from pipeline.ros2.pointcloud2 import encode_pointcloud2, stamp_dict
from pipeline.ros2.schemas import msgdef, schema_name
from pipeline.types import CameraInfo, Image, ImuSample, LaserScan, PoseStamped, TransformStamped, WheelOdometry


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp_dict(stamp_ns), "frame_id": frame_id}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q_wxyz: np.ndarray) -> dict[str, float]:
    return {"w": float(q_wxyz[0]), "x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3])}


def _pose(T: np.ndarray) -> dict[str, Any]:
    return {"position": _xyz(T[:3, 3]), "orientation": _quat(quat_wxyz_from_matrix(T[:3, :3]))}


def _transform(t: TransformStamped) -> dict[str, Any]:
    T = t.T_parent_child
    return {
        "header": _header(t.stamp_ns, t.parent_frame),
        "child_frame_id": t.child_frame,
        "transform": {"translation": _xyz(T[:3, 3]), "rotation": _quat(quat_wxyz_from_matrix(T[:3, :3]))},
    }


class Ros2LogWriter:
    """An MCAP file of ROS 2 messages; use as a context manager so the summary gets written."""

    def __init__(
        self,
        path: str | Path,
        chunk_size: int = 4 * 1024 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._schemas: dict[str, Schema] = {}

    def __enter__(self) -> Ros2LogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Write the summary and close the file."""
        if not self._file.closed:
            self._writer.finish()
            self._file.close()

    def write(self, topic: str, type_name: str, message: dict[str, Any], log_time_ns: int) -> None:
        """Write one message given as a dict of ``pkg/Type`` (e.g. ``sensor_msgs/PointCloud2``)."""
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self._writer.register_msgdef(schema_name(type_name), msgdef(type_name))
            self._schemas[type_name] = schema
        self._writer.write_message(topic, schema, message, log_time=int(log_time_ns), publish_time=int(log_time_ns))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int) -> None:
        self._writer.add_attachment(create_time=int(log_time_ns), log_time=int(log_time_ns), name=name,
                                    media_type=media_type, data=data)

    def write_pointcloud(
        self, topic: str, points: np.ndarray, stamp_ns: int, frame_id: str, log_time_ns: int | None = None, **layout: Any
    ) -> None:
        """Write a structured array as PointCloud2 (see ``encode_pointcloud2`` for ``layout``)."""
        message = encode_pointcloud2(points, stamp_ns, frame_id, **layout)
        self.write(topic, "sensor_msgs/PointCloud2", message, stamp_ns if log_time_ns is None else log_time_ns)

    def write_scan(self, topic: str, scan: LaserScan) -> None:
        message = {
            "header": _header(scan.stamp_ns, scan.frame_id),
            "angle_min": scan.angle_min,
            "angle_max": scan.angle_min + scan.angle_increment * (len(scan.ranges) - 1),
            "angle_increment": scan.angle_increment,
            "time_increment": scan.time_increment,
            "scan_time": scan.scan_time,
            "range_min": scan.range_min,
            "range_max": scan.range_max,
            "ranges": scan.ranges.tolist(),
            "intensities": [] if scan.intensities is None else scan.intensities.tolist(),
        }
        self.write(topic, "sensor_msgs/LaserScan", message, scan.stamp_ns)

    def write_image(self, topic: str, image: Image) -> None:
        pixels = np.ascontiguousarray(image.pixels)
        height, width = pixels.shape[:2]
        message = {
            "header": _header(image.stamp_ns, image.frame_id),
            "height": height,
            "width": width,
            "encoding": image.encoding.value,
            "is_bigendian": 0,
            "step": pixels.strides[0],
            "data": pixels.astype(pixels.dtype.newbyteorder("<")).tobytes(),
        }
        self.write(topic, "sensor_msgs/Image", message, image.stamp_ns)

    def write_compressed_image(self, topic: str, image: Image, fmt: str = "png") -> None:
        """Write a colour (BGR/RGB), mono or 16-bit image compressed as ``png`` or ``jpeg``."""
        pixels = image.pixels
        if image.encoding.value == "rgb8":
            pixels = pixels[:, :, ::-1]
        ok, encoded = cv2.imencode(".png" if fmt == "png" else ".jpg", pixels)
        if not ok:
            raise ValueError(f"OpenCV could not encode the image as {fmt}")
        message = {"header": _header(image.stamp_ns, image.frame_id), "format": fmt, "data": encoded.tobytes()}
        self.write(topic, "sensor_msgs/CompressedImage", message, image.stamp_ns)

    def write_camera_info(self, topic: str, info: CameraInfo) -> None:
        message = {
            "header": _header(info.stamp_ns, info.frame_id),
            "height": info.height,
            "width": info.width,
            "distortion_model": info.distortion_model,
            "d": info.D.tolist(),
            "k": info.K.reshape(-1).tolist(),
            "r": info.R.reshape(-1).tolist(),
            "p": info.P.reshape(-1).tolist(),
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        self.write(topic, "sensor_msgs/CameraInfo", message, info.stamp_ns)

    def write_imu(self, topic: str, imu: ImuSample) -> None:
        no_orientation = imu.quat_wxyz is None
        message = {
            "header": _header(imu.stamp_ns, imu.frame_id),
            "orientation": _quat(np.array((1.0, 0, 0, 0)) if imu.quat_wxyz is None else imu.quat_wxyz),
            "orientation_covariance": [-1.0 if no_orientation else 0.0] + [0.0] * 8,
            "angular_velocity": _xyz(imu.angular_velocity),
            "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": _xyz(imu.linear_acceleration),
            "linear_acceleration_covariance": [0.0] * 9,
        }
        self.write(topic, "sensor_msgs/Imu", message, imu.stamp_ns)

    def write_odometry(self, topic: str, odom: WheelOdometry) -> None:
        message = {
            "header": _header(odom.stamp_ns, odom.frame_id),
            "child_frame_id": odom.child_frame_id,
            "pose": {"pose": _pose(odom.T_odom_base), "covariance": odom.pose_covariance.reshape(-1).tolist()},
            "twist": {
                "twist": {"linear": _xyz(odom.twist_linear), "angular": _xyz(odom.twist_angular)},
                "covariance": odom.twist_covariance.reshape(-1).tolist(),
            },
        }
        self.write(topic, "nav_msgs/Odometry", message, odom.stamp_ns)

    def write_pose(self, topic: str, pose: PoseStamped) -> None:
        """PoseWithCovarianceStamped when the pose has a covariance, PoseStamped otherwise."""
        header = _header(pose.stamp_ns, pose.frame_id)
        if pose.covariance is None:
            self.write(topic, "geometry_msgs/PoseStamped", {"header": header, "pose": _pose(pose.T)}, pose.stamp_ns)
        else:
            message = {"header": header, "pose": {"pose": _pose(pose.T), "covariance": pose.covariance.reshape(-1).tolist()}}
            self.write(topic, "geometry_msgs/PoseWithCovarianceStamped", message, pose.stamp_ns)

    def write_tf(self, transforms: list[TransformStamped], static: bool = False, log_time_ns: int | None = None) -> None:
        """A ``tf2_msgs/TFMessage`` on ``/tf`` or ``/tf_static``."""
        message = {"transforms": [_transform(t) for t in transforms]}
        stamp = transforms[0].stamp_ns if log_time_ns is None else log_time_ns
        self.write("/tf_static" if static else "/tf", "tf2_msgs/TFMessage", message, stamp)

    def write_transform_stamped(self, topic: str, transform: TransformStamped) -> None:
        self.write(topic, "geometry_msgs/TransformStamped", _transform(transform), transform.stamp_ns)
