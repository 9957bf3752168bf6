"""The role slamkit gives a topic (lidar, imu, ground truth, ...) from its type and name."""

from __future__ import annotations

from enum import Enum

from pipeline.ros2.convert import POSE_CONVERTERS, normalize_schema_name


class Role(str, Enum):
    """What a topic is to the pipeline."""

    LIDAR = "lidar"
    SCAN = "scan"
    CAMERA = "camera"
    DEPTH = "depth"
    CAMERA_INFO = "camera_info"
    IMU = "imu"
    ODOMETRY = "odometry"
    TF = "tf"
    GROUND_TRUTH = "ground_truth"
    POSE = "pose"
    LANDMARKS = "landmarks"  # a landmark log's sightings
    UNSUPPORTED = "unsupported"


PRIMARY_ROLES = (Role.LIDAR, Role.SCAN, Role.CAMERA)

_ROLE_OF_TYPE: dict[str, Role] = {
    "sensor_msgs/msg/PointCloud2": Role.LIDAR,
    "sensor_msgs/msg/LaserScan": Role.SCAN,
    "sensor_msgs/msg/Image": Role.CAMERA,
    "sensor_msgs/msg/CompressedImage": Role.CAMERA,
    "sensor_msgs/msg/CameraInfo": Role.CAMERA_INFO,
    "sensor_msgs/msg/Imu": Role.IMU,
    "nav_msgs/msg/Odometry": Role.ODOMETRY,
    "tf2_msgs/msg/TFMessage": Role.TF,
    "geometry_msgs/msg/TransformStamped": Role.TF,
    "geometry_msgs/msg/PoseStamped": Role.POSE,
    "geometry_msgs/msg/PoseWithCovarianceStamped": Role.POSE,
}


def role_of(topic: str, schema_name: str, message_encoding: str, ground_truth_topic: str) -> Role:
    """The role of one topic; ``ground_truth_topic`` is the topic configured to carry truth."""
    schema = normalize_schema_name(schema_name)
    readable = message_encoding == "cdr" or (message_encoding == "ros1" and schema == "sensor_msgs/msg/PointCloud2")
    if not readable or schema not in _ROLE_OF_TYPE:  # ROS 1 encoding: a bag's clouds, parsed as they are
        return Role.UNSUPPORTED
    if topic == ground_truth_topic and schema in POSE_CONVERTERS:
        return Role.GROUND_TRUTH
    role = _ROLE_OF_TYPE[schema]
    if role is Role.CAMERA and "depth" in topic.lower():
        return Role.DEPTH
    return role
