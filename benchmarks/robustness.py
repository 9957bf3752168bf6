"""What holding track costs, and what it buys: failure detection and degeneracy checks per frame (with
the other work slamkit adds to KISS-ICP's: the step covariance, the heading search, the report), one
recovery, and (``--accuracy``) slamkit next to plain KISS-ICP where KISS-ICP loses track.

Cost: slamkit's odometry over a simulated city drive (64 x 1024 sweeps, ``--duration`` s), each part
timed in the same run and printed as a ratio to KISS-ICP's registration on the same frame; one
recovery (the heading search; FPFH + RANSAC and ICP refinement) on the real scan pair turned by 45 degrees;
one continuous-time fit of a sweep bent by a hand's swing.
Accuracy: ATE (SE(3)-aligned, % of the path) of the library's KissICP with its defaults and of
slamkit on a handheld walk at 2 Hz keyframes with and without IMU (without: also with the sweeps
as measured, and deskewed by their true motion, the best any deskew could do), and on a bare hallway.
Run: ``.venv/bin/python benchmarks/robustness.py [--duration 10] [--accuracy]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.evaluation import aligned_ate_rmse  # noqa: E402
from pipeline.odometry import covariance, health, kiss, tracking  # noqa: E402
from pipeline.odometry.config import OdometryConfig  # noqa: E402
from pipeline.odometry.kiss import KissOdometry  # noqa: E402
from pipeline.odometry.peer import plain_kiss_icp  # noqa: E402
from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import build_world_and_track, simulate  # noqa: E402
from pipeline.simulation.trajectory import PoseTrack  # noqa: E402
from pipeline.sources.config import SourceConfig  # noqa: E402
from pipeline.sources.mcap_source import McapSource  # noqa: E402
from pipeline.types import PointCloud, SensorFrame, SensorKind  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

SCAN_PAIR = ROOT.parent / "shared" / "data" / "scan-pair-3d"


def _timed(totals: dict[str, float], name: str, function):  # noqa: ANN001, ANN202
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            totals[name] += time.perf_counter() - start
    return wrapper


def detection_cost(duration: float) -> float:
    totals: dict[str, float] = defaultdict(float)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "city.mcap"
        simulate(SimulationConfig(world="city", duration_s=duration), log)
        frames = list(McapSource(log, SourceConfig()))
    odometry = KissOdometry(OdometryConfig())
    registration = odometry.tracker.registration
    registration.align_points_to_map = _timed(totals, "registration", registration.align_points_to_map)
    detector = odometry.tracker.detector
    detector.check = _timed(totals, "failure checks", detector.check)
    detector.remember = _timed(totals, "failure checks", detector.remember)
    health.Degeneracy.of = _timed(totals, "degeneracy", health.Degeneracy.of)
    kiss.cKDTree = covariance.cKDTree = _timed(totals, "k-d trees", kiss.cKDTree)  # the sweep's and the covariance's
    # The covariance's own k-d tree is counted in both rows.
    covariance.point_to_plane_information = _timed(totals, "step covariance", covariance.point_to_plane_information)
    odometry.tracker.searched_prediction = _timed(totals, "heading search", odometry.tracker.searched_prediction)
    odometry._report = _timed(totals, "step report", odometry._report)
    start = time.perf_counter()
    for frame in frames:
        odometry.step(frame)
    total = time.perf_counter() - start
    n = len(frames)
    print(f"{n} sweeps of 64 x 1024 (city, {duration:.0f} s): {1000 * total / n:.1f} ms per frame in all")
    base = totals["registration"]
    for name in ("registration", "failure checks", "degeneracy", "k-d trees", "step covariance", "heading search",
                 "step report"):
        print(f"  {name:15s} {1000 * totals[name] / n:6.1f} ms per frame   ratio to KISS-ICP's registration "
              f"{totals[name] / base:.2f}")
    print(f"  lost frames {len(odometry.robustness.lost)}, recovered {len(odometry.robustness.recovered)}, "
          f"searched {len(odometry.robustness.searched)}, degenerate {len(odometry.robustness.degenerate)}")
    return base / n


def recovery_cost(step_s: float) -> None:
    if not SCAN_PAIR.exists():
        print(f"one recovery: skipped ({SCAN_PAIR} is absent)")
        return
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    clouds = [np.asarray(o3d.io.read_point_cloud(str(SCAN_PAIR / f"{name}.ply")).points) for name in ("target", "source")]
    turn = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    for label, search in (("heading search", True), ("FPFH + RANSAC and ICP", False)):
        odometry = KissOdometry(OdometryConfig(robustness={"heading_search": search}))
        totals: dict[str, float] = defaultdict(float)
        odometry.tracker.searched_prediction = _timed(totals, "recovery", odometry.tracker.searched_prediction)
        odometry.tracker.recover = _timed(totals, "recovery", odometry.tracker.recover)
        for index, points in enumerate((clouds[0], clouds[1] @ turn.T)):
            cloud = PointCloud(index * 100_000_000 + 1, "lidar", points)
            odometry.step(SensorFrame(index, cloud.stamp_ns, "/points", SensorKind.LIDAR, cloud))
        r = odometry.robustness
        print(f"one recovery by {label} (scan pair turned 45 degrees, {len(clouds[1])} points): {totals['recovery']:.3f} s, "
              f"ratio to the city's KISS-ICP registration {totals['recovery'] / step_s:.1f}; searched {r.searched}, "
              f"recovered {r.recovered}")


def continuous_time_cost(step_s: float) -> None:
    """One continuous-time fit of a bent sweep, on a 10 s handheld walk at 2 Hz without IMU."""
    cfg = SimulationConfig(world="campus", duration_s=10.0, seed=0)
    cfg.motion.profile, cfg.lidar.frame_rate_hz, cfg.imu.enabled = "handheld", 2.0, False
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "walk.mcap"
        simulate(cfg, log)
        frames = list(McapSource(log, SourceConfig()))
    odometry = KissOdometry(OdometryConfig())
    totals: dict[str, float] = defaultdict(float)
    timed_fit = _timed(totals, "fit", tracking.register_sweep)

    def counted_fit(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        totals["fits"] += 1
        return timed_fit(*args, **kwargs)

    tracking.register_sweep = counted_fit
    for frame in frames:
        odometry.step(frame)
    per_fit = totals["fit"] / max(totals["fits"], 1)
    print(f"one continuous-time fit (handheld walk, 10 s, no IMU; {totals['fits']:.0f} fits, "
          f"{odometry.times.continuous} of {len(frames)} sweeps deskewed so): {per_fit:.3f} s, ratio to the city's "
          f"KISS-ICP registration {per_fit / step_s:.1f}")


def _ate_percent(poses: np.ndarray, frames: list[SensorFrame], stamps: list[int] | None = None) -> float:
    """The poses' ATE in percent of the path, against the truth at ``stamps`` (the steps'; the frames' own by default)."""
    truths = [f.ground_truth for f in frames] if stamps is None else [f.truth_at(t) for f, t in zip(frames, stamps)]
    truth = np.stack([t.T[:3, 3] for t in truths])
    return 100 * aligned_ate_rmse(poses[:, :3, 3], truth) / np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()


def _truly_deskewed(frames: list[SensorFrame], track: PoseTrack, start_ns: int) -> list[SensorFrame]:
    """The frames with each sweep deskewed by its true motion (the simulator's track at every point's
    time) to its stamp, and no per-point time left: what the odometry could do at best."""
    out = []
    for frame in frames:
        cloud, T_bs = frame.data, frame.T_base_sensor
        R, p = track.at((cloud.start_ns - start_ns) / 1e9 + cloud.times)
        world = np.einsum("nij,nj->ni", R, cloud.points_xyz @ T_bs[:3, :3].T + T_bs[:3, 3]) + p
        T_map_sensor = track.matrices(np.array([(frame.stamp_ns - start_ns) / 1e9]))[0] @ T_bs
        local = (world - T_map_sensor[:3, 3]) @ T_map_sensor[:3, :3]
        out.append(dataclasses.replace(frame, data=dataclasses.replace(cloud, points_xyz=local, times=None)))
    return out


def accuracy() -> None:
    walk = {"motion.profile": "handheld", "frame_rate": 2.0}
    cases = [("handheld, 2 Hz keyframes, IMU", "campus", walk, {}),
             ("handheld, 2 Hz keyframes, no IMU", "campus", walk, {"initial_guess": "constant_velocity"}),
             ("the same, sweeps as measured (deskew off)", "campus", walk,
              {"initial_guess": "constant_velocity", "deskew": False}),
             ("the same, sweeps deskewed by their true motion", "campus", {**walk, "oracle": True},
              {"initial_guess": "constant_velocity", "deskew": False}),
             ("bare hallway, wheels, voxel 0.3 m", "hallway", {}, {"voxel_size_m": 0.3})]
    with tempfile.TemporaryDirectory() as tmp:
        for label, world, sim, odo in cases:
            cfg = SimulationConfig(world=world, duration_s=60.0, seed=0)
            cfg.motion.profile = sim.get("motion.profile", "vehicle")
            cfg.lidar.frame_rate_hz = sim.get("frame_rate")
            log = Path(tmp) / f"{world}-{cfg.motion.profile}.mcap"
            if not log.exists():
                simulate(cfg, log)
            frames = list(McapSource(log, SourceConfig()))
            if sim.get("oracle"):
                frames = _truly_deskewed(frames, build_world_and_track(cfg)[1], cfg.start_time_ns)
            peer = _ate_percent(plain_kiss_icp(frames, voxel_size_m=odo.get("voxel_size_m")), frames)
            odometry = KissOdometry(OdometryConfig(**odo))
            steps = [odometry.step(f) for f in frames]
            ours = _ate_percent(np.stack([s.T_odom_base for s in steps]), frames, [s.stamp_ns for s in steps])
            r = odometry.robustness
            print(f"{label:47s} KISS-ICP {peer:6.2f}%   slamkit {ours:5.2f}%   (lost {len(r.lost)}, recovered "
                  f"{len(r.recovered)}, degenerate {len(r.degenerate)}, searched {len(r.searched)}, fitted in continuous "
                  f"time {odometry.times.continuous} of {len(frames)} frames)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--accuracy", action="store_true", help="also the side-by-side accuracy (about 10 minutes)")
    args = parser.parse_args()
    step_s = detection_cost(args.duration)
    recovery_cost(step_s)
    continuous_time_cost(step_s)
    if args.accuracy:
        accuracy()


if __name__ == "__main__":
    with recorded("robustness"):
        main()
