"""3D LiDAR odometry on KISS-ICP's registration core, frame by frame from SensorFrames.

The façade follows the KISS-ICP paper's steps (predict, deskew, voxelize, register to the local
map, update the threshold and the map) with KISS-ICP's own components, and adds what its pipeline
lacks: a prediction from wheel odometry or the gyroscope when the log has them, per-point time that is checked
before it is trusted, poses at a chosen reference time in the base frame, and a covariance for
each step. KISS-ICP deskews each sweep to its last point, so its poses are those of the last point.
"""

from __future__ import annotations

import bisect
import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from kiss_icp.config import KISSConfig
from kiss_icp.mapping import get_voxel_hash_map
from kiss_icp.preprocess import get_preprocessor
from kiss_icp.registration import get_registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample

from pipeline.errors import BadDataError
from pipeline.geometry import adjoint, interpolate_pose, invert_pose, local_surfaces, scale_motion
from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.continuous import SweepMotion, register_sweep
from pipeline.odometry.health import AXES, Degeneracy, FailureDetector, RobustnessReport
from pipeline.odometry.recovery import global_registration, heading_search
from pipeline.types import ImuSample, OdometryStep, PointCloud, SensorFrame, WheelOdometry

log = logging.getLogger(__name__)

_NO_TIMES, _BAD_TIMES = "no per-point time", "per-point time of implausible span"


@dataclass
class TimeReport:
    """How each frame's per-point time was used (counts of frames)."""

    deskewed: int = 0
    imu_deskewed: int = 0  # of those, rotated point by point by the integrated gyroscope
    continuous: int = 0  # of those, by the begin and end poses the continuous-time registration fitted
    skipped: dict[str, int] = field(default_factory=dict)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


@dataclass
class _FittedSweep:
    """A sweep fitted in continuous time: its begin and end poses, its points deskewed by them to its
    last point, and those thinned for the map."""

    motion: SweepMotion
    points: np.ndarray
    frame_points: np.ndarray


class _OdometryHistory:
    """Recent wheel-odometry poses, interpolated at any time in between."""

    def __init__(self, keep: int = 400) -> None:
        self.stamps: deque[int] = deque(maxlen=keep)
        self.poses: deque[np.ndarray] = deque(maxlen=keep)
        self.twist: tuple[np.ndarray, np.ndarray] | None = None  # the latest (linear, angular) velocity

    def add(self, samples: list[WheelOdometry]) -> None:
        for s in samples:
            if not self.stamps or s.stamp_ns > self.stamps[-1]:
                self.stamps.append(s.stamp_ns)
                self.poses.append(s.T_odom_base)
                self.twist = (s.twist_linear, s.twist_angular)

    def at(self, stamp_ns: int, tolerance_ns: int = 250_000_000) -> np.ndarray | None:
        stamps = list(self.stamps)
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.poses[i]
        if 0 < i < len(stamps):
            return interpolate_pose(self.poses[i - 1], self.poses[i], (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1]))
        if stamps and i == len(stamps) and stamp_ns - stamps[-1] <= tolerance_ns and self.twist is not None:
            # Just past the last sample: carry on at its measured velocity.
            return self.poses[-1] @ twist_motion(*self.twist, (stamp_ns - stamps[-1]) / 1e9)
        return None

    def delta(self, start_ns: int, end_ns: int) -> np.ndarray | None:
        a, b = self.at(start_ns), self.at(end_ns)
        return None if a is None or b is None else invert_pose(a) @ b


class _GyroHistory:
    """Recent gyroscope rates, integrated into the rotation between two times."""

    def __init__(self, keep: int = 2000) -> None:
        self.stamps: deque[int] = deque(maxlen=keep)
        self.rates: deque[np.ndarray] = deque(maxlen=keep)
        self.T_base_imu = np.eye(4)
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None  # stamps and rates as arrays, until the next add

    def add(self, samples: list[ImuSample], T_base_imu: np.ndarray | None) -> None:
        if T_base_imu is not None:
            self.T_base_imu = T_base_imu
        for s in samples:
            if not self.stamps or s.stamp_ns > self.stamps[-1]:
                self.stamps.append(s.stamp_ns)
                self.rates.append(s.angular_velocity)
                self._arrays = None

    def rotation(self, start_ns: int, end_ns: int, stale_ns: int = 250_000_000) -> np.ndarray | None:
        """The base's rotation from ``start_ns`` to ``end_ns`` (rates held between samples and
        after the last one), or None without samples near the interval."""
        rotations = self.rotations(start_ns, np.array([end_ns]), stale_ns)
        return None if rotations is None else rotations[0]

    def rotations(self, start_ns: int, times_ns: np.ndarray, stale_ns: int = 250_000_000) -> np.ndarray | None:
        """The base's rotations (N, 3, 3) from ``start_ns`` to each of the sorted ``times_ns``, or None
        without samples near the interval: each rate is held until the next sample."""
        end_ns = int(times_ns[-1])
        if not self.stamps or self.stamps[-1] < start_ns - stale_ns or end_ns <= start_ns:
            return None
        if self._arrays is None:  # a frame asks several times (prediction, deskew, stamp), between two adds
            self._arrays = (np.array(self.stamps), np.array(self.rates))
        stamps, all_rates = self._arrays
        inside = stamps[(stamps > start_ns) & (stamps < end_ns)]
        edges = np.concatenate(([start_ns], inside))
        held = np.maximum(np.searchsorted(stamps, edges, side="right") - 1, 0)  # the rate in force from each edge
        rates = all_rates[held]
        at_edges = [Rotation.identity()]
        for rate, a, b in zip(rates[:-1], edges[:-1], edges[1:]):
            at_edges.append(at_edges[-1] * Rotation.from_rotvec(rate * (b - a) / 1e9))
        segment = np.clip(np.searchsorted(edges, times_ns, side="right") - 1, 0, len(edges) - 1)
        since_edge = (np.asarray(times_ns) - edges[segment]) / 1e9
        cumulative = Rotation.concatenate(at_edges)[segment] * Rotation.from_rotvec(rates[segment] * since_edge[:, None])
        R_bi = self.T_base_imu[:3, :3]
        return R_bi @ cumulative.as_matrix() @ R_bi.T


def _deskew_by_rotations(points: np.ndarray, times: np.ndarray, rotations_base: np.ndarray, translation: np.ndarray,
                         R_base_sensor: np.ndarray) -> np.ndarray:
    """Points moved to the sweep's last instant, as KISS-ICP deskews, but with the rotation measured
    by the gyroscope at each point's time (``rotations_base``: the base's rotation from the sweep's
    start to each of evenly spaced bin edges, the last at the end) instead of a constant rate; the
    translation over the sweep is spread evenly."""
    R_sensor = R_base_sensor.T @ rotations_base @ R_base_sensor
    relative = np.einsum("ji,njk->nik", R_sensor[-1], R_sensor)  # pose at each bin within the end pose
    span = max(float(times.max()), 1e-9)
    fraction = np.clip(times / span, 0.0, 1.0)
    bins = np.rint(fraction * (len(rotations_base) - 1)).astype(np.int64)
    return np.einsum("nij,nj->ni", relative[bins], points) + (fraction - 1.0)[:, None] * translation


def twist_motion(linear: np.ndarray, angular: np.ndarray, dt: float) -> np.ndarray:
    """The motion over ``dt`` seconds at a constant body twist (first order in dt)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(angular * dt).as_matrix()
    T[:3, 3] = linear * dt
    return T


_SENSOR_GUESSES = ("wheel_odometry", "imu", "wheel_odometry+imu")  # predictions measured by a sensor
_GYRO_GUESSES = ("imu", "wheel_odometry+imu")  # predictions whose rotation the gyroscope measured
_DEGENERATE_ITERATIONS = 20
_EMPTY_TIMES = np.zeros(0)
_DESKEW_BINS = 256  # times within a sweep the gyroscope's rotation is taken at (200 deg/s, 0.1 s: 0.08 deg apart)
_INFORMATION_SAMPLE = 1000  # points whose neighbourhoods give the covariance's surface normals
_INFORMATION_QUERIES = 500  # of those, points the covariance sums over (scaled to all of them)
_SEARCH_SAMPLE = 500  # points the heading search scores each heading by
_DEGENERACY_SAMPLE = 500  # points the degeneracy check looks at (the share it measures needs no more)
_DEGENERACY_MEMORY = 5  # frames whose median least observed share also decides


def point_to_plane_information(points: np.ndarray) -> np.ndarray:
    """The 6x6 information (per unit residual variance) of aligning ``points`` to surfaces, with
    normals from each point's neighbours: rank-deficient along directions no surface constrains.
    Summed over an evenly strided subsample and scaled to the full count, to stay cheap: the normals
    come from the neighbours among up to 2,000 points, the sum from about 500 of them (summing over all
    of them cost twice as much and moved the simulated park's NEES by nothing measurable)."""
    sample = points[:: max(1, len(points) // _INFORMATION_SAMPLE)]
    queries = sample[:: max(1, len(sample) // _INFORMATION_QUERIES)]
    _, neighbours = cKDTree(sample, balanced_tree=False).query(queries, k=min(8, len(sample)))
    normals = local_surfaces(sample[neighbours])[1]
    J = np.hstack((normals, np.cross(queries, normals)))  # d(n . (R p + t)) / d(t, rotation)
    return len(points) / len(queries) * (J.T @ J)


class KissOdometry:
    """Odometry of one LiDAR: ``step(frame)`` registers the sweep and returns an OdometryStep."""

    def __init__(self, config: OdometryConfig) -> None:
        self.config = config
        kiss = KISSConfig()
        kiss.data.min_range, kiss.data.max_range, kiss.data.deskew = config.min_range_m, config.max_range_m, True
        kiss.mapping.voxel_size = config.voxel_size_m or config.max_range_m / 100.0
        kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
        kiss.registration.max_num_iterations = config.max_iterations
        kiss.registration.convergence_criterion = config.convergence
        self.voxel_size = kiss.mapping.voxel_size
        self._preprocessor = get_preprocessor(kiss)
        kiss.data.deskew = False  # KISS-ICP divides by the time span: constant times need the plain one
        self._range_filter = get_preprocessor(kiss)
        self._registration = get_registration(kiss)
        # Along an unconstrained direction ICP slides slowly to wherever the sampling pulls it, using all
        # its iterations (six times KISS-ICP's time in a bare hallway); the slide is discarded anyway.
        kiss.registration.max_num_iterations = min(config.max_iterations, _DEGENERATE_ITERATIONS)
        self._degenerate_registration = get_registration(kiss)
        self._threshold = get_threshold_estimator(kiss)
        self._map = get_voxel_hash_map(kiss)
        # 1.2 voxel sizes: the information counts every point as independent, which they are not;
        # on the simulated park (64 x 1024, 20 s) this makes the yaw standard deviation match the
        # steps' real errors (0.3 voxel sizes understated them 4.5 times).
        self._sigma = config.residual_sigma_m or 1.2 * self.voxel_size
        # A sweep the gyroscope deskewed and predicted registers far better (the park: yaw error per step
        # 0.6 against 2.3 mrad): 0.36 voxel sizes puts the EKF's NEES in its 95% band for 94% of frames.
        self._gyro_sigma = config.residual_sigma_m or 0.36 * self.voxel_size
        self._odometry = _OdometryHistory()
        self._gyro = _GyroHistory()
        self._last_pose = np.eye(4)  # of the sensor at its last sweep end, in the first sweep's frame
        self._last_delta = np.eye(4)
        self._last_end_ns: int | None = None
        self._last_period_ns: int | None = None
        self._last_reported = np.eye(4)
        self._velocity: tuple[np.ndarray, int] | None = None  # latest sensor motion and its duration (ns)
        self._T_base_sensor: np.ndarray | None = None
        self._index = 0
        self._fitted: _FittedSweep | None = None  # the last sweep, when fitted in continuous time
        self.last_points_base: np.ndarray | None = None  # the last frame, deskewed, in its base frame (for the maps)
        self.sensor_origin_base = np.zeros(3)
        self.times = TimeReport()
        self.robustness = RobustnessReport()
        self._weakest: deque[float] = deque(maxlen=_DEGENERACY_MEMORY)  # the least observed share of recent frames
        robust = config.robustness
        self._detector = FailureDetector(robust, self.voxel_size, config.max_range_m) if robust.detect_failures else None

    def metrics(self) -> dict:
        """How the sweeps were deskewed, and which frames were judged lost, recovered or degenerate."""
        return {"deskewed_frames": self.times.deskewed, "imu_deskewed_frames": self.times.imu_deskewed,
                "continuous_time_frames": self.times.continuous, "deskew_skipped": self.times.skipped,
                "robustness": self.robustness.metrics()}

    def deskewed_points_base(self) -> np.ndarray:
        """The last frame's points at full resolution, deskewed and range-limited, in its reported base frame."""
        return _transform(self._T_base_scan, self._deskewed)

    # -- the parts of a step ---------------------------------------------------------------------
    def _sweep_times(self, cloud: PointCloud) -> tuple[np.ndarray | None, int, int]:
        """Usable per-point times (or None, with the reason counted), the sweep's start and end ns."""
        if cloud.times is None:
            self.times.skip(_NO_TIMES)
            return None, cloud.stamp_ns, cloud.stamp_ns
        span_s = float(cloud.times.max())
        start = cloud.start_ns if cloud.start_ns is not None else cloud.stamp_ns
        period = self._last_period_ns
        if period is not None and not 0.1 * period / 1e9 <= span_s <= 1.5 * period / 1e9:
            if self.times.skipped.get(_BAD_TIMES, 0) == 0:
                log.warning("frame %d: per-point time spans %.4f s but frames come every %.4f s; mis-scaled times "
                            "are not used for deskewing", self._index, span_s, period / 1e9)
            self.times.skip(_BAD_TIMES)
            return None, cloud.stamp_ns, cloud.stamp_ns
        return cloud.times, start, start + int(round(span_s * 1e9))

    def _predict(self, start_ns: int, end_ns: int, T_base_sensor: np.ndarray) -> tuple[np.ndarray, str]:
        """Predicted sensor motion from the last sweep end to this one, and where it came from: the
        translation from wheel odometry (else constant velocity), the rotation from the gyroscope
        (else wheel odometry, else constant velocity). A gyroscope's rotation over 0.1 s errs by a
        fraction of a milliradian, wheel odometry's by several (the city log: 0.4 against 3.3 mrad
        per registered step)."""
        since = self._last_end_ns if self._last_end_ns is not None else start_ns
        choice = self.config.initial_guess
        delta_base = self._odometry.delta(since, end_ns) if choice in ("auto", "wheel_odometry") and self._odometry.stamps \
            else None
        R_base = self._gyro.rotation(since, end_ns) if choice in ("auto", "imu") else None
        if delta_base is None and R_base is None:
            if choice == "wheel_odometry" and self._index > 0:
                log.debug("frame %d: no wheel odometry around the sweep; predicting with constant velocity", self._index)
            if self._last_end_ns is None or self._last_period_ns is None:
                return np.eye(4), "none"
            return scale_motion(self._last_delta, (end_ns - self._last_end_ns) / self._last_period_ns), "constant_velocity"
        if delta_base is not None:
            guess = delta_base.copy()
        else:  # the gyroscope's rotation with constant velocity's translation (none at the start)
            guess = np.eye(4)
            if self._last_end_ns is not None and self._last_period_ns:
                guess = T_base_sensor @ scale_motion(self._last_delta, (end_ns - self._last_end_ns) /
                                                     self._last_period_ns) @ invert_pose(T_base_sensor)
        if R_base is not None:
            guess[:3, :3] = R_base
        source = "wheel_odometry+imu" if delta_base is not None and R_base is not None else \
            "wheel_odometry" if delta_base is not None else "imu"
        return invert_pose(T_base_sensor) @ guess @ T_base_sensor, source

    def _undistort(self, cloud: PointCloud, times: np.ndarray, start_ns: int, end_ns: int, predicted: np.ndarray,
                   guess: str, T_bs: np.ndarray) -> np.ndarray:
        """The sweep deskewed to its last point and range-limited: rotated point by point by the
        gyroscope when it predicted the motion, else by KISS-ICP at the predicted constant velocity."""
        since = self._last_end_ns if self._last_end_ns is not None else start_ns
        interval = max(end_ns - since, 1)
        # The motion over the sweep itself, for KISS-ICP's deskew over normalized time [0, 1].
        sweep_motion = scale_motion(predicted, (end_ns - start_ns) / interval) if self._index else predicted
        if guess in _GYRO_GUESSES:
            rotations = self._gyro.rotations(start_ns, np.linspace(start_ns, end_ns, _DESKEW_BINS).astype(np.int64))
            if rotations is not None:
                self.times.imu_deskewed += 1
                deskewed = _deskew_by_rotations(cloud.points_xyz, times, rotations, sweep_motion[:3, 3], T_bs[:3, :3])
                return self._range_filtered(deskewed)
        return self._preprocessor.preprocess(cloud.points_xyz, times, sweep_motion)

    def _range_filtered(self, points: np.ndarray) -> np.ndarray:
        """``points`` within the range limits. No times are passed: the filter does not deskew, and
        pybind copies a time array element by element (2.4 ms of 3 per 64 x 1024 sweep)."""
        return self._range_filter.preprocess(points, _EMPTY_TIMES, np.eye(4))

    def step(self, frame: SensorFrame) -> OdometryStep:
        cloud = frame.data
        if not isinstance(cloud, PointCloud):
            raise BadDataError(f"frame {frame.index}: KISS-ICP odometry needs point clouds, got {type(cloud).__name__}")
        T_bs = frame.T_base_sensor if frame.T_base_sensor is not None else np.eye(4)
        if self._T_base_sensor is None:
            self._T_base_sensor = T_bs
        self._odometry.add(frame.wheel_odometry)
        self._gyro.add(frame.imu, frame.T_base_imu)
        times, start_ns, end_ns = self._sweep_times(cloud)
        predicted, guess = self._predict(start_ns, end_ns, T_bs)
        if self._index == 0 and guess not in _SENSOR_GUESSES:
            predicted = np.eye(4)
        deskew = self.config.deskew and times is not None and (guess != "none")
        points = self._undistort(cloud, times, start_ns, end_ns, predicted, guess, T_bs) if deskew else \
            self._range_filtered(cloud.points_xyz)
        frame_points, source = self._voxelized(points, frame.index)
        initial = self._last_pose @ predicted
        searched = None
        if self._index > 0 and self._detector is not None and self.config.robustness.heading_search and \
                guess not in _SENSOR_GUESSES:
            searched = self._searched_prediction(source, initial)
        if searched is not None:
            initial = searched
            if deskew:  # deskewed by the motion the search has just overruled: take the sweep as measured
                deskew = False
                points = self._range_filtered(cloud.points_xyz)
                frame_points, source = self._voxelized(points, frame.index)
        self.times.deskewed += int(deskew)
        sigma = self._gyro_sigma if deskew and guess in _GYRO_GUESSES else self._sigma
        information = point_to_plane_information(source) / sigma**2
        # For the degeneracy check, then as the next frame's overlap reference. Without median splits
        # the tree builds in 1.6 ms instead of 2.6 (10k points) and answers as fast.
        dense = cKDTree(frame_points, balanced_tree=False)
        threshold = self.config.robustness.degeneracy_threshold
        degeneracy = Degeneracy.of(source[:: max(1, len(source) // _DEGENERACY_SAMPLE)], dense, 2 * self.voxel_size,
                                   threshold)
        # A hallway stays degenerate: a few stray normals lift single frames over the threshold, not the median.
        self._weakest.append(degeneracy.weakest)
        if np.median(self._weakest) < threshold:
            degeneracy.unconstrained[0] = True
        bent = searched is not None and times is not None and self.config.deskew and self.config.robustness.continuous_time
        pose, state, self._fitted = initial, "first", None
        if self._index > 0:
            pose, state = self._register(source, frame_points, initial, degeneracy, guess in _SENSOR_GUESSES,
                                         (cloud.points_xyz, times) if bent else None)
        if self._fitted is not None:  # deskewed by its fitted begin and end poses: the map takes it so
            points, frame_points = self._fitted.points, self._fitted.frame_points
            dense = cKDTree(frame_points, balanced_tree=False)
            deskew = True
            self.times.deskewed += 1
            self.times.continuous += 1
        if state != "lost":  # a lost frame's points would corrupt the map and the next overlap check
            self._map.update(frame_points, pose)
            if self._detector is not None:
                self._detector.remember(dense, pose)
        self._frame_points, self._deskewed, self._pose_end = frame_points, points, pose
        if self._last_end_ns is not None:
            self._last_period_ns = end_ns - self._last_end_ns
            self._velocity = (invert_pose(self._last_pose) @ pose, self._last_period_ns)
        elif guess in _SENSOR_GUESSES and end_ns > start_ns:
            self._velocity = (predicted, end_ns - start_ns)  # the first sweep's own motion
        # After a lost or recovered frame the motion model restarts from rest: its last motion was unpredictable.
        self._last_delta = invert_pose(self._last_pose) @ pose if state in ("tracked", "first") else np.eye(4)
        self._last_pose, self._last_end_ns = pose, end_ns
        return self._report(frame, pose, information, degeneracy, state == "lost", start_ns, end_ns, deskew, guess)

    def _voxelized(self, points: np.ndarray, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The sweep thinned for the map (half a voxel) and for registering (1.5 voxels), as KISS-ICP does."""
        frame_points = voxel_down_sample(points, self.voxel_size * 0.5)
        source = voxel_down_sample(frame_points, self.voxel_size * 1.5)
        if len(source) < 10:
            raise BadDataError(f"frame {index}: only {len(source)} points left after range limits and voxelizing")
        return frame_points, source

    def _register(self, source: np.ndarray, frame_points: np.ndarray, initial: np.ndarray, degeneracy: Degeneracy,
                  predicted_by_sensor: bool, bent: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, str]:
        """The registered pose and the frame's state: tracked, recovered (lost, then registered
        globally) or lost; the checks and the recovery are recorded in ``self.robustness``.

        A ``bent`` sweep (its points and times: nothing measured its motion) is fitted in continuous
        time once its rigid registration is accepted. A bent sweep judged lost is fitted from the best
        pose found and accepted as recovered if it then overlaps the previous sweep enough: the check
        itself sees the sweep as measured, which overlaps little even at its true pose."""
        sigma = self._threshold.get_threshold()
        registration = self._degenerate_registration if degeneracy.any else self._registration
        pose = registration.align_points_to_map(source, self._map, initial, 3 * sigma, sigma)
        if degeneracy.any:
            pose = degeneracy.keep_prediction(initial, pose)
            self.robustness.degenerate.append(self._index)
            self.robustness.degenerate_axes.update(degeneracy.axes())
        check = None if self._detector is None else self._detector.check(source, pose, initial, sigma, predicted_by_sensor)
        if check is not None:
            log.debug("frame %d: overlap %.3f (%d points), correction %.3f m at threshold %.3f m, disagreement %s deg, "
                      "weakest direction %.4f (%s)", self._index, check.fitness, check.inliers, check.correction_m, sigma,
                      check.disagreement_deg, degeneracy.weakest, AXES[int(np.argmax(np.abs(degeneracy.eigenvectors[:, 0])))])
        if check is None or not check.lost:
            self.robustness.fitness.append(1.0 if check is None else check.fitness)
            self._threshold.update_model_deviation(invert_pose(initial) @ pose)
            return (pose if bent is None else self._fit_sweep(*bent, pose, sigma)[0]), "tracked"
        self.robustness.reasons.update(check.reasons)
        candidates = [(check.fitness, pose), (self._detector.fitness(_transform(initial, source))[0], initial)]
        if self.config.robustness.recover:
            recovered = self._recover(source, frame_points, sigma)
            fitness = self._detector.fitness(_transform(recovered, source))[0]
            if fitness >= self.config.robustness.min_fitness and fitness > check.fitness:
                self.robustness.recovered.append(self._index)
                self.robustness.fitness.append(fitness)
                return (recovered if bent is None else self._fit_sweep(*bent, recovered, sigma)[0]), "recovered"
            candidates.append((fitness, recovered))
        fitness, pose = max(candidates, key=lambda c: c[0])
        if bent is not None:
            fitted, fitted_source = self._fit_sweep(*bent, pose, sigma)
            fitted_fitness = self._detector.fitness(_transform(fitted, fitted_source))[0]
            if fitted_fitness >= self.config.robustness.min_fitness:
                self.robustness.recovered.append(self._index)
                self.robustness.fitness.append(fitted_fitness)
                return fitted, "recovered"
            self._fitted = None  # the sweep stays as measured
        (log.warning if not self.robustness.lost else log.debug)(
            "frame %d: lost (%s; overlap %.2f); kept the best of registration, prediction and recovery (overlap %.2f)%s",
            self._index, ", ".join(check.reasons), check.fitness, fitness,
            "" if self.robustness.lost else "; further lost frames are counted in the run's metrics")
        self.robustness.lost.append(self._index)
        self.robustness.fitness.append(fitness)
        return pose, "lost"

    def _recover(self, source: np.ndarray, frame_points: np.ndarray, sigma: float) -> np.ndarray:
        """A new pose for a lost frame: FPFH + RANSAC against the previous sweep, refined by ICP on the map."""
        voxel = self.config.robustness.recovery_voxel_m or self.voxel_size
        match = global_registration(frame_points, self._detector.previous_points_map(), voxel)
        coarse = max(3 * sigma, 2 * self.voxel_size)
        pose = self._registration.align_points_to_map(source, self._map, match.T, coarse, coarse / 3)
        return self._registration.align_points_to_map(source, self._map, pose, 3 * sigma, sigma)

    def _fit_sweep(self, points: np.ndarray, times: np.ndarray, pose: np.ndarray, sigma: float
                   ) -> tuple[np.ndarray, np.ndarray]:
        """A sweep registered as one rigid cloud at ``pose``, its begin and end poses then fitted
        together to the map (kept in ``self._fitted`` with the sweep deskewed by them to its last
        point): the end pose, and the deskewed sweep thinned for registering."""
        ranges = np.linalg.norm(points, axis=1)
        keep = (ranges > self.config.min_range_m) & (ranges < self.config.max_range_m)
        points, fractions = points[keep], times[keep] / max(float(times.max()), 1e-9)  # 1 at the step's end time
        sample = _voxel_sample(points, 1.5 * self.voxel_size)
        motion = register_sweep(points[sample], fractions[sample], SweepMotion(pose, pose), self._map.point_cloud(),
                                3 * sigma, sigma)
        deskewed = motion.deskewed(points, fractions)
        frame_points, source = self._voxelized(deskewed, self._index)
        self._fitted = _FittedSweep(motion, deskewed, frame_points)
        return motion.end, source

    def _searched_prediction(self, source: np.ndarray, initial: np.ndarray) -> np.ndarray | None:
        """The heading search's pose about the last one when the prediction ``initial`` leaves the
        sweep overlapping the previous one less than a healthy frame must and the search finds more
        (else None). ICP then starts within reach, and the adaptive threshold learns the search's
        residual error instead of a missed swing (which raised it to 19 m on the walk, and every ICP
        after with it)."""
        sample = source[:: max(1, len(source) // _SEARCH_SAMPLE)]
        predicted = float(self._detector.overlaps(_transform(initial, sample)).mean())
        if predicted >= self.config.robustness.min_fitness:
            return None
        searched, share = heading_search(sample, self._detector.overlaps, self._last_pose)
        if share <= predicted:
            return None
        self.robustness.searched.append(self._index)
        return searched

    def _motion_to(self, reference_ns: int, end_ns: int, guess: str, T_bs: np.ndarray) -> np.ndarray:
        """The sensor's motion from the sweep's end back to ``reference_ns``: the last registered motion
        at constant velocity, with the gyroscope's rotation and the wheel odometry's translation where
        they measured this sweep. A registered step's rotation errs by milliradians (3.3 mrad on the
        city), which moves every landmark at 20 m by centimetres; the gyroscope's by a tenth of that;
        wheel odometry's rotation errs more than a registration's (5.7 mrad), so it is not used."""
        motion = np.eye(4) if self._velocity is None else \
            T_bs @ scale_motion(self._velocity[0], (reference_ns - end_ns) / self._velocity[1]) @ invert_pose(T_bs)
        if guess in ("wheel_odometry", "wheel_odometry+imu"):
            delta_base = self._odometry.delta(end_ns, reference_ns)
            if delta_base is not None:
                motion[:3, 3] = delta_base[:3, 3]
        if guess in _GYRO_GUESSES:
            R_base = self._gyro.rotation(min(reference_ns, end_ns), max(reference_ns, end_ns))
            if R_base is not None:
                motion[:3, :3] = R_base.T if reference_ns < end_ns else R_base
        return invert_pose(T_bs) @ motion @ T_bs

    def _report(self, frame: SensorFrame, pose_end: np.ndarray, information: np.ndarray, degeneracy: Degeneracy,
                lost: bool, start_ns: int, end_ns: int, deskew: bool, guess: str) -> OdometryStep:
        """The step in the base frame at the configured reference time, with its covariance."""
        reference = {"stamp": frame.stamp_ns, "start": start_ns, "end": end_ns}[self.config.reference_time]
        T_bs = self._T_base_sensor
        if self._fitted is not None:  # the fitted sweep knows the pose at any instant within it
            pose_end = self._fitted.motion.at((reference - start_ns) / max(end_ns - start_ns, 1))
        elif reference != end_ns:
            pose_end = pose_end @ self._motion_to(reference, end_ns, guess, T_bs)
        T_odom_base = T_bs @ pose_end @ invert_pose(T_bs)
        T_delta = invert_pose(self._last_reported) @ T_odom_base
        # Sensor-frame (translation, rotation) covariance, reordered to x y z roll pitch yaw of the base.
        covariance_sensor = np.linalg.pinv(information + 1e-9 * np.eye(6))
        spread = self.config.robustness.degenerate_sigma_m
        if degeneracy.any:
            covariance_sensor = degeneracy.inflate(covariance_sensor, spread)
        if lost:  # a lost frame's step is a guess: the backends should lean on anything else
            covariance_sensor = covariance_sensor + np.diag([spread**2] * 3 + [(spread / 10.0) ** 2] * 3)
        covariance = _base_covariance(covariance_sensor, T_bs)
        step = OdometryStep(self._index, reference, T_odom_base, T_delta, covariance, deskew, guess)
        self._T_base_scan = invert_pose(T_odom_base) @ T_bs @ self._pose_end  # the deskewed scan in the reported base
        self.last_points_base = _transform(self._T_base_scan, self._frame_points)
        self.sensor_origin_base = T_bs[:3, 3].copy()
        self._last_reported = T_odom_base
        self._index += 1
        return step


def _voxel_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first), so per-point data can follow the thinning.
    The voxel's three indices are raveled into one integer: np.unique over rows is ten times slower."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    _, first = np.unique(np.ravel_multi_index(keys.T, tuple(keys.max(axis=0) + 1)), return_index=True)
    return np.sort(first)


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _base_covariance(cov_sensor: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """A right-perturbation covariance of the sensor pose expressed for the base pose (adjoint)."""
    A = adjoint(T_base_sensor)
    cov = A @ cov_sensor @ A.T
    return 0.5 * (cov + cov.T)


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
