"""The lean LiDAR profile: KISS-ICP's own poses, in slamkit's run, surviving a checkpoint."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.odometry.config import OdometryConfig
from pipeline.odometry.lean import LeanKissOdometry
from pipeline.odometry.peer import plain_kiss_icp
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from tests.conftest import ROOT, run_cli


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = tmp_path_factory.mktemp("lean") / "city.mcap"
    config = SimulationConfig(world="city", duration_s=1.5)
    config.lidar.beams = 32
    simulate(config, log)
    return log


def test_its_poses_are_kiss_icps_own(city: Path) -> None:
    frames = list(McapSource(city, SourceConfig()))
    odometry = LeanKissOdometry(OdometryConfig())
    poses = np.stack([odometry.step(f).T_odom_base for f in frames])
    np.testing.assert_allclose(poses, plain_kiss_icp(frames), atol=1e-9)
    assert np.linalg.norm(poses[-1][:3, 3]) > 5.0  # it moved: the comparison is not of identities


def test_a_checkpointed_odometry_goes_on_as_the_uninterrupted_one(city: Path) -> None:
    frames = list(McapSource(city, SourceConfig()))
    whole = LeanKissOdometry(OdometryConfig())
    expected = [whole.step(f).T_odom_base for f in frames]
    first = LeanKissOdometry(OdometryConfig())
    half = len(frames) // 2
    for f in frames[:half]:
        first.step(f)
    resumed: LeanKissOdometry = pickle.loads(pickle.dumps(first))
    np.testing.assert_allclose([resumed.step(f).T_odom_base for f in frames[half:]], expected[half:], atol=1e-6)


def test_the_run_takes_it_with_no_estimator_only(city: Path, tmp_path: Path) -> None:
    done = run_cli("run", str(city), "--backend", "none", "--set", "odometry.profile=lean", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert len(np.loadtxt(tmp_path / "latest" / "trajectory.tum", ndmin=2)) == 15
    refused = run_cli("run", str(city), "--backend", "ekf", "--set", "odometry.profile=lean", "--out", str(tmp_path))
    assert refused.returncode == 2 and "--backend none" in refused.stderr, refused.stderr


def test_the_lidar_odometry_loads_no_scipy_before_its_first_frame() -> None:
    """Both profiles' modules, the MCAP reader and the truth's interpolation stay off scipy (a fifth of
    a second at every start: scipy.spatial and scipy.special); the robust one's k-d trees are pykdtree's."""
    code = ("import sys; import cli, pipeline.runner, pipeline.odometry.lean, pipeline.odometry.kiss, "
            "pipeline.sources.mcap_source; "
            "import numpy as np; from pipeline.geometry import interpolate_pose, pose_from_translation_quat; "
            "interpolate_pose(np.eye(4), pose_from_translation_quat(np.ones(3), np.array([0.9, 0.1, 0.2, 0.3])), 0.5); "
            "print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert done.stdout.strip() == "[]", done.stdout
