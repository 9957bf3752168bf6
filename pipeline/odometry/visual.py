"""Camera odometry, frame by frame: ORB or SIFT keypoints with depth (RGB-D or stereo) tracked
against a local map of the last keyframes' points.

Each frame: predict the pose at constant velocity, match the local map's points to the frame's
keypoints near where the prediction projects them (the whole local map when that finds too few),
solve PnP with RANSAC (OpenCV), refine the pose on the inliers' reprojection and depth errors
(Huber, SciPy), gather the matches the refined pose finds and refine once more. The covariance of
the pose is the refinement's (J^T J)^-1. A frame that moved or turned far enough from the last
keyframe, or tracks too few points, becomes one: its unmatched keypoints with depth join the map.
A frame that loses tracking is relocalized against the stored keyframes; one that cannot be takes
the predicted pose, with a large covariance, and the map starts again from it.

OpenCV has the detector, the matcher's pieces and the PnP; the map, the keyframes and the
two-term refinement (pixels and depth, which PnP alone ignores) are written here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import BadDataError
from pipeline.geometry import adjoint, invert_pose, orthonormalized
from pipeline.odometry.config import VisualOdometryConfig
from pipeline.odometry.covariance import base_covariance
from pipeline.odometry.prediction import GyroHistory
from pipeline.odometry.rgbd_alignment import RgbdFrame, dense_motion, rgbd_frame
from pipeline.types import Image, OdometryStep, PixelFormat, SensorFrame, VisualKeyframe
from pipeline.vision.keypoints import (Keypoints, back_project, best_matches, descriptor_distances, frame_keypoints,
                                       pair_distances, to_gray)
from pipeline.vision.motion import guided_pairs, project, refine_pose

log = logging.getLogger(__name__)


@dataclass
class _Keyframe:
    """A keyframe kept for relocalization: its pose and its keypoints with depth, in the world.
    ``segment`` counts the tracking losses before it: keyframes of one segment share a frame, and
    only segment 0's is the odometry's own (a later one starts at a predicted pose)."""

    frame_index: int
    segment: int
    T_world_cam: np.ndarray
    descriptors: np.ndarray
    points_world: np.ndarray
    point_ids: np.ndarray


@dataclass
class _Tracked:
    """One frame's pose against the map: the pose, its covariance (right perturbation, camera frame,
    x y z roll pitch yaw), the inlier pairs (map point, keypoint) and their median reprojection error."""

    T_world_cam: np.ndarray
    covariance: np.ndarray
    map_rows: np.ndarray
    keypoint_rows: np.ndarray
    median_px: float


def _perturbed(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T exp(xi) for xi = (translation, rotation vector): a perturbation on the right."""
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
    D[:3, 3] = xi[:3]
    return T @ D


class LocalMap:
    """The points of the last keyframes: world positions, descriptors, ids, and the keyframe that last saw each."""

    def __init__(self) -> None:
        self.points = np.empty((0, 3))
        self.descriptors: np.ndarray | None = None
        self.ids = np.empty(0, np.int64)
        self.last_seen = np.empty(0, np.int64)

    def __len__(self) -> int:
        return len(self.points)

    def add(self, points: np.ndarray, descriptors: np.ndarray, ids: np.ndarray, keyframe: int) -> None:
        self.points = np.vstack((self.points, points))
        self.descriptors = descriptors.copy() if self.descriptors is None else np.vstack((self.descriptors, descriptors))
        self.ids = np.concatenate((self.ids, ids))
        self.last_seen = np.concatenate((self.last_seen, np.full(len(points), keyframe, np.int64)))

    def keep_since(self, keyframe: int) -> None:
        """Forget the points no keyframe since ``keyframe`` saw."""
        keep = self.last_seen >= keyframe
        self.points, self.ids, self.last_seen = self.points[keep], self.ids[keep], self.last_seen[keep]
        if self.descriptors is not None:
            self.descriptors = self.descriptors[keep]


class VisualOdometry:
    """The camera's motion from its keypoints; poses are of the base (the first frame's extrinsics)."""

    def __init__(self, config: VisualOdometryConfig) -> None:
        self.config = config
        self.last_points_base: np.ndarray | None = None
        self.sensor_origin_base = np.zeros(3)
        self._T_base_cam: np.ndarray | None = None
        self._T_world_cam = np.eye(4)
        self._covariance = np.zeros((6, 6))
        self._velocity = np.eye(4)
        self._map: LocalMap | None = None
        self._next_point_id = 0
        self.last_keyframe: VisualKeyframe | None = None
        self._frame: SensorFrame | None = None  # the frame being stepped (its image colours the keyframe's points)
        self._keyframes: list[_Keyframe] = []
        self._keyframe_count = 0
        self._segment = 0  # the tracking losses so far: the current map's frame is segment 0's only while 0
        self._reference_inliers: int | None = None  # what the last keyframe's first tracked frame tracked
        self._counts = {"frames": 0, "keyframes": 0, "lost_frames": 0, "relocalized_frames": 0, "rejoined_frames": 0,
                        "global_searches": 0, "frames_without_keypoints": 0, "gyro_predictions": 0,
                        "dense_frames": 0, "dense_rejected": 0}
        self._gyro_turn: np.ndarray | None = None  # the camera's rotation since the last frame, as the gyroscope measured
        self._rgbd: tuple[Image, Image] | None = None  # the last RGB-D frame, for the dense alignment of one keypoints miss
        self._gyro = GyroHistory()
        self._inliers: list[int] = []
        self._reprojection_px: list[float] = []
        self._last_stamp: int | None = None

    def metrics(self) -> dict:
        """Keyframes, lost and relocalized frames, and how well the frames tracked."""
        return {"visual": {**self._counts, "detector": self.config.detector,
                           "median_inliers": float(np.median(self._inliers)) if self._inliers else None,
                           "median_reprojection_px": float(np.median(self._reprojection_px))
                           if self._reprojection_px else None,
                           "map_points": len(self._map) if self._map is not None else 0}}

    def deskewed_points_base(self) -> np.ndarray | None:
        """The last frame's depth points in the base frame (a camera's image has no skew to remove)."""
        return self.last_points_base

    def step(self, frame: SensorFrame) -> OdometryStep:
        """Track the frame against the local map (else align it densely, relocalize it, or predict it), and keep
        it as a keyframe if due."""
        if not isinstance(frame.data, Image):
            raise BadDataError(f"frame {frame.index}: visual odometry needs images, got {type(frame.data).__name__}")
        if self._T_base_cam is None:
            self._T_base_cam = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
            self.sensor_origin_base = self._T_base_cam[:3, 3].copy()
        if self._last_stamp is not None and frame.stamp_ns <= self._last_stamp:
            raise BadDataError(f"{frame.topic} frame {frame.index}: stamp {frame.stamp_ns} ns is not after the previous "
                               f"frame's {self._last_stamp} ns; the images are out of order (sort the log by time)")
        keypoints = frame_keypoints(frame, self.config.detector, self.config.keypoints)
        self._counts["frames"] += 1
        self.last_keyframe, self._frame = None, frame
        self._cloud(frame, keypoints)
        if len(keypoints.pixels) < self.config.min_inliers:
            self._counts["frames_without_keypoints"] += 1
            if self._counts["frames_without_keypoints"] == 1:
                log.warning("%s frame %d: %d keypoints (a black, blurred or blank image?): it is aligned by its depth "
                            "or predicted; odometry.visual.keypoints sets the detection", frame.topic, frame.index,
                            len(keypoints.pixels))
        previous, previous_cov = self._T_world_cam, self._covariance
        pose, covariance, tracked = self._located(frame, keypoints, previous @ self._predicted_motion(frame))
        pose = orthonormalized(pose)
        T_delta = invert_pose(previous) @ pose
        if tracked:
            self._velocity = T_delta
        A = adjoint(invert_pose(T_delta))  # the previous pose's error, carried to the step's end
        step_covariance = covariance + A @ previous_cov @ A.T
        self._T_world_cam, self._covariance = pose, covariance
        self._last_stamp, self._frame = frame.stamp_ns, None
        X = self._T_base_cam
        X_inv = invert_pose(X)
        return OdometryStep(index=frame.index, stamp_ns=frame.stamp_ns, T_odom_base=X @ pose @ X_inv,
                            T_delta=X @ T_delta @ X_inv, covariance=base_covariance(step_covariance, X))

    def _predicted_motion(self, frame: SensorFrame) -> np.ndarray:
        """The camera's motion since the last frame: the last one's again (constant velocity), turned by
        what the gyroscope measured where the log has one (a camera swung by hand turns faster than
        any constant velocity predicts)."""
        self._gyro.add(frame.imu, frame.T_base_imu)
        motion = self._velocity.copy()
        if self._last_stamp is None or self._T_base_cam is None:
            return motion
        R_base = self._gyro.rotation(self._last_stamp, frame.stamp_ns)
        self._gyro_turn = None
        if R_base is not None:
            R_bc = self._T_base_cam[:3, :3]
            motion[:3, :3] = self._gyro_turn = R_bc.T @ R_base @ R_bc
            self._counts["gyro_predictions"] += 1
        return motion

    def _located(self, frame: SensorFrame, keypoints: Keypoints,
                 predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The frame's camera pose, its covariance, and whether it was measured from the last pose (not
        predicted, nor taken back into the frame of the keyframes before a tracking loss)."""
        assert frame.camera_info is not None  # frame_keypoints refused a frame without it
        K = frame.camera_info.K
        enough_depth = keypoints.has_depth.sum() >= self.config.min_inliers
        previous_rgbd, self._rgbd = self._rgbd, self._rgbd_of(frame)
        if self._map is None and self._counts["frames"] == 1:  # the first frame: the odometry's origin
            if enough_depth:
                self._start_map(keypoints, frame.index, predicted)
            return predicted, np.zeros((6, 6)), False
        segment = self._segment
        tracked = None if self._map is None else self._track(keypoints, predicted, K)
        if tracked is None:
            aligned = self._aligned(previous_rgbd, K, predicted)
            if aligned is not None:  # the pixels measured the motion from the last frame: the map goes on in its frame
                self._counts["dense_frames"] += 1
                self._map = None
                if enough_depth:
                    self._start_map(keypoints, frame.index, aligned[0])
                return aligned[0], aligned[1], True
            tracked = self._relocalize(keypoints, K, self._keyframes)
            if tracked is None:
                self._counts["lost_frames"] += 1
                log.info("%s frame %d: tracking lost; pose predicted, map restarted", frame.topic, frame.index)
                self._segment += 1
                self._map = None
                if enough_depth:
                    self._start_map(keypoints, frame.index, predicted)
                return predicted, self._lost_covariance(), False
            self._counts["relocalized_frames"] += 1
        elif self._keep_keyframe_if_due(keypoints, tracked, frame.index) and self._segment > 0:
            # A new keyframe after a loss: does it see what the keyframes before the loss saw?
            earlier = [k for k in self._keyframes if k.segment < self._segment][-self.config.rejoin_keyframes:]
            tracked = self._relocalize(keypoints, K, earlier) or tracked
        self._inliers.append(len(tracked.map_rows))
        self._reprojection_px.append(tracked.median_px)
        if self._segment < segment:
            self._counts["rejoined_frames"] += 1
            log.info("%s frame %d: back in the map of the frames before tracking was lost", frame.topic, frame.index)
            return tracked.T_world_cam, self._lost_covariance(), False
        return tracked.T_world_cam, tracked.covariance, True

    def _rgbd_of(self, frame: SensorFrame) -> tuple[Image, Image] | None:
        """The frame's colour and depth images, for the next frame's dense alignment (RGB-D frames only)."""
        if frame.depth is None or not self.config.dense_fallback:
            return None
        return frame.data, frame.depth  # type: ignore[return-value]  # a camera frame's data is an Image

    def _aligned(self, previous: tuple[Image, Image] | None, K: np.ndarray,
                 predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose and covariance of a frame keypoints could not track, aligned densely against the last one."""
        if previous is None or self._rgbd is None:
            return None

        def prepared(images: tuple[Image, Image]) -> RgbdFrame:  # converted only for the frames that need it
            return rgbd_frame(to_gray(images[0]), images[1].depth_m())

        expected = invert_pose(self._T_world_cam) @ predicted
        found = dense_motion(prepared(previous), prepared(self._rgbd), K, expected, self.config.keypoints.max_depth_m)
        if found is None:
            return None
        T_prev_cur, information = found
        jump = float(np.linalg.norm(T_prev_cur[:3, 3] - expected[:3, 3]))
        turn = np.degrees(Rotation.from_matrix(expected[:3, :3].T @ T_prev_cur[:3, :3]).magnitude())
        # An alignment that moved far from the prediction, or turned otherwise than the gyroscope measured, went astray.
        if jump > self.config.dense_max_jump_m or (self._gyro_turn is not None
                                                    and turn > self.config.max_gyro_disagreement_deg):
            self._counts["dense_rejected"] += 1
            return None
        try:
            covariance = self.config.covariance_scale * np.linalg.inv(information + 1e-9 * np.eye(6))
        except np.linalg.LinAlgError:
            return None
        return self._T_world_cam @ T_prev_cur, 0.5 * (covariance + covariance.T)

    def _lost_covariance(self) -> np.ndarray:
        sigma = self.config.lost_sigma_m
        return np.diag([sigma**2] * 3 + [(0.1 * sigma) ** 2] * 3)

    def _cloud(self, frame: SensorFrame, keypoints: Keypoints) -> None:
        """The frame's points for the maps, in the base frame: its depth image thinned, or its keypoints with depth."""
        if frame.depth is not None and frame.camera_info is not None:
            stride = self.config.cloud_stride_px
            depth = frame.depth.depth_m()[::stride, ::stride]
            v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
            keep = np.isfinite(depth) & (depth <= self.config.keypoints.max_depth_m)
            pixels = np.column_stack((u[keep], v[keep])).astype(np.float64) * stride
            zeros = np.zeros(int(keep.sum()))
            points, _ = back_project(pixels, depth[keep].astype(np.float64), zeros, zeros, frame.camera_info.K)
        else:
            points = keypoints.points[keypoints.has_depth]
        X = self._T_base_cam if self._T_base_cam is not None else np.eye(4)
        self.last_points_base = points @ X[:3, :3].T + X[:3, 3]

    def _start_map(self, keypoints: Keypoints, frame_index: int, T_world_cam: np.ndarray) -> None:
        self._map = LocalMap()
        self._add_keyframe(keypoints, np.full(len(keypoints.pixels), -1), frame_index, T_world_cam)

    def _add_keyframe(self, keypoints: Keypoints, map_row: np.ndarray, frame_index: int, T_world_cam: np.ndarray) -> None:
        """The frame's keypoints with depth that matched no map point (``map_row`` -1) join the map; the
        frame is kept for relocalization and handed on as ``last_keyframe``."""
        assert self._map is not None
        self._keyframe_count += 1
        self._counts["keyframes"] += 1
        new = np.flatnonzero((map_row < 0) & keypoints.has_depth)
        world = keypoints.points[new] @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        ids = np.arange(self._next_point_id, self._next_point_id + len(new))
        self._next_point_id += len(new)
        matched = np.flatnonzero(map_row >= 0)
        observed = np.concatenate((matched, new))
        observed_ids = np.concatenate((self._map.ids[map_row[matched]], ids))
        observed_world = np.vstack((self._map.points[map_row[matched]], world))
        self._map.add(world, keypoints.descriptors[new], ids, self._keyframe_count)
        self._map.keep_since(self._keyframe_count - self.config.local_keyframes + 1)
        depth = np.flatnonzero(keypoints.has_depth)
        depth_ids = np.full(len(keypoints.pixels), -1)
        depth_ids[observed] = observed_ids
        self._keyframes.append(_Keyframe(frame_index, self._segment, T_world_cam, keypoints.descriptors[depth],
                                         keypoints.points[depth] @ T_world_cam[:3, :3].T + T_world_cam[:3, 3],
                                         depth_ids[depth]))
        del self._keyframes[:-self.config.relocalization_keyframes]
        self._reference_inliers = None
        self.last_keyframe = self._keyframe_record(keypoints, observed, observed_ids, observed_world, frame_index,
                                                   T_world_cam)

    def _keyframe_record(self, keypoints: Keypoints, rows: np.ndarray, ids: np.ndarray, world: np.ndarray,
                         frame_index: int, T_world_cam: np.ndarray) -> VisualKeyframe:
        """The keyframe's observations in the odometry frame (the first frame's base), with their colours."""
        frame = self._frame
        assert frame is not None and frame.camera_info is not None and self._T_base_cam is not None
        X = self._T_base_cam
        pixels = keypoints.pixels[rows]
        image = frame.data.pixels  # type: ignore[union-attr]  # a camera frame's data is an Image
        h, w = image.shape[:2]
        u = np.clip(np.rint(pixels[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(pixels[:, 1]).astype(np.int64), 0, h - 1)
        sampled = image[v, u]
        if sampled.ndim == 1:
            colours = np.repeat(sampled[:, None], 3, axis=1)
        else:
            colours = sampled[:, ::-1] if frame.data.encoding is PixelFormat.BGR8 else sampled  # type: ignore[union-attr]
        baseline = None
        if frame.depth is None and frame.stereo_right_info is not None:
            baseline = frame.stereo_right_info.stereo_baseline_m
        return VisualKeyframe(
            frame_index=frame_index, T_odom_cam=X @ T_world_cam, T_base_cam=X.copy(), K=frame.camera_info.K.copy(),
            baseline_m=baseline, point_ids=ids.astype(np.int64), pixels=pixels, sigma_px=keypoints.sigma_px[rows],
            depth=keypoints.points[rows, 2], depth_sigma=np.sqrt(np.abs(keypoints.covariances[rows, 2, 2])),
            points_odom=world @ X[:3, :3].T + X[:3, 3], descriptors=keypoints.descriptors[rows], norm=keypoints.norm,
            colours=np.asarray(colours, np.uint8))

    def _keep_keyframe_if_due(self, keypoints: Keypoints, tracked: _Tracked, frame_index: int) -> bool:
        """A keyframe when the frame moved or turned far from the last one, or tracks too few points (True)."""
        assert self._map is not None
        self._map.last_seen[tracked.map_rows] = self._keyframe_count
        if self._reference_inliers is None:
            self._reference_inliers = len(tracked.map_rows)
        relative = invert_pose(self._keyframes[-1].T_world_cam) @ tracked.T_world_cam
        depth = keypoints.points[keypoints.has_depth, 2]
        scene_depth = float(np.median(depth)) if len(depth) else 1.0
        turned = np.degrees(np.linalg.norm(Rotation.from_matrix(relative[:3, :3]).as_rotvec()))
        due = (len(tracked.map_rows) < self.config.keyframe_tracked_ratio * self._reference_inliers
               or np.linalg.norm(relative[:3, 3]) > self.config.keyframe_parallax * scene_depth
               or turned > self.config.keyframe_angle_deg)
        if due:
            map_row = np.full(len(keypoints.pixels), -1)
            map_row[tracked.keypoint_rows] = tracked.map_rows
            self._add_keyframe(keypoints, map_row, frame_index, tracked.T_world_cam)
        return bool(due)

    def _track(self, keypoints: Keypoints, predicted: np.ndarray, K: np.ndarray) -> _Tracked | None:
        """The frame's pose against the local map, from the predicted pose, or None when it tracks too few points."""
        assert self._map is not None and self._map.descriptors is not None
        points, descriptors = self._map.points, self._map.descriptors
        landed = project(invert_pose(predicted), points, K)

        def distance(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
            return pair_distances(descriptors[rows], keypoints.descriptors[cols], keypoints.norm)

        for radius in self.config.search_radii_px:  # near the prediction first, then wider
            search = np.full(len(keypoints.pixels), radius)
            rows, cols = guided_pairs(landed, keypoints.pixels, search, distance, self.config.match_ratio)
            if len(rows) >= 2 * self.config.min_inliers:
                break
        else:
            self._counts["global_searches"] += 1
            rows, cols = best_matches(descriptor_distances(descriptors, keypoints.descriptors, keypoints.norm),
                                      self.config.match_ratio)
        tracked = self._solve(points, rows, cols, keypoints, K)
        if tracked is None:
            return None
        # The matches the refined pose finds, and the pose refined on them: twice, the second time nearer.
        for radius in (2.0 * self.config.refine_radius_px, self.config.refine_radius_px):
            rows, cols = guided_pairs(project(invert_pose(tracked.T_world_cam), points, K), keypoints.pixels,
                                      radius * keypoints.sigma_px, distance, self.config.match_ratio)
            if len(rows) < self.config.min_inliers:
                break
            tracked = self._refined(points, rows, cols, keypoints, K, tracked.T_world_cam) or tracked
        return tracked

    def _relocalize(self, keypoints: Keypoints, K: np.ndarray, keyframes: list[_Keyframe]) -> _Tracked | None:
        """The frame's pose against ``keyframes`` (newest first, each matched whole). The local map then
        starts again around the keyframe that took the frame, in its segment's frame: the keyframes of
        later segments, whose frame started at a predicted pose, are forgotten."""
        for keyframe in reversed(keyframes):
            rows, cols = best_matches(descriptor_distances(keyframe.descriptors, keypoints.descriptors, keypoints.norm),
                                      self.config.match_ratio)
            tracked = self._solve(keyframe.points_world, rows, cols, keypoints, K)
            if tracked is not None:
                self._map = LocalMap()
                known = keyframe.point_ids >= 0
                self._map.add(keyframe.points_world[known], keyframe.descriptors[known], keyframe.point_ids[known],
                              self._keyframe_count)
                self._reference_inliers = None
                self._segment = keyframe.segment
                self._keyframes = [k for k in self._keyframes if k.segment <= keyframe.segment]
                return tracked
        return None

    def _solve(self, points: np.ndarray, rows: np.ndarray, cols: np.ndarray, keypoints: Keypoints,
               K: np.ndarray) -> _Tracked | None:
        """PnP RANSAC on the matches (world points, pixels), then the refinement on its inliers."""
        if len(rows) < self.config.min_inliers:
            return None
        # RANSAC draws from OpenCV's global generator: seeded by the frame, a run resumed from a checkpoint
        # draws what the uninterrupted run drew.
        cv2.setRNGSeed(self._counts["frames"])
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            points[rows], keypoints.pixels[cols], K, None, reprojectionError=self.config.ransac_px, iterationsCount=200,
            confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not found or inliers is None or len(inliers) < self.config.min_inliers:
            return None
        T_cam_world = np.eye(4)
        T_cam_world[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cam_world[:3, 3] = tvec[:, 0]
        keep = inliers[:, 0]
        return self._refined(points, rows[keep], cols[keep], keypoints, K, invert_pose(T_cam_world))

    def _refined(self, points: np.ndarray, rows: np.ndarray, cols: np.ndarray, keypoints: Keypoints, K: np.ndarray,
                 T_world_cam: np.ndarray) -> _Tracked | None:
        """The pose refined on the matches' reprojection and depth errors; the matches within 3 sigmas are its inliers."""
        sigma = keypoints.sigma_px[cols]
        depth = keypoints.points[cols, 2]
        depth_sigma = 10 * np.sqrt(np.abs(keypoints.covariances[cols, 2, 2]))
        refined = refine_pose(T_world_cam, points[rows], keypoints.pixels[cols], sigma, depth, depth_sigma, K,
                              self.config.huber_sigmas)
        good = refined.pixel_error <= 3.0 * sigma
        if good.sum() < self.config.min_inliers:
            return None
        try:
            covariance = self.config.covariance_scale * np.linalg.inv(refined.information)
        except np.linalg.LinAlgError:
            return None
        return _Tracked(refined.T_world_cam, 0.5 * (covariance + covariance.T), rows[good], cols[good],
                        float(np.median(refined.pixel_error[good])))
