"""3D LiDAR odometry on KISS-ICP's registration core, frame by frame from SensorFrames.

The façade follows the KISS-ICP paper's steps with KISS-ICP's own components: predict the motion
(``prediction``: wheel odometry or the gyroscope when the log has them, else constant velocity),
deskew the sweep (``deskew``: per-point time checked before it is trusted), voxelize it, register
it to the local map and update the threshold and the map (``tracking``: with the degeneracy and
failure checks and the recovery KISS-ICP's pipeline lacks), then report the step at a chosen
reference time in the base frame with its covariance (``covariance``). KISS-ICP deskews each sweep
to its last point, so its poses are those of the last point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.mapping import get_voxel_hash_map
from kiss_icp.registration import get_registration
from kiss_icp.voxelization import voxel_down_sample

from pipeline.errors import BadDataError
from pipeline.geometry import invert_pose, transform_points
from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.covariance import StepCovariance
from pipeline.odometry.deskew import Deskewer, TimeReport
from pipeline.odometry.fusion import StepFusion
from pipeline.odometry.health import Degeneracy, RobustnessReport
from pipeline.odometry.kiss_settings import kiss_config
from pipeline.odometry.neighbours import NeighbourTree
from pipeline.odometry.prediction import Guess, Predictor
from pipeline.odometry.tracking import Track, Tracker, voxelized
from pipeline.types import OdometryStep, PointCloud, SensorFrame

_DESKEW_BINS = 256  # times within a sweep the gyroscope's rotation is taken at (200 deg/s, 0.1 s: 0.08 deg apart)


@dataclass
class _Sweep:
    """One sweep on its way through a step: its points (deskewed where they could be), those thinned
    for the map and for registering, and the pose ICP starts from."""

    points: np.ndarray
    frame_points: np.ndarray
    source: np.ndarray
    initial: np.ndarray
    deskewed: bool
    searched: bool  # the heading search overruled the prediction


class KissOdometry:
    """Odometry of one LiDAR: ``step(frame)`` registers the sweep and returns an OdometryStep."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        kiss = kiss_config(config)
        self.voxel_size = kiss.mapping.voxel_size
        self.predictor = Predictor(config.initial_guess)
        self.deskewer = Deskewer(kiss)
        self.tracker = Tracker(config, kiss, self.voxel_size)
        sigma = config.residual_sigma_m
        self.covariance = StepCovariance(sigma or config.residual_sigma_voxels * self.voxel_size,
                                         sigma or config.gyro_residual_sigma_voxels * self.voxel_size,
                                         config.robustness.degenerate_sigma_m)
        self._pose = np.eye(4)  # of the sensor at its last sweep end, in the first sweep's frame
        self._last_reported = np.eye(4)
        self._T_odom_first = np.eye(4)  # the base where the first sweep began, in the odometry frame (the first pose)
        self._T_base_sensor: np.ndarray | None = None  # the first frame's extrinsics: the base the poses are of
        self._T_base_scan = np.eye(4)  # the last deskewed sweep in its reported base frame
        self._deskewed = np.zeros((0, 3))  # the last sweep at full resolution, deskewed, in its sensor frame
        self._index = 0
        self.fusion = StepFusion(config.fusion)
        self.last_points_base: np.ndarray | None = None  # the last frame, deskewed and thinned, in its base frame
        self.sensor_origin_base = np.zeros(3)
        self.last_keyframe = None  # keyframes with visual observations are a camera's

    @property
    def times(self) -> TimeReport:
        return self.deskewer.times

    @property
    def robustness(self) -> RobustnessReport:
        return self.tracker.robustness

    def metrics(self) -> dict:
        """How the sweeps were deskewed, and which frames were judged lost, recovered or degenerate."""
        return {"deskewed_frames": self.times.deskewed, "imu_deskewed_frames": self.times.imu_deskewed,
                "continuous_time_frames": self.times.continuous, "deskew_skipped": self.times.skipped,
                "robustness": self.robustness.metrics(), "fusion": self.fusion.report.metrics()}

    def deskewed_points_base(self) -> np.ndarray:
        """The last frame's points at full resolution, deskewed and range-limited, in its reported base frame."""
        return transform_points(self._T_base_scan, self._deskewed)

    def step(self, frame: SensorFrame) -> OdometryStep:
        """Predict, deskew, voxelize, register to the local map (checked, recovered), update the map."""
        cloud = frame.data
        if not isinstance(cloud, PointCloud):
            raise BadDataError(f"frame {frame.index}: KISS-ICP odometry needs point clouds, got {type(cloud).__name__}")
        T_bs = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
        if self._T_base_sensor is None:
            self._T_base_sensor = T_bs
        self.predictor.add(frame)
        self.fusion.observe(frame.wheel_odometry)
        times, start_ns, end_ns = self.deskewer.sweep_times(cloud, self.predictor.period_ns, self._index)
        predicted, guess = self.predictor.predict(start_ns, end_ns, T_bs, self._index)
        sweep = self._prepared(cloud, times, (start_ns, end_ns), predicted, guess, T_bs)
        prior = self.fusion.prior(guess, T_bs @ predicted @ invert_pose(T_bs),
                                  (end_ns - self.predictor.since(start_ns)) / 1e9)
        pose, state, information, degeneracy = self._registered(sweep, guess, cloud, times, prior, T_bs)
        self.predictor.advance(self._pose, pose, state in (Track.TRACKED, Track.FIRST), start_ns, end_ns, guess, predicted)
        self._pose = pose
        return self._report(frame, sweep, pose, information, degeneracy, state is Track.LOST, (start_ns, end_ns), guess)

    def _prepared(self, cloud: PointCloud, times: np.ndarray | None, span: tuple[int, int], predicted: np.ndarray,
                  guess: Guess, T_bs: np.ndarray) -> _Sweep:
        """The sweep deskewed by the prediction where it can be, thinned, and the pose ICP starts from:
        the heading search's where a prediction no sensor measured leaves too little overlap."""
        deskew = self.config.deskew and times is not None and guess is not Guess.NONE
        if deskew:
            assert times is not None
            sweep_motion = self.predictor.over_sweep(predicted, *span, self._index)
            rotations = None if not guess.gyro else self.predictor.gyro.rotations(
                span[0], np.linspace(*span, _DESKEW_BINS).astype(np.int64))
            points = self.deskewer.undistort(cloud, times, sweep_motion, rotations, T_bs)
        else:
            points = self.deskewer.range_filtered(cloud.points_xyz)
        frame_points, source = voxelized(points, self.voxel_size, self._index)
        initial = self._pose @ predicted
        searched = None if self._index == 0 or guess.measured else \
            self.tracker.searched_prediction(source, initial, self._pose, self._index)
        if searched is not None:
            initial = searched
            if deskew:  # deskewed by the motion the search has just overruled: take the sweep as measured
                deskew = False
                points = self.deskewer.range_filtered(cloud.points_xyz)
                frame_points, source = voxelized(points, self.voxel_size, self._index)
        return _Sweep(points, frame_points, source, initial, deskew, searched is not None)

    def _registered(self, sweep: _Sweep, guess: Guess, cloud: PointCloud, times: np.ndarray | None,
                    prior: np.ndarray | None, T_bs: np.ndarray) -> tuple[np.ndarray, Track, np.ndarray, Degeneracy]:
        """The sweep registered to the map (checked, recovered, fitted in continuous time where it is
        bent) and, where ``prior`` gives the measured prediction's information, fused with it; its
        information and degeneracy; the map updated with it unless it is lost."""
        self.times.deskewed += int(sweep.deskewed)
        information = self.covariance.information(sweep.source, sweep.deskewed and guess.gyro)
        # For the degeneracy check, then as the next frame's overlap reference.
        dense = NeighbourTree(sweep.frame_points)
        degeneracy = self.tracker.degeneracy(sweep.source, dense)
        bent = sweep.searched and self.config.deskew and self.config.robustness.continuous_time
        measured_sweep = (cloud.points_xyz, times) if bent and times is not None else None
        pose, state = sweep.initial, Track.FIRST
        if self._index > 0:
            pose, state = self.tracker.register(sweep.source, sweep.frame_points, sweep.initial, degeneracy,
                                                guess.measured, measured_sweep, self._index)
        if prior is not None and state is Track.TRACKED:  # a lost or recovered frame's registration is no measurement
            fused = self.fusion.fuse(self._index, self._pose, sweep.initial, pose, information, prior, T_bs)
            pose, information = fused.pose, fused.information
        elif state is not Track.FIRST:
            self.fusion.placed(information)
        fitted = self.tracker.fitted
        if fitted is not None:  # deskewed by its fitted begin and end poses: the map takes it so
            sweep.points, sweep.frame_points, sweep.deskewed = fitted.points, fitted.frame_points, True
            dense = NeighbourTree(fitted.frame_points)
            self.times.deskewed += 1
            self.times.continuous += 1
        if state is not Track.LOST:  # a lost frame's points would corrupt the map and the next overlap check
            self.tracker.remember(sweep.frame_points, dense, pose)
        return pose, state, information, degeneracy

    def _report(self, frame: SensorFrame, sweep: _Sweep, pose_end: np.ndarray, information: np.ndarray,
                degeneracy: Degeneracy, lost: bool, span: tuple[int, int], guess: Guess) -> OdometryStep:
        """The step in the base frame at the configured reference time, with its covariance."""
        start_ns, end_ns = span
        reference = {"stamp": frame.stamp_ns, "start": start_ns, "end": end_ns}[self.config.reference_time]
        T_bs = self._T_base_sensor
        assert T_bs is not None
        pose_at = pose_end
        if self.tracker.fitted is not None:  # the fitted sweep knows the pose at any instant within it
            pose_at = self.tracker.fitted.motion.at((reference - start_ns) / max(end_ns - start_ns, 1))
        elif reference != end_ns:
            pose_at = pose_end @ self.predictor.motion_to(reference, end_ns, guess, T_bs)
        T_first_base = T_bs @ pose_at @ invert_pose(T_bs)  # in the frame of the base where the first sweep began
        if self._index == 0:  # the odometry's frame is the base at its first pose, as every estimator starts there
            self._T_odom_first = invert_pose(T_first_base)
        T_odom_base = self._T_odom_first @ T_first_base
        T_delta = invert_pose(self._last_reported) @ T_odom_base
        covariance = self.covariance.of_step(information, degeneracy, lost, T_bs)
        step = OdometryStep(self._index, reference, T_odom_base, T_delta, covariance, sweep.deskewed, guess)
        self._T_base_scan = invert_pose(T_first_base) @ T_bs @ pose_end  # the deskewed scan in the reported base
        self._deskewed = sweep.points
        self.last_points_base = transform_points(self._T_base_scan, sweep.frame_points)
        self.sensor_origin_base = T_bs[:3, 3].copy()
        self._last_reported = T_odom_base
        self._index += 1
        return step


def register_scans(source: np.ndarray, target: np.ndarray, voxel_size: float = 0.5,
                   initial_guess: np.ndarray | None = None, iterations: int = 500) -> np.ndarray:
    """T_target_source aligning two clouds: KISS-ICP's registration, coarse to fine, then a
    point-to-plane refinement (Open3D) at a fifth of the voxel size.

    The target becomes a voxel map and the source is registered with a shrinking correspondence
    distance (3, 1, 0.3 voxels), so a start a few decimetres off still converges; point-to-plane
    on the finer clouds then removes the bias point-to-point leaves on sampled surfaces.
    """
    import open3d as o3d  # only here: importing it costs half a second the odometry does not need

    kiss = KISSConfig()
    kiss.mapping.voxel_size = voxel_size
    kiss.data.max_range = float(np.linalg.norm(target, axis=1).max()) + voxel_size
    kiss.registration.max_num_iterations = iterations
    voxel_map = get_voxel_hash_map(kiss)
    voxel_map.add_points(voxel_down_sample(target, voxel_size * 0.5))
    points = voxel_down_sample(source, voxel_size * 0.5)
    registration = get_registration(kiss)
    pose = np.eye(4) if initial_guess is None else initial_guess
    for distance in (3.0 * voxel_size, voxel_size, 0.3 * voxel_size):
        pose = registration.align_points_to_map(points, voxel_map, pose, distance, distance / 3)
    fine = voxel_size / 5
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)).voxel_down_sample(fine)
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(fine)
    target_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * fine, max_nn=20))
    registration_o3d = o3d.pipelines.registration
    refined = registration_o3d.registration_icp(
        source_cloud, target_cloud, 2 * fine, pose, registration_o3d.TransformationEstimationPointToPlane(),
        registration_o3d.ICPConvergenceCriteria(max_iteration=50))
    return np.asarray(refined.transformation)
