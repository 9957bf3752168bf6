"""Graph SLAM for camera logs: bundle adjustment of the keyframes and map points the visual odometry
tracked, with loop closures by place recognition, grown by iSAM2 and polished by batch
Levenberg-Marquardt at the end.

Every frame is a Pose3 of the base, tied to the previous one by the odometry's step. Each keyframe
adds its observations of map points: a keypoint with depth as a stereo factor (a stereo pair's
right image, or for RGB-D a virtual right image from the depth, as ORB-SLAM2 does), one without as
a projection factor, both with Huber's kernel and the camera's extrinsics. A point joins the graph
once enough keyframes saw it. A keyframe also asks the place index for the earlier keyframes most
alike; the best verified by PnP (OpenCV's RANSAC, then the refinement on pixels and depth) closes a
loop with a Cauchy-robust factor between the two frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from backends.batch import X, Pose3Graph, pose_noise
from backends.config import GraphConfig
from backends.place_recognition import PlaceIndex
from pipeline.geometry import invert_pose
from pipeline.odometry.covariance import base_covariance
from pipeline.types import Estimate, EstimatorInput, VisualKeyframe
from pipeline.vision.keypoints import best_matches, descriptor_distances
from pipeline.vision.motion import refine_pose

L = gtsam.symbol_shorthand.L


@dataclass
class _Point:
    """A map point: the factors waiting for it to be seen by enough keyframes, and whether it is in the graph."""

    position: np.ndarray
    colour: np.ndarray
    waiting: list = field(default_factory=list)
    keyframes: int = 0
    in_graph: bool = False


@dataclass
class _Place:
    """A keyframe as the loop search knows it: its pose index and the odometry's view of its points."""

    k: int
    T_odom_cam: np.ndarray
    points_odom: np.ndarray
    descriptors: np.ndarray
    norm: int


@dataclass
class VisualLoop:
    """A verified loop closure: frames ``old`` and ``new``, the base's motion between them and its covariance."""

    old: int
    new: int
    T_old_new: np.ndarray
    covariance: np.ndarray
    inliers: int


class VisualGraphBackend(Pose3Graph):
    """iSAM2 over a camera log's frames, keyframe observations and loop closures; batch LM at the end."""

    def __init__(self, config: GraphConfig) -> None:
        super().__init__()
        self.config = config.visual
        self.control_scale = 1.0 if config.control_covariance_scale is None else config.control_covariance_scale
        self.points: dict[int, _Point] = {}
        self.places: list[_Place] = []
        self.index = PlaceIndex()
        self.loops: list[VisualLoop] = []
        self.loop_seconds = 0.0
        self.candidates_tested = 0

    def step(self, frame: EstimatorInput) -> None:
        """The frame's pose and odometry factor; a keyframe's observations, and its search for a loop."""
        k = len(self.stamps)
        factors, values = self._next_pose(frame.control, self.control_scale)
        keyframe = frame.keyframe
        if keyframe is not None:
            self._observe(k, keyframe, factors, values)
        self._update(factors, values, k)
        if keyframe is not None and self.config.loop_closure:
            started = time.perf_counter()
            loop = self._search(k, keyframe)
            self.loop_seconds += time.perf_counter() - started
            if loop is not None:
                self._close(loop)

    def _observe(self, k: int, keyframe: VisualKeyframe, factors: gtsam.NonlinearFactorGraph,
                 values: gtsam.Values) -> None:
        """Stereo or projection factors of the keyframe's observations, for the points seen often enough."""
        cfg = self.config
        K = keyframe.K
        baseline = keyframe.baseline_m or cfg.virtual_baseline_m
        stereo = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], baseline)
        mono = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
        body_P_camera = gtsam.Pose3(keyframe.T_base_cam)
        huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_sigmas)
        fb = K[0, 0] * baseline
        for i, point_id in enumerate(keyframe.point_ids.tolist()):
            point = self.points.get(point_id)
            if point is None:
                point = self.points[point_id] = _Point(keyframe.points_odom[i], keyframe.colours[i])
            (u, v), sigma, z = keyframe.pixels[i], float(keyframe.sigma_px[i]), float(keyframe.depth[i])
            if np.isfinite(z) and z > 0:
                sigma_right = float(np.hypot(sigma, cfg.depth_sigma_scale * fb * keyframe.depth_sigma[i] / z**2))
                noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma, sigma_right, sigma]))
                factor = gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u, u - fb / z, v),
                                                     gtsam.noiseModel.Robust.Create(huber, noise), X(k), L(point_id),
                                                     stereo, False, False, body_P_camera)
            else:
                noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
                factor = gtsam.GenericProjectionFactorCal3_S2(np.array([u, v]), gtsam.noiseModel.Robust.Create(huber, noise),
                                                              X(k), L(point_id), mono, False, False, body_P_camera)
            point.waiting.append(factor)
            point.keyframes += 1
            if not point.in_graph and point.keyframes >= cfg.min_keyframes_per_point:
                point.in_graph = True
                values.insert(L(point_id), gtsam.Point3(point.position))
            if point.in_graph:
                for waiting in point.waiting:
                    factors.add(waiting)
                point.waiting.clear()

    def _search(self, k: int, keyframe: VisualKeyframe) -> VisualLoop | None:
        """The loop this keyframe closes with an earlier one, verified by PnP, or None."""
        cfg = self.config
        number = self.index.add(keyframe.descriptors, keyframe.norm)
        self.places.append(_Place(k, keyframe.T_odom_cam, keyframe.points_odom, keyframe.descriptors, keyframe.norm))
        best: VisualLoop | None = None
        for candidate, _ in self.index.most_alike(keyframe.descriptors, keyframe.norm,
                                                  number - cfg.loop_min_keyframes_apart + 1, cfg.loop_candidates):
            self.candidates_tested += 1
            loop = self._verified(self.places[candidate], k, keyframe)
            if loop is not None and (best is None or loop.inliers > best.inliers):
                best = loop
        return best

    def _verified(self, place: _Place, k: int, keyframe: VisualKeyframe) -> VisualLoop | None:
        """The new keyframe's camera against the old keyframe's points: PnP RANSAC, then the refinement."""
        cfg = self.config
        rows, cols = best_matches(descriptor_distances(place.descriptors, keyframe.descriptors, keyframe.norm), 0.8)
        if len(rows) < cfg.loop_min_inliers:
            return None
        cv2.setRNGSeed(k)  # RANSAC's draws by the frame, not by the run's history (a resumed run draws the same)
        found, rvec, tvec, inliers = cv2.solvePnPRansac(place.points_odom[rows], keyframe.pixels[cols], keyframe.K, None,
                                                        reprojectionError=3.0, iterationsCount=300, confidence=0.999,
                                                        flags=cv2.SOLVEPNP_EPNP)
        if not found or inliers is None or len(inliers) < cfg.loop_min_inliers:
            return None
        keep = inliers[:, 0]
        T_cam_odom = np.eye(4)
        T_cam_odom[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cam_odom[:3, 3] = tvec[:, 0]
        rows, cols = rows[keep], cols[keep]
        refined = refine_pose(invert_pose(T_cam_odom), place.points_odom[rows], keyframe.pixels[cols],
                              keyframe.sigma_px[cols], keyframe.depth[cols], keyframe.depth_sigma[cols], keyframe.K,
                              cfg.huber_sigmas)
        good = refined.pixel_error <= 3.0 * keyframe.sigma_px[cols]
        if good.sum() < cfg.loop_min_inliers:
            return None
        X_bc = keyframe.T_base_cam
        T_old_new = X_bc @ invert_pose(place.T_odom_cam) @ refined.T_world_cam @ invert_pose(X_bc)
        covariance = base_covariance(np.linalg.inv(refined.information), X_bc)
        return VisualLoop(place.k, k, T_old_new, covariance, int(good.sum()))

    def _close(self, loop: VisualLoop) -> None:
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(self.config.loop_kernel_width)
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.BetweenFactorPose3(X(loop.old), X(loop.new), gtsam.Pose3(loop.T_old_new),
                                             gtsam.noiseModel.Robust.Create(kernel, pose_noise(loop.covariance))))
        self.loops.append(loop)
        self._update(factors, gtsam.Values(), loop.new, extra_iterations=2)

    def result(self) -> Estimate:
        """Every frame's pose with its planar marginal, the map's points, and the loop closures."""
        estimate = self._final.estimate
        mapped = [(i, p) for i, p in self.points.items() if p.in_graph]
        points = np.array([np.asarray(estimate.atPoint3(L(i))) for i, _ in mapped]).reshape(-1, 3)
        colours = np.array([p.colour for _, p in mapped], np.uint8).reshape(-1, 3)
        closures = [(c.old, c.new, c.T_old_new, c.covariance) for c in self.loops]
        return Estimate(self.trajectory, loop_closures=closures, metrics=self.metrics(), sparse_points=points,
                        sparse_colours=colours)

    def metrics(self) -> dict:
        solution = self._final
        return {"mode": "visual bundle adjustment", "poses": len(self.stamps), "keyframes": len(self.places),
                "map_points": sum(p.in_graph for p in self.points.values()),
                "points_seen_once": sum(not p.in_graph for p in self.points.values()),
                "factors": int(self.graph.size()), "loop_closures": len(self.loops),
                "loop_closure_frames": [[c.old, c.new] for c in self.loops],
                "loop_candidates_tested": self.candidates_tested, "loop_search_seconds": self.loop_seconds,
                "incremental_cost": solution.incremental_cost, "final_cost": solution.final_cost,
                "batch_seconds": solution.seconds, **self.isam2_seconds()}
