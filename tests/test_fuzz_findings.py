"""What the fuzzer found, each kept as a case: damaged pose graphs, landmark logs, CARMEN lines and
configs end with a clear error (or are skipped and counted), never an internal error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backends.config import GraphConfig
from backends.laser_graph import LaserGraphBackend
from backends.pose_graph import load_graph
from pipeline.errors import BadConfigError, BadLogError
from pipeline.geometry import planar_pose
from pipeline.config import load_config
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.odometry.laser import LaserOdometry
from pipeline.sources.carmen import CarmenSource
from pipeline.sources.landmark_log import LandmarkLogSource
from pipeline.types import EstimatorInput, LaserScan, OdometryStep, SensorFrame, SensorKind, WheelOdometry

GRAPH = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 100 0 0 100 0 100\n"


@pytest.mark.parametrize("damage", ["VERTEX_SE2 1 1 0 0\n", "VERTEX_SE2 2 x 0\n", "EDGE_SE2 0 1 x 0 0 100 0 0 100 0 100\n",
                                    "EDGE_SE2 0 1 1 0 0 0 0 0 0 0 0\n"])
def test_a_damaged_g2o_is_a_bad_log(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "graph.g2o"
    path.write_text(GRAPH + damage)
    with pytest.raises(BadLogError, match="graph.g2o: GTSAM cannot read"):
        load_graph(path)


@pytest.mark.parametrize(("line", "says"), [
    ("ODOMETRY 0 1 1.0 0.0 0.0 -0.01 0 0 0.01 0 0.01\n", "not positive semi-definite"),
    ("ODOMETRY 0 1 1e308 0.0 0.0 0.01 0 0 0.01 0 0.01\n", "beyond"),
])
def test_an_impossible_landmark_log_line_is_a_bad_log(tmp_path: Path, line: str, says: str) -> None:
    path = tmp_path / "log.txt"
    path.write_text("ODOMETRY 0 1 1.0 0.0 0.0 0.01 0 0 0.01 0 0.01\n" + line.replace("0 1 ", "1 2 ", 1))
    with pytest.raises(BadLogError, match=f"log.txt:2: .*{says}"):
        list(LandmarkLogSource(path))


def test_a_config_that_is_not_text_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    path.write_bytes(b"odometry:\n  max_range_m: 10\xee\n")
    with pytest.raises(BadConfigError, match="not UTF-8"):
        load_config(path)


def test_carmen_lines_with_impossible_stamps_or_poses_are_skipped(tmp_path: Path) -> None:
    ranges = " ".join(["1.0"] * 180)
    lines = [f"FLASER 180 {ranges} 0 0 0 0 0 0 {stamp} host {stamp}\n" for stamp in ("1.0", "inf", "1e308", "2.0")]
    lines.insert(2, f"FLASER 180 {ranges} nan 0 0 0 0 0 3.0 host 3.0\n")
    lines.append("FLASER 0 0 0 0 0 0 0 4.0 host 4.0\n")
    path = tmp_path / "log.clf"
    path.write_text("".join(lines))
    source = CarmenSource(path)
    assert [f.stamp_ns for f in source] == [10**9, 2 * 10**9]
    assert source.stats.malformed_lines == [2, 3, 4, 6]


def test_a_wheel_jump_of_ten_thousand_km_is_not_a_prediction() -> None:
    angles = -np.pi / 2 + np.arange(180) * np.pi / 180
    ranges = np.minimum(4.0 / np.maximum(np.abs(np.cos(angles)), 1e-3), 3.0 / np.maximum(np.abs(np.sin(angles)), 1e-3))
    odometry = LaserOdometry(LaserMatcherConfig())
    for k, y in enumerate([0.0, 0.0, 9.7e6, 0.0, 0.0]):
        wheel = WheelOdometry(k, "odom", "base", planar_pose(0.0, y, 0.0), np.zeros(3), np.zeros(3), np.eye(6), np.eye(6))
        scan = LaserScan(k * 10**8, "laser", float(angles[0]), np.pi / 180, 0.1, 30.0, ranges)
        step = odometry.step(SensorFrame(k, k * 10**8, "FLASER", SensorKind.SCAN, scan, wheel_odometry=[wheel],
                                         T_base_sensor=np.eye(4)))
        assert np.abs(step.T_odom_base[:2, 3]).max() < 1.0
    assert odometry.metrics()["implausible_wheel_steps"] == 2


def test_the_laser_graph_takes_a_step_that_knows_nothing_along_a_direction() -> None:
    backend = LaserGraphBackend(GraphConfig())
    points = np.column_stack((np.linspace(-5, 5, 200), np.full(200, 1.5), np.zeros(200)))  # one wall: a corridor
    covariance = np.diag([1e8, 1e-4, 1e-8, 1e-8, 1e-8, 1e-4])  # a degenerate match's step
    for k in range(5):
        step = OdometryStep(k, k * 10**8, planar_pose(0.4 * k, 0.0, 0.0), planar_pose(0.4 if k else 0.0, 0.0, 0.0),
                            covariance if k else np.zeros((6, 6)))
        backend.step(EstimatorInput(k, k * 10**8, step, (), points))
    poses = np.array([r.pose for r in backend.result().trajectory])
    assert np.all(np.isfinite(poses)) and len(poses) == 5


def test_an_imu_reading_beyond_any_imu_is_dropped_and_counted(make_log, caplog: pytest.LogCaptureFixture) -> None:
    """Fuzz case 2720 of the 10,000 (two spans of the sample swapped): a gyroscope rate of 2.6e253
    rad/s, integrated into the sweep's rotation, gave scipy a zero-norm quaternion (exit 70)."""
    from pipeline.sources.config import SourceConfig
    from pipeline.sources.mcap_source import McapSource
    from pipeline.types import ImuSample
    from tests.conftest import T0

    def corrupt(writer) -> None:
        writer.write_imu("/imu", ImuSample(T0 + 15_000_000, "imu", np.array([-2.6e253, 0.0, 0.7]), np.zeros(3)))

    source = McapSource(make_log(extra=corrupt), SourceConfig())
    frames = list(source)
    assert len(frames) == 5 and source.stats.implausible_imu_samples == 1
    assert all(np.abs(s.angular_velocity).max() < 1.0 for f in frames for s in f.imu)
    assert "beyond any IMU's range" in caplog.text
