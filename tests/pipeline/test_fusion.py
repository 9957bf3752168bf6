"""The LiDAR step checked against and fused with the wheel odometry and gyroscope that measured it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.geometry import adjoint
from pipeline.evaluation import EvaluationOptions, evaluate
from pipeline.odometry.config import FusionConfig
from pipeline.odometry.fusion import FusedStep, StepFusion, fuse, prediction_information, stated_twist_variances
from pipeline.odometry.prediction import Guess
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.types import WheelOdometry
from tests.conftest import planar_pose


def _odometry(twist_variances: list[float]) -> WheelOdometry:
    return WheelOdometry(0, "odom", "base_link", np.eye(4), np.zeros(3), np.zeros(3), np.zeros((6, 6)),
                         np.diag(twist_variances))


def test_stated_twist_variances_read_ros_conventions() -> None:
    assert stated_twist_variances([_odometry([0.0] * 6)]) is None  # all zeros: nothing stated
    variances = stated_twist_variances([_odometry([0.01, 0.01, 1e6, 1e6, 1e6, 0.02])])
    assert variances is not None
    assert np.allclose(variances[[0, 1, 5]], [0.01, 0.01, 0.02]) and np.all(np.isinf(variances[2:5]))


def test_prediction_information_is_zero_where_nothing_measured() -> None:
    config = FusionConfig()
    step = planar_pose(0.3, 0.0, 0.0)
    wheels_only = prediction_information(config, step, 0.1, wheels=True, gyro=False, twist_variances=None)
    sigma = config.wheel_translation_fraction * 0.3 + config.wheel_translation_floor_m
    assert np.isclose(wheels_only[0, 0], 1 / sigma**2) and wheels_only[2, 2] == 0 and wheels_only[5, 5] > 0
    assert wheels_only[3, 3] == 0 and wheels_only[4, 4] == 0  # planar wheels say nothing of roll and pitch
    with_gyro = prediction_information(config, step, 0.1, wheels=True, gyro=True, twist_variances=None)
    assert np.isclose(with_gyro[3, 3], 1 / (config.gyro_sigma_rad_per_s * 0.1) ** 2)
    gyro_only = prediction_information(config, step, 0.1, wheels=False, gyro=True, twist_variances=None)
    assert np.all(np.diag(gyro_only)[:3] == 0)


def test_fusion_weighs_by_information_and_gates_a_confident_outlier() -> None:
    config = FusionConfig()
    predicted, registered = planar_pose(1.0, 0.0, 0.0), planar_pose(1.02, 0.0, 0.0, z=0.05)
    prior = np.diag([1e4, 1e4, 0.0, 1e4, 1e4, 1e4])  # the wheels and gyro: 1 cm, and nothing of z
    registration = np.diag([1e4] * 6)
    exact = np.zeros((6, 6))  # the last pose: known exactly

    def fused_from(registered: np.ndarray, T_bs: np.ndarray | None = None) -> FusedStep:
        T_bs = np.eye(4) if T_bs is None else T_bs
        to_sensor = lambda T: np.linalg.inv(T_bs) @ T @ T_bs  # noqa: E731
        A = adjoint(T_bs)  # the same registration information, of the sensor's perturbation
        return fuse(config, np.eye(4), exact, to_sensor(predicted), to_sensor(registered), A.T @ registration @ A, prior,
                    T_bs)

    fused = fused_from(registered)
    assert fused.weight == 1.0 and np.isclose(fused.nis, 0.02**2 / 2e-4)
    assert np.isclose(fused.pose[0, 3], 1.01)  # equal information: halfway
    assert np.isclose(fused.pose[2, 3], 0.05, atol=1e-6)  # z: only the registration measured it
    far = fused_from(planar_pose(1.2, 0.0, 0.0))
    assert far.weight < 0.1 and far.pose[0, 3] < 1.02  # 14 sigma away: held to the wheels
    # The prior is of the base; a sensor mounted turned and 1.5 m up sees the same motion.
    T_bs = planar_pose(0.3, 0.0, np.pi / 2, z=1.5)
    mounted = fused_from(registered, T_bs)
    assert np.allclose(T_bs @ mounted.pose @ np.linalg.inv(T_bs), fused.pose, atol=1e-6)


def test_a_biased_prediction_stays_an_offset_against_registrations_of_the_map() -> None:
    """Wheels 10% long and a registration that places each sweep within 1 cm of the truth: the fused
    pose keeps a bounded offset (a Kalman filter on the pose, the registration's noise scale
    bounded), where fusing each step on its own would add the bias up."""
    fusion, rng = StepFusion(FusionConfig()), np.random.default_rng(0)
    fusion.observe([_odometry([0.01, 0.01, 1e6, 1e6, 1e6, 0.01])])  # the stated 0.1 m/s: 1 cm a step
    pose, errors = np.eye(4), []
    for k in range(1, 201):
        wheel_step = planar_pose(0.33, 0.0, 0.0)
        prior = fusion.prior(Guess.WHEEL_ODOMETRY, wheel_step, 0.1)
        assert prior is not None
        registered = planar_pose(0.3 * k + 0.01 * rng.standard_normal(), 0.0, 0.0)
        step = fusion.fuse(k, pose, pose @ wheel_step, registered, np.diag([1e4] * 6), prior, np.eye(4))
        pose = step.pose
        errors.append(pose[0, 3] - 0.3 * k)
    # 3 cm a step over 100 steps would be 3 m; the offset stays under 3 steps' worth (the noise scale is
    # at its bound: the registration keeps disagreeing with the wheels) and stops growing.
    assert max(abs(e) for e in errors[100:]) < 0.1, errors[-5:]
    assert abs(np.mean(errors[150:]) - np.mean(errors[100:150])) < 0.01
    assert fusion.report.metrics()["fused_steps"] == 200


@pytest.mark.timeout(300)
def test_park_odometry_fused_with_wheels_and_imu_beats_the_wheels(tmp_path: Path) -> None:
    """The demo's park drive: registration alone steps 30-40% short in its first 20 sweeps (the
    local map holds only the first sweeps' ground rings), 1.37 m APE from the start against the
    wheels' 0.35; fused, the odometry is better than the wheels."""
    cfg = SimulationConfig(world="park", duration_s=10.0, seed=0)
    cfg.laser.enabled = False
    log = tmp_path / "park.mcap"
    simulate(cfg, log)
    folder = run(log, load_config(backend="none"), tmp_path / "runs").folder
    start = EvaluationOptions(align="origin")
    fused = evaluate(folder / "odometry.tum", folder / "ground_truth.tum", start)["ape_m"]["rmse"]
    wheels = evaluate(f"{log}:/odom", folder / "ground_truth.tum", start)["ape_m"]["rmse"]
    assert fused <= wheels, (fused, wheels)
    fusion = json.loads((folder / "metrics.json").read_text())["odometry"]["fusion"]
    assert fusion["fused_steps"] >= 95 and 0 < fusion["gated_steps"] <= 30
    assert 0 < fusion["lidar_share"]["x"] < 1 and fusion["lidar_share"]["z"] == 1.0  # wheels say nothing of z
