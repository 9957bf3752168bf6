"""The results MCAP: trajectory, landmarks, point-cloud map and occupancy grid in Foxglove's
well-known schemas (protobuf, through foxglove-schemas-protobuf and mcap-protobuf-support), so
Foxglove opens the run as it opens a recording.

Topics: ``/slamkit/pose`` (foxglove.PoseInFrame per frame, to scrub through), ``/slamkit/trajectory``
and ``/slamkit/ground_truth`` (foxglove.PosesInFrame, the whole path), ``/slamkit/landmarks``
(foxglove.SceneUpdate: one ellipsoid per landmark, its 95% covariance), ``/slamkit/map``
(foxglove.PointCloud) and ``/slamkit/occupancy`` (foxglove.Grid, one uint8 occupancy per cell).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from pipeline.geometry import quat_wxyz_from_matrix
from pipeline.mapping.occupancy import OccupancyGrid
from pipeline.types import Trajectory

FRAME = "map"
_SIGMA_95 = float(np.sqrt(5.991))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns) // 1_000_000_000, nanos=int(ns) % 1_000_000_000)


def _pose(T: np.ndarray) -> Pose:
    return _poses(T[None])[0]


def _poses(poses: np.ndarray) -> list[Pose]:
    """Protobuf poses of (N, 4, 4) poses, their numbers made plain floats in two calls (protobuf
    converts a numpy scalar at a time, which for a landmark log's 7,000 poses took a tenth of a second)."""
    positions = poses[:, :3, 3].tolist()
    quats = quat_wxyz_from_matrix(poses[:, :3, :3]).tolist()
    return [Pose(position=Vector3(x=px, y=py, z=pz), orientation=Quaternion(x=x, y=y, z=z, w=w))
            for (px, py, pz), (w, x, y, z) in zip(positions, quats)]


def _path(trajectory: Trajectory, poses: list[Pose] | None = None) -> PosesInFrame:
    """The whole trajectory as one message (``poses``: its protobuf poses, when already made)."""
    return PosesInFrame(timestamp=_stamp(trajectory.stamps_ns[-1]), frame_id=FRAME,
                        poses=_poses(trajectory.poses) if poses is None else poses)


def _landmarks(landmarks: list[dict], stamp_ns: int) -> SceneUpdate:
    entities = []
    for lm in landmarks:
        cov = np.array([[lm["cov_xx"], lm["cov_xy"]], [lm["cov_xy"], lm["cov_yy"]]])
        values, vectors = np.linalg.eigh(cov)
        yaw = float(np.arctan2(vectors[1, 1], vectors[0, 1]))
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:2, 3] = lm["x"], lm["y"]
        size = Vector3(x=max(2 * _SIGMA_95 * np.sqrt(max(values[1], 0)), 0.05),
                       y=max(2 * _SIGMA_95 * np.sqrt(max(values[0], 0)), 0.05), z=0.05)
        alpha = 0.4 + 0.6 * float(lm["existence"])
        entities.append(SceneEntity(timestamp=_stamp(stamp_ns), frame_id=FRAME, id=f"landmark-{lm['id']}",
                                    spheres=[SpherePrimitive(pose=_pose(T), size=size,
                                                             color=Color(r=0.85, g=0.15, b=0.1, a=alpha))]))
    return SceneUpdate(entities=entities)


def _cloud(points: np.ndarray, stamp_ns: int) -> PointCloud:
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32) for i, n in enumerate("xyz")]
    return PointCloud(timestamp=_stamp(stamp_ns), frame_id=FRAME, pose=_pose(np.eye(4)), point_stride=12, fields=fields,
                      data=np.ascontiguousarray(points, dtype=np.float32).tobytes())


def _grid(grid: OccupancyGrid, stamp_ns: int) -> Grid:
    """Occupancy 0-100 per cell (255 unknown), rows from the lowest y, as nav_msgs/OccupancyGrid counts it."""
    cells = np.where(grid.observed, np.round(100 * grid.probabilities()), 255).astype(np.uint8)
    origin = np.eye(4)
    origin[:2, 3] = grid.origin_xy
    rows, columns = cells.shape
    return Grid(timestamp=_stamp(stamp_ns), frame_id=FRAME, pose=_pose(origin), column_count=columns,
                cell_size=Vector2(x=grid.resolution, y=grid.resolution), row_stride=columns, cell_stride=1,
                fields=[PackedElementField(name="occupancy", offset=0, type=PackedElementField.UINT8)],
                data=cells.tobytes())


def write_results_mcap(path: Path, estimate: Trajectory, truth: Trajectory | None = None, landmarks: list[dict] | None = None,
                       cloud: np.ndarray | None = None, grid: OccupancyGrid | None = None) -> Path:
    """Write the results MCAP (to a temporary name, then renamed)."""
    temporary = path.with_name(f".{path.name}.tmp")
    end_ns = int(estimate.stamps_ns[-1])
    with open(temporary, "wb") as stream:
        writer = Writer(stream)
        poses = _poses(estimate.poses)
        for stamp, pose in zip(estimate.stamps_ns.tolist(), poses):
            writer.write_message("/slamkit/pose", PoseInFrame(timestamp=_stamp(stamp), frame_id=FRAME, pose=pose),
                                 log_time=stamp, publish_time=stamp)
        writer.write_message("/slamkit/trajectory", _path(estimate, poses), log_time=end_ns, publish_time=end_ns)
        if truth is not None and len(truth):
            writer.write_message("/slamkit/ground_truth", _path(truth), log_time=end_ns, publish_time=end_ns)
        if landmarks:
            writer.write_message("/slamkit/landmarks", _landmarks(landmarks, end_ns), log_time=end_ns, publish_time=end_ns)
        if cloud is not None and len(cloud):
            writer.write_message("/slamkit/map", _cloud(cloud, end_ns), log_time=end_ns, publish_time=end_ns)
        if grid is not None:
            writer.write_message("/slamkit/occupancy", _grid(grid, end_ns), log_time=end_ns, publish_time=end_ns)
        writer.finish()
    os.replace(temporary, path)
    return path
