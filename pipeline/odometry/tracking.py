"""The third step of each LiDAR registration: register the sweep to the local map, check it, and
recover it when it is lost.

KISS-ICP's registration and voxel map, with what its pipeline lacks: the degeneracy check (an
unconstrained direction keeps the prediction), the failure checks (a frame judged lost is
re-registered globally), the heading search (a prediction no sensor measured that leaves the
sweep overlapping the last one too little), and the continuous-time fit of a sweep bent by a
motion nothing measured.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.mapping import get_voxel_hash_map
from kiss_icp.registration import get_registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample

from pipeline.errors import BadDataError
from pipeline.geometry import invert_pose, transform_points
from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.continuous import SweepMotion, register_sweep
from pipeline.odometry.health import AXES, Degeneracy, FailureDetector, RobustnessReport
from pipeline.odometry.neighbours import NeighbourTree
from pipeline.odometry.recovery import global_registration, heading_search

log = logging.getLogger(__name__)
_DEGENERATE_ITERATIONS = 20
_SEARCH_SAMPLE = 500  # points the heading search scores each heading by
_DEGENERACY_SAMPLE = 500  # points the degeneracy check looks at (the share it measures needs no more)
_DEGENERACY_MEMORY = 5  # frames whose median least observed share also decides


class Track(StrEnum):
    """What became of a sweep's registration."""

    FIRST = "first"
    TRACKED = "tracked"
    RECOVERED = "recovered"  # judged lost, then registered globally (or fitted in continuous time)
    LOST = "lost"


@dataclass
class FittedSweep:
    """A sweep fitted in continuous time: its begin and end poses, its points deskewed by them to its
    last point, and those thinned for the map."""

    motion: SweepMotion
    points: np.ndarray
    frame_points: np.ndarray


def voxel_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first), so per-point data can follow the thinning.
    The voxel's three indices are raveled into one integer: np.unique over rows is ten times slower."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    _, first = np.unique(np.ravel_multi_index(keys.T, tuple(keys.max(axis=0) + 1)), return_index=True)
    return np.sort(first)


def voxelized(points: np.ndarray, voxel_size: float, index: int) -> tuple[np.ndarray, np.ndarray]:
    """The sweep thinned for the map (half a voxel) and for registering (1.5 voxels), as KISS-ICP does."""
    frame_points = voxel_down_sample(points, voxel_size * 0.5)
    source = voxel_down_sample(frame_points, voxel_size * 1.5)
    if len(source) < 10:
        raise BadDataError(f"frame {index}: only {len(source)} points left after range limits and voxelizing")
    return frame_points, source


class Tracker:
    """The local map and the registration to it, with the checks and the recovery around it."""

    def __init__(self, config: OdometryConfig, kiss: KISSConfig, voxel_size: float) -> None:
        self.config = config
        self.voxel_size = voxel_size
        self._kiss = kiss.model_copy(deep=True)
        self._deviations: list[np.ndarray] = []  # every model deviation the threshold learnt, for a checkpoint
        self._build_kiss_parts()
        robust = config.robustness
        self.detector = FailureDetector(robust, voxel_size, config.max_range_m) if robust.detect_failures else None
        self.robustness = RobustnessReport()
        self.fitted: FittedSweep | None = None  # the last sweep, when fitted in continuous time
        self._weakest: deque[float] = deque(maxlen=_DEGENERACY_MEMORY)  # the least observed share of recent frames
        self._index = 0  # the frame being registered, for messages

    def _build_kiss_parts(self) -> None:
        """KISS-ICP's registrations, adaptive threshold and local map (C++ objects, rebuilt after a checkpoint)."""
        self.registration = get_registration(self._kiss)
        # Along an unconstrained direction ICP slides slowly to wherever the sampling pulls it, using all
        # its iterations (six times KISS-ICP's time in a bare hallway); the slide is discarded anyway.
        degenerate = self._kiss.model_copy(deep=True)
        degenerate.registration.max_num_iterations = min(self.config.max_iterations, _DEGENERATE_ITERATIONS)
        self._degenerate_registration = get_registration(degenerate)
        self.threshold = get_threshold_estimator(self._kiss)
        self.map = get_voxel_hash_map(self._kiss)

    def __getstate__(self) -> dict:
        """Picklable state: the local map as its points, the threshold as the deviations it learnt."""
        state = {k: v for k, v in self.__dict__.items()
                 if k not in ("registration", "_degenerate_registration", "threshold", "map")}
        state["map_points"] = self.map.point_cloud()
        return state

    def __setstate__(self, state: dict) -> None:
        """Rebuild KISS-ICP's parts: the map from its points (each voxel's points in their order, so
        the same map), the threshold by replaying its deviations (the same running mean)."""
        map_points = state.pop("map_points")
        self.__dict__.update(state)
        self._build_kiss_parts()
        if len(map_points):
            self.map.add_points(map_points)
        for deviation in self._deviations:
            self.threshold.update_model_deviation(deviation)

    def degeneracy(self, source: np.ndarray, dense: NeighbourTree) -> Degeneracy:
        """Which directions the sweep's surfaces leave unconstrained (in this frame, or in the median of
        the last few: a hallway stays degenerate, while a few stray normals lift single frames over)."""
        threshold = self.config.robustness.degeneracy_threshold
        degeneracy = Degeneracy.of(source[:: max(1, len(source) // _DEGENERACY_SAMPLE)], dense, 2 * self.voxel_size,
                                   threshold)
        self._weakest.append(degeneracy.weakest)
        if np.median(self._weakest) < threshold:
            degeneracy.unconstrained[0] = True
        return degeneracy

    def searched_prediction(self, source: np.ndarray, initial: np.ndarray, last_pose: np.ndarray,
                            index: int) -> np.ndarray | None:
        """The heading search's pose about the last one when the prediction ``initial`` leaves the
        sweep overlapping the previous one less than a healthy frame must and the search finds more
        (else None). ICP then starts within reach, and the adaptive threshold learns the search's
        residual error instead of a missed swing (which raised it to 19 m on the walk, and every ICP
        after with it)."""
        if self.detector is None or not self.config.robustness.heading_search:
            return None
        sample = source[:: max(1, len(source) // _SEARCH_SAMPLE)]
        predicted = float(self.detector.overlaps(transform_points(initial, sample)).mean())
        if predicted >= self.config.robustness.min_fitness:
            return None
        searched, share = heading_search(sample, self.detector.overlaps, last_pose)
        if share <= predicted:
            return None
        self.robustness.searched.append(index)
        return searched

    def register(self, source: np.ndarray, frame_points: np.ndarray, initial: np.ndarray, degeneracy: Degeneracy,
                 measured: bool, bent: tuple[np.ndarray, np.ndarray] | None, index: int) -> tuple[np.ndarray, Track]:
        """The registered pose and what became of the frame; the checks and the recovery are recorded
        in ``self.robustness``.

        A ``bent`` sweep (its points and times: nothing measured its motion) is fitted in continuous
        time once its rigid registration is accepted. A bent sweep judged lost is fitted from the best
        pose found and accepted as recovered if it then overlaps the previous sweep enough: the check
        itself sees the sweep as measured, which overlaps little even at its true pose."""
        self.fitted, self._index = None, index
        sigma = self.threshold.get_threshold()
        registration = self._degenerate_registration if degeneracy.any else self.registration
        pose = registration.align_points_to_map(source, self.map, initial, 3 * sigma, sigma)
        if degeneracy.any:
            pose = degeneracy.keep_prediction(initial, pose)
            self.robustness.degenerate.append(index)
            self.robustness.degenerate_axes.update(degeneracy.axes())
        if self.detector is None:
            return self._accepted(pose, initial, 1.0, bent, sigma), Track.TRACKED
        check = self.detector.check(source, pose, initial, sigma, measured)
        log.debug("frame %d: overlap %.3f (%d points), correction %.3f m at threshold %.3f m, disagreement %s deg, "
                  "weakest direction %.4f (%s)", index, check.fitness, check.inliers, check.correction_m, sigma,
                  check.disagreement_deg, degeneracy.weakest, AXES[int(np.argmax(np.abs(degeneracy.eigenvectors[:, 0])))])
        if not check.lost:
            return self._accepted(pose, initial, check.fitness, bent, sigma), Track.TRACKED
        self.robustness.reasons.update(check.reasons)
        return self._lost(source, frame_points, pose, initial, check.fitness, check.reasons, bent, sigma, index)

    def _accepted(self, pose: np.ndarray, initial: np.ndarray, fitness: float, bent: tuple[np.ndarray, np.ndarray] | None,
                  sigma: float) -> np.ndarray:
        """A healthy registration: the threshold learns its correction; a bent sweep is fitted from it."""
        self.robustness.fitness.append(fitness)
        deviation = invert_pose(initial) @ pose
        self.threshold.update_model_deviation(deviation)
        self._deviations.append(deviation)
        return pose if bent is None else self.fit_sweep(*bent, pose, sigma)[0]

    def _lost(self, source: np.ndarray, frame_points: np.ndarray, pose: np.ndarray, initial: np.ndarray, fitness: float,
              reasons: list[str], bent: tuple[np.ndarray, np.ndarray] | None, sigma: float,
              index: int) -> tuple[np.ndarray, Track]:
        """A frame judged lost: recovered globally, or fitted in continuous time, or kept as the best
        of registration, prediction and recovery (and counted lost)."""
        assert self.detector is not None
        candidates = [(fitness, pose), (self.detector.fitness(transform_points(initial, source))[0], initial)]
        if self.config.robustness.recover:
            recovered = self.recover(source, frame_points, sigma)
            recovered_fitness = self.detector.fitness(transform_points(recovered, source))[0]
            if recovered_fitness >= self.config.robustness.min_fitness and recovered_fitness > fitness:
                self.robustness.recovered.append(index)
                self.robustness.fitness.append(recovered_fitness)
                return (recovered if bent is None else self.fit_sweep(*bent, recovered, sigma)[0]), Track.RECOVERED
            candidates.append((recovered_fitness, recovered))
        best_fitness, best = max(candidates, key=lambda c: c[0])
        if bent is not None:
            fitted, fitted_source = self.fit_sweep(*bent, best, sigma)
            fitted_fitness = self.detector.fitness(transform_points(fitted, fitted_source))[0]
            if fitted_fitness >= self.config.robustness.min_fitness:
                self.robustness.recovered.append(index)
                self.robustness.fitness.append(fitted_fitness)
                return fitted, Track.RECOVERED
            self.fitted = None  # the sweep stays as measured
        (log.warning if not self.robustness.lost else log.debug)(
            "frame %d: lost (%s; overlap %.2f); kept the best of registration, prediction and recovery (overlap %.2f)%s",
            index, ", ".join(reasons), fitness, best_fitness,
            "" if self.robustness.lost else "; further lost frames are counted in the run's metrics")
        self.robustness.lost.append(index)
        self.robustness.fitness.append(best_fitness)
        return best, Track.LOST

    def recover(self, source: np.ndarray, frame_points: np.ndarray, sigma: float) -> np.ndarray:
        """A new pose for a lost frame: FPFH + RANSAC against the previous sweep, refined by ICP on the map."""
        assert self.detector is not None
        voxel = self.config.robustness.recovery_voxel_m or self.voxel_size
        match = global_registration(frame_points, self.detector.previous_points_map(), voxel)
        coarse = max(3 * sigma, 2 * self.voxel_size)
        pose = self.registration.align_points_to_map(source, self.map, match.T, coarse, coarse / 3)
        return self.registration.align_points_to_map(source, self.map, pose, 3 * sigma, sigma)

    def fit_sweep(self, points: np.ndarray, times: np.ndarray, pose: np.ndarray, sigma: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """A sweep registered as one rigid cloud at ``pose``, its begin and end poses then fitted
        together to the map (kept in ``self.fitted`` with the sweep deskewed by them to its last
        point): the end pose, and the deskewed sweep thinned for registering."""
        ranges = np.linalg.norm(points, axis=1)
        keep = (ranges > self.config.min_range_m) & (ranges < self.config.max_range_m)
        points, fractions = points[keep], times[keep] / max(float(times.max()), 1e-9)  # 1 at the step's end time
        sample = voxel_sample(points, 1.5 * self.voxel_size)
        motion = register_sweep(points[sample], fractions[sample], SweepMotion(pose, pose), self.map.point_cloud(),
                                3 * sigma, sigma)
        deskewed = motion.deskewed(points, fractions)
        frame_points, source = voxelized(deskewed, self.voxel_size, self._index)
        self.fitted = FittedSweep(motion, deskewed, frame_points)
        return motion.end, source

    def remember(self, frame_points: np.ndarray, dense: NeighbourTree, pose: np.ndarray) -> None:
        """A frame not lost joins the map and becomes the next frame's overlap reference."""
        self.map.update(frame_points, pose)
        if self.detector is not None:
            self.detector.remember(dense, pose)
