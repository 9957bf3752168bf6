"""Graph SLAM for 2D laser logs: a Pose2 graph over the scan-matching odometry whose nodes are
matched against submaps of the map built so far, grown and solved by iSAM2, polished by batch
Levenberg-Marquardt at the end (the route of Cartographer and Karto).

Every ``node_distance_m`` of travel (or ``node_angle_deg`` of turn) a scan becomes a node; between
nodes the odometry's steps are composed into one factor. Every ``submap_nodes`` nodes make a
submap: their scans in the frame of its first node (its anchor), with a likelihood field for the
correlative search and line normals for ICP. Each new node is matched against the last finished
submap (a local constraint) and against up to ``max_loop_submaps`` older ones near its estimate
(loop closures): an exact correlative search over a window that grows with the path travelled
since, checked by its score, refined by point-to-line ICP and kept only when ICP fits enough of
the scan without leaving the correlative pose. Match factors carry a robust kernel, so a wrong
one is down-weighted instead of bending the map. Frames between nodes ride on their node.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np

from backends.batch import BatchSolution, RecordedIsam2, grow, polish
from backends.config import GraphConfig, ScanGraphConfig
from backends.correlative import LikelihoodGrid
from pipeline.geometry import planar_between, planar_covariance, planar_from_pose, planar_pose, planar_transform
from pipeline.motion_models import compose_jacobians, compose_motion
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.odometry.laser import LineMap, match_to_lines
from pipeline.types import Estimate, EstimatorInput, PoseRecord

X = gtsam.symbol_shorthand.X
_PRIOR_SIGMA = 1e-6
_LOCKED_VARIANCE = 1e-8  # z, roll, pitch of a planar constraint written as 6x6
_MIN_NODE_POINTS = 20  # a scan with fewer returns rides on the last node instead of becoming one
_WIDEST_VARIANCE = 100.0  # (10 m)^2, or (10 rad)^2: no information, but a well-conditioned graph


@dataclass
class _Submap:
    """The scans of consecutive nodes in the frame of the first (its anchor)."""

    anchor: int
    nodes: list[int] = field(default_factory=list)
    clouds: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)  # the nodes' positions in the anchor's frame
    grid: LikelihoodGrid | None = None
    lines: LineMap | None = None
    travelled_m: float = 0.0  # the path length at its last node

    @property
    def centre(self) -> np.ndarray:
        return np.mean(self.positions, axis=0)


@dataclass(frozen=True)
class ScanMatch:
    """A constraint from matching node ``node``'s scan against the submap anchored at node ``anchor``:
    the node's pose in the anchor's frame, its 3x3 covariance and how it was found."""

    anchor: int
    node: int
    pose: np.ndarray
    covariance: np.ndarray
    score: float
    loop: bool


def _bounded(covariance: np.ndarray) -> np.ndarray:
    """A 3x3 covariance symmetric, with its variances at most _WIDEST_VARIANCE: a degenerate scan
    match (a bare corridor, a scan of a few returns) knows nothing along some direction, and a
    variance of 1e8 there leaves the graph too poorly conditioned for GTSAM to solve."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    return (vectors * np.clip(values, 1e-12, _WIDEST_VARIANCE)) @ vectors.T


def _thin(points: np.ndarray, voxel: float) -> np.ndarray:
    _, keep = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(keep)]


class LaserGraphBackend:
    """iSAM2 over the nodes of a 2D laser log with submap matching; the outputs of the other backends."""

    def __init__(self, config: GraphConfig) -> None:
        self.config: ScanGraphConfig = config.scan
        self.control_scale = 1.0 if config.control_covariance_scale is None else config.control_covariance_scale
        # ICP refines a correlative pose a cell or two off: a short reach and few iterations do.
        self._icp = LaserMatcherConfig(max_correspondence_m=0.3, huber_m=0.05, max_iterations=20)
        self.isam = RecordedIsam2()
        self.graph = gtsam.NonlinearFactorGraph()
        self.node_frames: list[int] = []  # the frame index of each node
        self.stamps: list[int] = []  # every frame's stamp
        self.riding: list[tuple[int, np.ndarray]] = []  # every frame: its node and its pose in the node's frame
        self.submaps: list[_Submap] = []
        self.matches: list[ScanMatch] = []
        self.rejected = {"score": 0, "refinement": 0}
        self.update_seconds: list[float] = []
        self.match_seconds = 0.0
        self._since = np.zeros(3)  # the current frame's pose in the last node's frame (odometry)
        self._since_covariance = np.zeros((3, 3))
        self._travelled = 0.0  # path length so far (odometry)
        self._since_travelled = 0.0

    def step(self, frame: EstimatorInput) -> None:
        """Ride the frame on the last node, or make it a node: its odometry factor, its place in the
        submaps, and its matches against them."""
        self.stamps.append(frame.stamp_ns)
        points = None if frame.points_base is None else frame.points_base[:, :2]
        if not self.node_frames:
            self._add_node(0, points, None)
            return
        delta = planar_from_pose(frame.control.T_delta)
        G, V = compose_jacobians(self._since, delta)
        self._since = compose_motion(self._since, delta)
        self._since_covariance = G @ self._since_covariance @ G.T + V @ planar_covariance(frame.control.covariance) @ V.T
        step_m = float(np.hypot(delta[0], delta[1]))
        self._travelled += step_m
        self._since_travelled += step_m
        cfg = self.config
        far = np.hypot(self._since[0], self._since[1]) >= cfg.node_distance_m or abs(self._since[2]) >= np.deg2rad(
            cfg.node_angle_deg)
        if not far or points is None or len(points) < _MIN_NODE_POINTS:
            self.riding.append((len(self.node_frames) - 1, self._since.copy()))
            return
        self._add_node(len(self.stamps) - 1, points, self._odometry_factor())

    def _odometry_factor(self) -> gtsam.BetweenFactorPose2:
        """The composed steps since the last node as one factor, with the per-metre floor added."""
        cfg = self.config
        floor = np.array([cfg.control_sigma[0], cfg.control_sigma[0], np.deg2rad(cfg.control_sigma[1])])
        covariance = self._since_covariance * self.control_scale + np.diag(floor**2) * max(self._since_travelled, 1e-3)
        n = len(self.node_frames)
        return gtsam.BetweenFactorPose2(X(n - 1), X(n), gtsam.Pose2(*self._since),
                                        gtsam.noiseModel.Gaussian.Covariance(_bounded(covariance)))

    def _add_node(self, frame_index: int, points: np.ndarray | None, odometry: gtsam.BetweenFactorPose2 | None) -> None:
        n = len(self.node_frames)
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if odometry is None:
            factors.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, _PRIOR_SIGMA)))
            guess = np.zeros(3)
        else:
            factors.add(odometry)
            guess = compose_motion(self._last_node_pose, self._since)
        values.insert(X(n), gtsam.Pose2(*guess))
        self.node_frames.append(frame_index)
        self.riding.append((n, np.zeros(3)))
        self._since, self._since_covariance, self._since_travelled = np.zeros(3), np.zeros((3, 3)), 0.0
        self._update(factors, values, n)
        if points is None or len(points) < _MIN_NODE_POINTS:
            return
        thinned = _thin(points, self.config.scan_voxel_m)
        started = time.perf_counter()
        found = [m for m in (self._match(submap, n, thinned) for submap in self._candidates(n)) if m is not None]
        self.match_seconds += time.perf_counter() - started
        if found:
            self.add_matches(found)
        self._insert(n, points)

    def _candidates(self, n: int) -> list[_Submap]:
        """The submaps node ``n`` is matched against: the last finished one, and the nearest older ones."""
        finished = [s for s in self.submaps if s.grid is not None]
        if not finished:
            return []
        chosen = [finished[-1]]
        older = finished[:-1]
        if older and self.config.max_loop_submaps:
            here = self._last_node_pose[:2]
            gaps = np.array([np.linalg.norm(planar_transform(self._node_pose(s.anchor), s.centre[None])[0] - here)
                             for s in older])
            for i in np.argsort(gaps)[:self.config.max_loop_submaps]:
                if gaps[i] <= self.config.search_radius_m:
                    chosen.append(older[i])
        return chosen

    def _match(self, submap: _Submap, n: int, points: np.ndarray) -> ScanMatch | None:
        """Node ``n``'s scan matched against ``submap``: correlative search, ICP refinement, checks."""
        cfg = self.config
        assert submap.grid is not None and submap.lines is not None
        loop = submap is not self._last_finished()
        guess = planar_between(self._node_pose(submap.anchor), self._last_node_pose)
        # What the odometry can have drifted since the submap. (Since the last loop closure would be
        # tighter and faster, but on the Intel log it missed the closures that hold the map together.)
        path = max(self._travelled - submap.travelled_m, 0.0)
        linear = min(cfg.linear_window_m + cfg.drift_fraction * path, cfg.max_linear_window_m)
        angular = np.deg2rad(min(cfg.angular_window_deg + cfg.heading_drift_deg_per_m * path, cfg.max_angular_window_deg))
        found = submap.grid.match(points, guess, linear, angular, cfg.min_loop_score if loop else cfg.min_score)
        if found is None:
            self.rejected["score"] += 1
            return None
        refined = match_to_lines(points, submap.lines, found.pose, self._icp)
        moved = planar_between(found.pose, refined.pose)
        limit = cfg.max_refinement_cells * cfg.resolution_m
        if (refined.inlier_share < cfg.min_inlier_share or np.hypot(moved[0], moved[1]) > limit
                or abs(moved[2]) > np.deg2rad(cfg.max_refinement_cells)):
            self.rejected["refinement"] += 1
            return None
        floor = np.array([cfg.constraint_sigma[0], cfg.constraint_sigma[0], np.deg2rad(cfg.constraint_sigma[1])])
        return ScanMatch(submap.anchor, n, refined.pose, refined.covariance + np.diag(floor**2), found.score, loop)

    def add_matches(self, found: list[ScanMatch]) -> None:
        """Add match factors between nodes already in the graph (public: tests inject false ones)."""
        factors = gtsam.NonlinearFactorGraph()
        for match in found:
            factors.add(self.match_factor(match))
        self.matches.extend(found)
        self._update(factors, gtsam.Values(), len(self.node_frames) - 1,
                     extra_iterations=2 if any(m.loop for m in found) else 0)

    def match_factor(self, match: ScanMatch) -> gtsam.BetweenFactorPose2:
        """The robust factor of a submap match."""
        cfg = self.config
        model: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Covariance(_bounded(match.covariance))
        if cfg.kernel != "none":
            kernel = (gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.kernel_width) if cfg.kernel == "cauchy"
                      else gtsam.noiseModel.mEstimator.Huber.Create(cfg.kernel_width))
            model = gtsam.noiseModel.Robust.Create(kernel, model)
        return gtsam.BetweenFactorPose2(X(match.anchor), X(match.node), gtsam.Pose2(*match.pose), model)

    def _insert(self, n: int, points: np.ndarray) -> None:
        """Put node ``n``'s scan into the open submap (finishing it when full), or open one."""
        if not self.submaps or self.submaps[-1].grid is not None:
            self.submaps.append(_Submap(n))
        submap = self.submaps[-1]
        in_anchor = planar_between(self._node_pose(submap.anchor), self._last_node_pose)
        submap.nodes.append(n)
        submap.clouds.append(planar_transform(in_anchor, points))
        submap.positions.append(in_anchor[:2])
        submap.travelled_m = self._travelled
        if len(submap.nodes) >= self.config.submap_nodes:
            cfg = self.config
            merged = np.vstack(submap.clouds)
            submap.grid = LikelihoodGrid(merged, cfg.resolution_m, cfg.likelihood_sigma_m, cfg.block_cells)
            submap.lines = LineMap(cfg.resolution_m)
            submap.lines.add(merged)
            submap.clouds = []  # the grid and the line map hold what matching needs

    def _last_finished(self) -> _Submap | None:
        return next((s for s in reversed(self.submaps) if s.grid is not None), None)

    def _node_pose(self, n: int) -> np.ndarray:
        if n == len(self.node_frames) - 1:
            return self._last_node_pose
        p = self.isam.calculateEstimatePose2(X(n))
        return np.array([p.x(), p.y(), p.theta()])

    def _update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, newest: int,
                extra_iterations: int = 0) -> None:
        started = time.perf_counter()
        grow(self.isam, self.graph, factors, values, extra_iterations)
        p = self.isam.calculateEstimatePose2(X(newest))
        self._last_node_pose = np.array([p.x(), p.y(), p.theta()])
        self.update_seconds.append(time.perf_counter() - started)
        self.__dict__.pop("_final", None)

    @cached_property
    def _final(self) -> BatchSolution:
        """The graph's batch solution (until the next frame)."""
        return polish(self.isam, self.graph, 100)

    @property
    def trajectory(self) -> list[PoseRecord]:
        """Every frame: its node's pose of the final estimate composed with the frame's odometry
        since the node, and the node's marginal covariance (rotated into the world frame)."""
        solution = self._final
        estimate, marginals = solution.estimate, solution.marginals
        nodes, covariances = [], []
        for n in range(len(self.node_frames)):
            p = estimate.atPose2(X(n))
            pose = np.array([p.x(), p.y(), p.theta()])
            R = np.eye(3)
            R[:2, :2] = [[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]]
            nodes.append(pose)
            covariances.append(R @ marginals.marginalCovariance(X(n)) @ R.T)
        return [PoseRecord(stamp, compose_motion(nodes[n], since), covariances[n])
                for stamp, (n, since) in zip(self.stamps, self.riding)]

    def closures(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """The matches as (old frame, new frame, T_old_new, 6x6 covariance), for pose_graph.g2o."""
        out = []
        for m in self.matches:
            covariance = np.diag([0.0, 0.0, _LOCKED_VARIANCE, _LOCKED_VARIANCE, _LOCKED_VARIANCE, 0.0])
            covariance[np.ix_([0, 1, 5], [0, 1, 5])] = m.covariance
            out.append((self.node_frames[m.anchor], self.node_frames[m.node], planar_pose(*m.pose), covariance))
        return out

    def result(self) -> Estimate:
        """The batch solution's path with the nodes' marginals, and every submap match."""
        return Estimate(self.trajectory, [], [], loop_closures=self.closures(), metrics=self.metrics())

    def metrics(self) -> dict:
        seconds = np.array(self.update_seconds)
        solution = self._final
        loops = [m for m in self.matches if m.loop]
        return {"mode": "graph", "frames": len(self.stamps), "nodes": len(self.node_frames),
                "submaps": len(self.submaps), "matches": len(self.matches) - len(loops), "loop_closures": len(loops),
                "matches_rejected": dict(self.rejected),
                "loop_closure_frames": [[self.node_frames[m.anchor], self.node_frames[m.node]] for m in loops],
                "factors": int(self.graph.size()), "incremental_cost": solution.incremental_cost,
                "final_cost": solution.final_cost, "batch_seconds": solution.seconds,
                "match_seconds": self.match_seconds,
                "isam2_ms_per_step_mean": float(1e3 * seconds.mean()) if seconds.size else None,
                "isam2_ms_per_step_max": float(1e3 * seconds.max()) if seconds.size else None}
