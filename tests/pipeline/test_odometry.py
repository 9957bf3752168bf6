"""LiDAR odometry on KISS-ICP: the run folder, drift on a simulated city, time checks, a real scan pair."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pipeline.config import SlamkitConfig, load_config, resolve
from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.kiss import KissOdometry, register_scans
from pipeline.odometry.prediction import GyroHistory
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from pipeline.types import SensorFrame, SensorKind
from tests.conftest import shared_file


def small_city(tmp_path: Path, duration: float = 3.0) -> Path:
    cfg = SimulationConfig(world="city", duration_s=duration, seed=1)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    path = tmp_path / "city.mcap"
    simulate(cfg, path)
    return path


def test_run_writes_trajectories_config_and_metrics(tmp_path: Path) -> None:
    log = small_city(tmp_path)
    result = run(log, SlamkitConfig(), tmp_path / "runs")
    folder = result.folder
    assert folder.parent == tmp_path / "runs" and folder.name.startswith("city-")
    assert (tmp_path / "runs" / "latest").resolve() == folder.resolve()
    tum = np.loadtxt(folder / "odometry.tum")
    kitti = np.loadtxt(folder / "odometry.kitti")
    assert tum.shape == (30, 8) and kitti.shape == (30, 12)
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:8], axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(tum[:, 1:4], kitti[:, [3, 7, 11]], atol=1e-8)
    assert np.all(np.diff(tum[:, 0]) > 0)
    assert load_config(folder / "config.yaml") == resolve(SlamkitConfig(), SensorKind.LIDAR)  # what ran
    metrics = yaml.safe_load((folder / "metrics.json").read_text())
    assert metrics["frames"] == 30 and metrics["odometry"]["deskewed_frames"] >= 29 and metrics["odometry"]["distance_m"] > 10
    assert metrics["accuracy"]["odometry"]["drift_percent"] < 5.0
    for step in result.steps[1:]:  # the log has both: wheel odometry's translation, the gyroscope's rotation
        assert step.guess == "wheel_odometry+imu"
        assert np.all(np.linalg.eigvalsh(step.covariance) > 0)


def test_the_gyroscope_predicts_when_there_is_no_wheel_odometry(tmp_path: Path) -> None:
    cfg = SimulationConfig(world="city", duration_s=3.0, seed=1)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    cfg.odometry.enabled = False
    log = tmp_path / "imu.mcap"
    result = simulate(cfg, log)
    with_imu = run(log, SlamkitConfig(), tmp_path / "runs").metrics
    blind = run(log, load_config(None, ["odometry.initial_guess=constant_velocity"]), tmp_path / "runs").metrics
    assert with_imu["odometry"]["initial_guess"] == {"imu": 30}
    assert blind["odometry"]["initial_guess"] == {"none": 2, "constant_velocity": 28}  # two sweeps before a velocity
    # The integrated gyroscope gives each sweep's true rotation (the drive starts in a turn).
    gyro = GyroHistory()
    frames = _frames(log)
    errors, turns = [], []
    for previous, frame in zip(frames, frames[1:]):
        gyro.add(previous.imu + frame.imu, frame.T_base_imu)
        a, b = ((f.stamp_ns - cfg.start_time_ns) / 1e9 for f in (previous, frame))
        Ra, Rb = result.track.at(np.array([a, b]))[0]
        truth = Rotation.from_matrix(Ra.T @ Rb)
        predicted = Rotation.from_matrix(gyro.rotation(previous.stamp_ns, frame.stamp_ns))
        errors.append(np.degrees((truth.inv() * predicted).magnitude()))
        turns.append(np.degrees(truth.magnitude()))
    assert max(turns) > 2.0 and max(errors) < 0.1  # turns of 2 degrees a sweep, known to a tenth of a degree


def test_an_interrupted_run_keeps_the_frames_processed(tmp_path: Path) -> None:
    log = small_city(tmp_path)

    def stop_after_ten(frames: Iterator[SensorFrame], total: int | None) -> Iterator[SensorFrame]:
        for frame in frames:
            if frame.index == 10:
                raise KeyboardInterrupt
            yield frame

    result = run(log, SlamkitConfig(), tmp_path / "runs", progress=stop_after_ten)
    assert result.interrupted == "interrupted by the user"
    assert np.loadtxt(result.folder / "odometry.tum").shape == (10, 8)
    assert yaml.safe_load((result.folder / "metrics.json").read_text())["interrupted"] == "interrupted by the user"
    assert not list(result.folder.glob(".*"))  # no temporary files left


def _frames(log: Path) -> list[SensorFrame]:
    return list(McapSource(log, SourceConfig()))


def test_missing_and_mis_scaled_point_times_are_not_used(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    frames = _frames(small_city(tmp_path, duration=1.0))
    odometry = KissOdometry(OdometryConfig())
    for frame in frames[:3]:
        odometry.step(frame)
    without = dataclasses.replace(frames[3], data=dataclasses.replace(frames[3].data, times=None))
    odometry.step(without)
    stretched = frames[4].data.times * 20  # a unit error: 2 s sweeps at 10 Hz
    odometry.step(dataclasses.replace(frames[4], data=dataclasses.replace(frames[4].data, times=stretched)))
    assert odometry.times.skipped == {"no per-point time": 1, "per-point time of implausible span": 1}
    assert odometry.times.deskewed == 3
    assert "mis-scaled times are not used" in caplog.text


@pytest.fixture(scope="module")
def city_minute(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("city") / "city60.mcap"
    cfg = SimulationConfig(world="city", duration_s=60.0, seed=0)
    cfg.imu.enabled = False
    simulate(cfg, path)
    return path


def test_city_drift_with_and_without_deskew(city_minute: Path, tmp_path: Path) -> None:
    deskewed = run(city_minute, SlamkitConfig(), tmp_path / "runs").metrics["accuracy"]["odometry"]
    plain = run(city_minute, load_config(None, ["odometry.deskew=false"]), tmp_path / "runs").metrics["accuracy"]["odometry"]
    assert deskewed["truth_distance_m"] > 300
    # Measured: KITTI drift 0.43% with deskew, 0.78% without; final error 1.07% and 1.66% of the path.
    assert deskewed["kitti_drift_percent"] < 1.0
    assert plain["kitti_drift_percent"] > 1.3 * deskewed["kitti_drift_percent"]
    assert plain["final_error_m"] > 1.3 * deskewed["final_error_m"]


@pytest.mark.realdata
def test_real_scan_pair_registers_to_the_reference() -> None:
    folder = shared_file("scan-pair-3d")
    source = np.asarray(o3d.io.read_point_cloud(str(folder / "source.ply")).points)
    target = np.asarray(o3d.io.read_point_cloud(str(folder / "target.ply")).points)
    reference = np.loadtxt(folder / "T_target_source.txt")
    error = np.linalg.inv(reference) @ register_scans(source, target, voxel_size=0.5)
    assert np.linalg.norm(error[:3, 3]) < 0.02  # measured 0.8 cm
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(error[:3, :3]).as_rotvec())) < 0.2  # measured 0.15 degrees
