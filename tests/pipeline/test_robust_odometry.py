"""Odometry where plain KISS-ICP loses track: a handheld sensor at 2 Hz keyframes, a bare hallway, a
45-degree unpredicted rotation between two real scans; and the pieces (degeneracy, gyroscope deskew,
failure detection) on synthetic data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.config import load_config
from pipeline.evaluation import aligned_ate_rmse
from pipeline.odometry.config import OdometryConfig, RobustnessConfig
from pipeline.odometry.health import Degeneracy, FailureDetector
from pipeline.odometry.deskew import deskew_by_rotations
from pipeline.odometry.kiss import KissOdometry
from pipeline.odometry.prediction import GyroHistory
from pipeline.odometry.peer import plain_kiss_icp
from pipeline.odometry.recovery import heading_search
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from pipeline.types import ImuSample, PointCloud, SensorFrame, SensorKind
from tests.conftest import T0, shared_file


def _tube(length: float, ends: bool, n: int = 40_000, seed: int = 0) -> np.ndarray:
    """Points on a 2.4 m x 3 m tube along x (walls, floor, ceiling), optionally closed by end walls."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-length / 2, length / 2, n)
    side = rng.integers(0, 4, n)
    u = rng.uniform(-1, 1, n)
    y = np.where(side == 0, -1.2, np.where(side == 1, 1.2, 1.2 * u))
    z = np.where(side == 2, -1.5, np.where(side == 3, 1.5, 1.5 * u))
    points = np.column_stack((x, y, z))
    if ends:
        caps = np.column_stack((rng.choice([-length / 2, length / 2], n // 4), rng.uniform(-1.2, 1.2, n // 4),
                                rng.uniform(-1.5, 1.5, n // 4)))
        points = np.vstack((points, caps))
    return points + 0.005 * rng.standard_normal(points.shape)


def test_a_bare_hallway_leaves_only_sliding_along_it_unconstrained() -> None:
    hallway = _tube(60.0, ends=False)
    degeneracy = Degeneracy.of(hallway[::40], cKDTree(hallway), radius=1.0, threshold=0.012)
    assert degeneracy.axes() == ["x"] and degeneracy.weakest < 0.001
    room = _tube(12.0, ends=True)
    assert not Degeneracy.of(room[::40], cKDTree(room), radius=1.0, threshold=0.012).any


def test_the_prediction_stands_along_the_unconstrained_direction_and_its_covariance_grows() -> None:
    hallway = _tube(60.0, ends=False)
    degeneracy = Degeneracy.of(hallway[::40], cKDTree(hallway), radius=1.0, threshold=0.012)
    initial = np.eye(4)
    initial[0, 3] = 0.5  # the wheels say half a metre forward
    registered = initial.copy()
    registered[:3, 3] = (0.1, 0.03, -0.02)  # ICP slid back along the hallway, and corrected y and z
    registered[:3, :3] = Rotation.from_euler("z", 0.5, degrees=True).as_matrix()
    kept = degeneracy.keep_prediction(initial, registered)
    np.testing.assert_allclose(kept[:3, 3], (0.5, 0.03, -0.02), atol=0.01)
    assert np.isclose(Rotation.from_matrix(kept[:3, :3]).as_euler("xyz", degrees=True)[2], 0.5, atol=0.05)
    covariance = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
    inflated = degeneracy.inflate(covariance, 0.5)
    assert np.sqrt(inflated[0, 0]) > 0.45 and np.allclose(np.diag(inflated)[1:], np.diag(covariance)[1:], atol=1e-6)


def _gyro(rates: np.ndarray, stamps: np.ndarray) -> GyroHistory:
    gyro = GyroHistory()
    gyro.add([ImuSample(int(t), "imu", w, np.zeros(3)) for t, w in zip(stamps, rates)], None)
    return gyro


def test_gyro_rotations_at_many_times_agree_with_each_interval() -> None:
    stamps = T0 + np.arange(0, 200) * 5_000_000  # 200 Hz
    rates = np.column_stack((0.3 * np.sin(np.arange(200) / 9), 0.1 * np.ones(200), 2.0 + np.cos(np.arange(200) / 7)))
    gyro = _gyro(rates, stamps)
    start = T0 + 12_345_678
    times = start + np.linspace(0, 600_000_000, 17).astype(np.int64)
    many = gyro.rotations(start, times)
    for t, R in zip(times[1:], many[1:]):
        np.testing.assert_allclose(R, gyro.rotation(start, int(t)), atol=1e-12)
    np.testing.assert_allclose(many[0], np.eye(3), atol=1e-12)


def test_the_gyroscope_deskews_a_sweep_whose_rate_changes_within_it() -> None:
    # A static scene seen during a 0.1 s sweep while the sensor turns at 1 to 4 rad/s (a handheld swing).
    rng = np.random.default_rng(3)
    scene = rng.uniform(-20, 20, (5000, 3))
    times = np.sort(rng.uniform(0, 0.1, len(scene)))
    yaw = lambda t: 1.0 * t + 15.0 * t**2  # noqa: E731  rate 1 rad/s rising to 4 rad/s
    turn = lambda angles: Rotation.from_euler("z", angles[:, None]).as_matrix()  # noqa: E731
    seen = np.einsum("nji,nj->ni", turn(yaw(times)), scene)  # R(t)^T q
    stamps = T0 + np.arange(0, 30) * 5_000_000
    gyro = _gyro(np.column_stack((np.zeros(30), np.zeros(30), 1.0 + 30.0 * (np.arange(30) * 0.005 + 0.0025))), stamps)
    rotations = gyro.rotations(T0, T0 + np.linspace(0, 100_000_000, 256).astype(np.int64))
    deskewed = deskew_by_rotations(seen, times, rotations, np.zeros(3), np.eye(3))
    truth = scene @ Rotation.from_euler("z", yaw(0.1)).as_matrix()  # R(end)^T q, row-wise
    constant_rate = np.einsum("nij,nj->ni", turn(yaw(0.1) * (times / 0.1 - 1)), seen)  # KISS-ICP's constant rate
    assert np.sqrt(np.mean(np.sum((deskewed - truth) ** 2, axis=1))) < 0.01
    assert np.sqrt(np.mean(np.sum((constant_rate - truth) ** 2, axis=1))) > 0.1


def test_a_wrong_registration_is_judged_lost() -> None:
    room = _tube(12.0, ends=True)
    detector = FailureDetector(RobustnessConfig(), voxel_size=0.3, max_range=100.0)
    detector.remember(cKDTree(room), np.eye(4))
    good = detector.check(room[::10], np.eye(4), np.eye(4), threshold=0.3, predicted_by_sensor=True)
    assert not good.lost and good.fitness > 0.99
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    bad = detector.check(room[::10], turned, np.eye(4), threshold=0.3, predicted_by_sensor=True)
    assert bad.lost and "low overlap" in bad.reasons and "disagrees with the prediction" in bad.reasons


def test_the_heading_search_finds_a_swing_about_the_vertical_with_its_pitch_and_roll() -> None:
    rng = np.random.default_rng(1)  # a courtyard: 20 pillars, a wall on one side, the ground
    centres, pillar, around = rng.uniform(-15, 15, (20, 2)), rng.integers(0, 20, 30_000), rng.uniform(0, 2 * np.pi, 30_000)
    scene = np.vstack((
        np.column_stack((centres[pillar] + 0.3 * np.column_stack((np.cos(around), np.sin(around))),
                         rng.uniform(-1.5, 3, 30_000))),
        np.column_stack((rng.uniform(-15, 10, 8000), np.full(8000, 16.0), rng.uniform(-1.5, 4, 8000))),
        np.column_stack((rng.uniform(-15, 15, (10_000, 2)), np.full(10_000, -1.5)))))
    reference = cKDTree(scene)
    turn = Rotation.from_euler("ZYX", [-110, 6, -4], degrees=True).as_matrix()
    swung = scene[::10] @ turn  # the scene seen by a sensor turned by ``turn``
    T, share = heading_search(swung, lambda p: np.isfinite(reference.query(p, distance_upper_bound=0.2)[0]), np.eye(4))
    # Measured: 1.4 degrees off (the grid's 2.5 degree pitch and roll steps), 90% overlapping.
    assert np.degrees(Rotation.from_matrix(turn.T @ T[:3, :3]).magnitude()) < 2.5 and share > 0.8


def _frames(log: Path) -> list[SensorFrame]:
    return list(McapSource(log, SourceConfig()))


def _ate_percent(poses: np.ndarray, frames: list[SensorFrame], stamps: list[int] | None = None) -> float:
    """The poses' ATE in percent of the path, against the truth at ``stamps`` (the steps'; the frames' own by default)."""
    truths = [f.ground_truth for f in frames] if stamps is None else [f.truth_at(t) for f, t in zip(frames, stamps)]
    truth = np.stack([t.T[:3, 3] for t in truths])
    path = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
    return 100 * aligned_ate_rmse(poses[:, :3, 3], truth) / path


@pytest.fixture(scope="module")
def handheld_minute(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("handheld") / "handheld.mcap"
    cfg = SimulationConfig(world="campus", duration_s=60.0, seed=0)
    cfg.motion.profile, cfg.lidar.frame_rate_hz = "handheld", 2.0
    simulate(cfg, path)
    return path


def test_handheld_at_2_hz_with_an_imu(handheld_minute: Path, tmp_path: Path) -> None:
    result = run(handheld_minute, load_config(None, []), tmp_path / "runs")
    m = result.metrics
    assert m["frames"] == 120 and m["odometry"]["initial_guess"] == {"imu": 120} and m["odometry"]["imu_deskewed_frames"] == 120
    # Measured: ATE 0.21 m over 83 m (0.25%); KISS-ICP alone 24% after ten frames (28.6% over the minute).
    assert m["accuracy"]["ape"]["rmse_m"] < 0.005 * m["accuracy"]["odometry"]["truth_distance_m"]
    assert m["odometry"]["robustness"]["lost_frames"] == 0
    frames = _frames(handheld_minute)[:20]
    assert _ate_percent(plain_kiss_icp(frames), frames) > 10.0


def test_handheld_at_2_hz_without_an_imu_searches_fits_and_checks_its_sweeps(tmp_path: Path) -> None:
    path = tmp_path / "handheld-blind.mcap"
    cfg = SimulationConfig(world="campus", duration_s=15.0, seed=2)
    cfg.motion.profile, cfg.lidar.frame_rate_hz, cfg.imu.enabled = "handheld", 2.0, False
    cfg.lidar.beams, cfg.lidar.columns = 32, 1024
    simulate(cfg, path)
    frames = _frames(path)
    odometry = KissOdometry(OdometryConfig())
    steps = [odometry.step(frame) for frame in frames]
    poses = np.stack([step.T_odom_base for step in steps])
    report = odometry.robustness
    # Every swing outruns the constant-velocity prediction: the heading search replaces it on most frames,
    # and the overlap check still judges frames lost (a sweep swung within its 0.1 s overlaps the last one
    # little even at its true pose: median 0.36 on the 60 s walk), each reported and re-registered.
    assert len(report.searched) > 0.6 * len(frames) and report.reasons["low overlap"] > 5
    # Each searched sweep not lost is deskewed by its fitted begin and end poses (measured: 29 of 30).
    assert odometry.times.continuous >= 0.8 * len(frames)
    assert all(steps[i].deskewed for i in report.searched if i not in report.lost)
    assert set(report.lost).isdisjoint(report.recovered)
    for index in report.lost:  # a lost frame's step tells the backends it is a guess
        assert np.all(np.sqrt(np.diag(steps[index].covariance)[:3]) >= 0.5)
    # Measured: 0.63% of the path, no frame lost (2.79% and 12 lost with the sweeps as measured:
    # odometry.robustness.continuous_time=false).
    ours = _ate_percent(poses, frames, [step.stamp_ns for step in steps])
    kiss = _ate_percent(plain_kiss_icp(frames), frames)
    assert ours < 0.25 * kiss and ours < 1.2


def test_a_bare_hallway_keeps_the_wheels_along_it(tmp_path: Path) -> None:
    path = tmp_path / "hallway.mcap"
    cfg = SimulationConfig(world="hallway", duration_s=30.0, seed=0)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    simulate(cfg, path)
    result = run(path, load_config(None, ["odometry.voxel_size_m=0.3"]), tmp_path / "runs")
    m = result.metrics
    # Measured: ATE 0.018 m over 36 m (0.05%); KISS-ICP alone stands still (final error 99.99% of the path).
    assert m["accuracy"]["ape"]["rmse_m"] < 0.005 * m["accuracy"]["odometry"]["truth_distance_m"]
    robustness = m["odometry"]["robustness"]
    assert robustness["degenerate_frames"] >= 0.9 * m["frames"]
    assert max(robustness["degenerate_axes"], key=robustness["degenerate_axes"].get) == "x"
    along = np.array([step.covariance[0, 0] for step in result.steps[1:]])
    assert np.median(np.sqrt(along)) > 0.3  # the step's x is the wheels', and says so
    frames = _frames(path)
    # The poses are at each sweep's last point, the first of them the odometry's origin, though the base
    # moved 0.12 m over that sweep: every estimator starts at the identity there.
    assert [step.stamp_ns for step in result.steps[:2]] == [f.stamp_ns + round(f.data.times.max() * 1e9) for f in frames[:2]]
    np.testing.assert_allclose(result.steps[0].T_odom_base, np.eye(4), atol=1e-12)
    kiss = plain_kiss_icp(frames, voxel_size_m=0.3)
    assert np.linalg.norm(kiss[-1, :3, 3]) < 0.2 * m["accuracy"]["odometry"]["truth_distance_m"]


@pytest.mark.realdata
@pytest.mark.parametrize("heading_search", [True, False], ids=["heading search", "FPFH + RANSAC"])
def test_a_45_degree_unpredicted_turn_between_two_real_scans_is_recovered(heading_search: bool) -> None:
    folder = shared_file("scan-pair-3d")
    source = np.asarray(o3d.io.read_point_cloud(str(folder / "source.ply")).points)
    target = np.asarray(o3d.io.read_point_cloud(str(folder / "target.ply")).points)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    truth = np.loadtxt(folder / "T_target_source.txt") @ np.linalg.inv(turn)  # the turned source in the target
    odometry = KissOdometry(OdometryConfig(voxel_size_m=0.5, robustness=RobustnessConfig(heading_search=heading_search)))
    for index, points in enumerate((target, source @ turn[:3, :3].T)):
        cloud = PointCloud(T0 + index * 100_000_000, "lidar", points)
        step = odometry.step(SensorFrame(index, cloud.stamp_ns, "/points", SensorKind.LIDAR, cloud))
    if heading_search:  # the search finds the turn before ICP, so the frame is not lost
        assert odometry.robustness.searched == [1] and odometry.robustness.lost == odometry.robustness.recovered == []
    else:  # ICP from the prediction fails, the frame is judged lost and registered globally
        assert odometry.robustness.recovered == [1]
    error = np.linalg.inv(truth) @ step.T_odom_base
    # Measured: with the heading search 2.5 cm and 0.15 degrees; with RANSAC 0.6 cm and 0.15 degrees in most
    # runs, but RANSAC draws its hypotheses on several threads, and once (a CI run on a loaded machine) ICP
    # from its start ended 1.2 degrees off.
    assert np.linalg.norm(error[:3, 3]) < 0.05
    assert np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()) < (1.0 if heading_search else 2.0)
