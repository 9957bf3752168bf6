"""2D laser odometry and the CARMEN source: a simulated corridor, the real Intel lab log."""

from __future__ import annotations

import bz2
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import SlamkitConfig, load_config
from pipeline.evaluation import aligned_ate_rmse, associate
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.odometry.laser import LaserOdometry
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources.carmen import CarmenSource, is_carmen, read_corrected_poses
from tests.conftest import shared_file


def flaser(ranges: list[float], x: float, y: float, theta: float, stamp: float) -> str:
    values = " ".join(f"{r:.2f}" for r in ranges)
    return f"FLASER {len(ranges)} {values} {x} {y} {theta} {x} {y} {theta} {1000 + stamp} host {stamp}\n"


def test_carmen_lines_are_read_in_time_order(tmp_path: Path) -> None:
    path = tmp_path / "tiny.clf.bz2"
    lines = ["# comment\n", "ODOM 0 0 0 0 0 0 1 host 0\n", flaser([1.0] * 180, 0, 0, 0, 0.0),
             flaser([2.0] * 180, 0.2, 0, 0.1, 0.2), flaser([1.5] * 180, 0.1, 0, 0.05, 0.1),  # logged late
             "FLASER 180 1.0 2.0\n", flaser([81.83] * 181, 0.3, 0, 0.1, 0.3)]
    path.write_bytes(bz2.compress("".join(lines).encode()))
    assert is_carmen(path) and not is_carmen(tmp_path / "x.mcap")
    source = CarmenSource(path, stamp="logger")
    frames = list(source)
    assert [f.stamp_ns for f in frames] == [0, 100_000_000, 200_000_000, 300_000_000]
    assert [f.stamp_ns for f in CarmenSource(path)][0] == 1000 * 10**9  # the ipc timestamp by default
    assert frames[1].data.ranges[0] == pytest.approx(1.5)
    assert frames[0].data.angle_min == pytest.approx(-np.pi / 2)
    assert frames[0].data.angle_increment == pytest.approx(np.pi / 180)
    assert frames[3].data.angle_increment == pytest.approx(np.pi / 180) and not frames[3].data.valid.any()
    np.testing.assert_allclose(frames[2].wheel_odometry[0].T_odom_base[:2, 3], [0.2, 0.0])
    assert source.stats.malformed_lines == [6]


def test_simulated_corridor_laser_drift(tmp_path: Path) -> None:
    cfg = SimulationConfig(world="corridor", duration_s=30.0, seed=0)
    for name in ("lidar", "imu"):
        getattr(cfg, name).enabled = False
    cfg.laser.enabled = True
    log = tmp_path / "corridor.mcap"
    simulate(cfg, log)
    metrics = run(log, SlamkitConfig(), tmp_path / "runs").metrics
    odometry = metrics["accuracy"]["odometry"]
    assert metrics["frames"] == 300 and odometry["truth_distance_m"] > 30
    assert odometry["drift_percent"] < 1.0  # measured 0.29%


@pytest.mark.realdata
def test_intel_lab_scan_matching_beats_wheel_odometry() -> None:
    raw = shared_file("laser-2d/intel.clf.bz2")
    reference_stamps, reference = read_corrected_poses(shared_file("laser-2d/intel-corrected.log.gz"), "logger")
    odometry = LaserOdometry(LaserMatcherConfig())
    stamps, matched, wheel = [], [], []
    for frame in CarmenSource(raw, stamp="logger"):  # the corrected log is stamped with the raw log's logger time
        step = odometry.step(frame)
        stamps.append(step.stamp_ns)
        matched.append(step.T_odom_base[:2, 3])
        wheel.append(frame.wheel_odometry[0].T_odom_base[:2, 3])
    assert len(stamps) == 13631
    ours, theirs = associate(np.array(stamps), reference_stamps, 20_000_000)
    assert len(theirs) == 910
    scan_ate = aligned_ate_rmse(np.array(matched)[ours], reference[theirs, :2])
    wheel_ate = aligned_ate_rmse(np.array(wheel)[ours], reference[theirs, :2])
    print(f"Intel lab ATE against the corrected log: scan matching {scan_ate:.3f} m, wheel odometry {wheel_ate:.3f} m")
    # The ATE is chaotic in the last bits: 1.05 m with numpy's AVX-512 kernels, 0.37 m without them
    # (NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL"), 0.34-1.29 m (median 0.47) over eight runs with the ranges
    # perturbed by 1e-6 of themselves; 24.0 m for the wheels. The bound holds for all of them.
    assert scan_ate < 1.5 and scan_ate < wheel_ate / 10


def test_unusual_scans_run_with_warnings_not_errors(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A laser of 1,080 beams and one of 90, and a scan with every range invalid, in CARMEN logs
    through both estimators: the runs complete, the empty scan rides on its prediction (counted)."""
    from tests.features.test_scan2d import ray_cast

    for beams in (1080, 90):
        angles = -np.pi / 2 + np.arange(beams) * np.pi / beams
        lines = [flaser(list(ray_cast(angles)), 0.0, 0.0, 0.0, 0.2 * k) for k in range(20)]
        lines[7] = flaser([81.83] * beams, 0.0, 0.0, 0.0, 1.4)  # no return at all
        log = tmp_path / f"room{beams}.clf"
        log.write_text("".join(lines))
        for backend in ("ekf", "graph"):
            with caplog.at_level("WARNING"):
                result = run(log, load_config(None, [], backend=backend), tmp_path / "runs")
            assert result.exit_code == 0 and result.metrics["frames"] == 20
            assert result.metrics["odometry"]["unmatched_scans"] == 1
            assert f"a FLASER of {beams} beams" in caplog.text and "a map needs a scan of 10 first" in caplog.text
            caplog.clear()
    # Fuzz case 3995 of 10,000: the first scan with every return invalid left no map to match the next against.
    lines = [flaser(list(ray_cast(angles)), 0.0, 0.0, 0.0, 0.2 * k) for k in range(5)]
    lines[0] = flaser([81.83] * len(angles), 0.0, 0.0, 0.0, 0.0)
    log = tmp_path / "blind-start.clf"
    log.write_text("".join(lines))
    result = run(log, load_config(None, [], backend="graph"), tmp_path / "runs")
    assert result.exit_code == 0 and result.metrics["frames"] == 5 and result.metrics["odometry"]["unmatched_scans"] == 1
