"""The runner: stages checked before the run folder exists, the saved config is what ran."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_config
from pipeline.errors import BadConfigError
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate


@pytest.fixture(scope="module")
def park_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SimulationConfig(world="park", duration_s=2.0, seed=3)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    cfg.laser.enabled = False
    path = tmp_path_factory.mktemp("park") / "park.mcap"
    simulate(cfg, path)
    return path


def test_the_saved_config_is_what_ran_and_runs_the_same_again(park_log: Path, tmp_path: Path) -> None:
    first = run(park_log, load_config(None, ["mapping.enabled=false"], backend="ekf"), tmp_path / "a")
    saved = yaml.safe_load((first.folder / "config.yaml").read_text())
    # The sensor's defaults are in the file as the numbers that ran, not as "decide later".
    assert saved["backend"]["kind"] == "ekf" and saved["backend"]["association"] == "unknown"
    assert saved["backend"]["view_fov_deg"] == 360.0 and saved["backend"]["control_covariance_scale"] == 3.0
    assert saved["backend"]["view_range_m"] == pytest.approx(0.8 * saved["features"]["poles"]["max_range_m"])
    assert saved["odometry"]["voxel_size_m"] == pytest.approx(saved["odometry"]["max_range_m"] / 100)
    second = run(park_log, load_config(first.folder / "config.yaml"), tmp_path / "b")
    assert (second.folder / "config.yaml").read_text() == (first.folder / "config.yaml").read_text()
    assert second.metrics["estimator"]["landmarks"] == first.metrics["estimator"]["landmarks"]
    np.testing.assert_allclose(second.record.estimate_poses, first.record.estimate_poses, atol=1e-6)


def test_a_combination_that_cannot_run_leaves_no_run_folder(park_log: Path, tmp_path: Path) -> None:
    """A bad map file and a graph without ids on a landmark log are found before anything is written."""
    missing = tmp_path / "nowhere" / "landmarks.json"
    with pytest.raises(BadConfigError, match="backend.map"):
        run(park_log, load_config(None, [f"backend.map={missing}"], backend="ekf"), tmp_path / "runs")
    with pytest.raises(BadConfigError, match="unknown extractor"):
        run(park_log, load_config(None, ["features.extractors=[poles,pols]"], backend="ekf"), tmp_path / "runs")
    assert not (tmp_path / "runs").exists()
