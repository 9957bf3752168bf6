"""The lean profile of the LiDAR odometry (``odometry.profile=lean``): KISS-ICP's own pipeline step.

The library's ``KissICP`` registers each sweep (constant-velocity prediction, deskew by per-point
time, voxelization, adaptive threshold, the local map) and nothing else runs: no failure or
degeneracy checks, no recovery, no gyro or wheel prediction, no fusion, and no step covariance
(the steps carry zeros, so only ``--backend none`` takes them). It is for users who want
kiss_icp_pipeline's speed with slamkit's reading, run folder and evaluation; the robust profile
(``pipeline.odometry.kiss``) stays the default.
"""

from __future__ import annotations

import numpy as np
from kiss_icp.kiss_icp import KissICP
from kiss_icp.voxelization import voxel_down_sample

from pipeline.errors import BadDataError
from pipeline.geometry import invert_pose, transform_points
from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.kiss_settings import kiss_config
from pipeline.types import OdometryStep, PointCloud, SensorFrame

_NO_COVARIANCE = np.zeros((6, 6))


class LeanKissOdometry:
    """Poses by ``KissICP.register_frame`` alone, reported in the base frame at each sweep's stamp."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        self._kiss_config = kiss_config(config)
        self._odometry: KissICP | None = None
        self._deviations: list[np.ndarray] = []  # what the adaptive threshold learnt, replayed after a checkpoint
        self._T_base_sensor: np.ndarray | None = None
        self._last_reported = np.eye(4)
        self._deskewed = np.zeros((0, 3))  # the last sweep, deskewed, in its sensor frame
        self._thinned: np.ndarray | None = None  # last_points_base, once made
        self._T_base_scan = np.eye(4)
        self._index = 0
        self.sensor_origin_base = np.zeros(3)
        self.last_keyframe = None  # keyframes with visual observations are a camera's

    @property
    def last_points_base(self) -> np.ndarray | None:
        """The last sweep thinned as KISS-ICP's map takes it, in its base frame (made once a frame, when asked)."""
        if self._thinned is None and len(self._deskewed):
            self._thinned = transform_points(self._T_base_scan,
                                      voxel_down_sample(self._deskewed, self._kiss_config.mapping.voxel_size * 0.5))
        return self._thinned

    def deskewed_points_base(self) -> np.ndarray:
        return transform_points(self._T_base_scan, self._deskewed)

    def metrics(self) -> dict:
        return {"profile": "lean", "deskew": bool(self._kiss_config.data.deskew)}

    def step(self, frame: SensorFrame) -> OdometryStep:
        """Register the sweep with KISS-ICP and report the step."""
        cloud = frame.data
        if not isinstance(cloud, PointCloud):
            raise BadDataError(f"frame {frame.index}: KISS-ICP odometry needs point clouds, got {type(cloud).__name__}")
        if self._odometry is None:
            self._T_base_sensor = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
            self._kiss_config.data.deskew = self.config.deskew and cloud.times is not None
            self._odometry = KissICP(self._kiss_config)
        odometry = self._odometry
        deskew = self._kiss_config.data.deskew and cloud.times is not None
        times = cloud.times if deskew else np.zeros(len(cloud))
        predicted = odometry.last_pose @ odometry.last_delta
        self._deskewed, _ = odometry.register_frame(cloud.points_xyz, times)
        self._thinned = None
        self._deviations.append(invert_pose(predicted) @ odometry.last_pose)
        T_bs = self._T_base_sensor
        assert T_bs is not None
        T_odom_base = T_bs @ odometry.last_pose @ invert_pose(T_bs)
        step = OdometryStep(self._index, frame.stamp_ns, T_odom_base, invert_pose(self._last_reported) @ T_odom_base,
                            _NO_COVARIANCE, deskew)
        self._T_base_scan = T_bs
        self.sensor_origin_base = T_bs[:3, 3].copy()
        self._last_reported = T_odom_base
        self._index += 1
        return step

    def __getstate__(self) -> dict:
        """Picklable state (for a checkpoint): KISS-ICP's map as its points, its poses, and the deviations."""
        state = {k: v for k, v in self.__dict__.items() if k != "_odometry"}
        if self._odometry is not None:
            state["kiss"] = (self._odometry.local_map.point_cloud(), self._odometry.last_pose, self._odometry.last_delta)
        return state

    def __setstate__(self, state: dict) -> None:
        """Rebuild KissICP: the map from its points, the threshold by replaying its deviations."""
        kiss = state.pop("kiss", None)
        self.__dict__.update(state)
        self._odometry = None
        if kiss is not None:
            points, last_pose, last_delta = kiss
            self._odometry = odometry = KissICP(self._kiss_config)
            if len(points):
                odometry.local_map.add_points(points)
            odometry.last_pose, odometry.last_delta = last_pose, last_delta
            for deviation in self._deviations:
                odometry.adaptive_threshold.update_model_deviation(deviation)
