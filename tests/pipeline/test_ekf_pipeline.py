"""EKF-SLAM through the whole pipeline on a simulated park: KISS-ICP controls, trunk observations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backends.pose_graph import load_graph
from pipeline.config import load_config
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate


@pytest.mark.timeout(400)
def test_park_ekf_is_consistent_and_beats_odometry(tmp_path: Path) -> None:
    """Measured on these 8 s: NEES in band 93.75%, mean 0.66 (the filter errs on the safe side), error
    ratio 0.041, with the poses at each sweep's last point (at the stamp, as until 2026-12-25: 82.5% and
    0.029; docs/odometry.md, "Where the poses are reported")."""
    cfg = SimulationConfig(world="park", duration_s=8.0, seed=0)
    cfg.laser.enabled = False
    simulate(cfg, tmp_path / "park.mcap")
    result = run(tmp_path / "park.mcap", load_config(backend="ekf"), tmp_path / "runs")
    metrics = json.loads((result.folder / "metrics.json").read_text())
    e, a = metrics["estimator"], metrics["accuracy"]
    assert e["association"] == "maximum_likelihood"
    assert a["consistency"]["nees_in_95_band"] >= 0.9 and 0.3 < a["consistency"]["nees_mean"] < 3.0, a
    assert a["estimate"]["ratio_to_odometry"] <= 0.5, a
    assert a["association"]["precision"] >= 0.99 and a["association"]["recall"] >= 0.95, a
    assert a["map"]["duplicates"] <= 1 and a["map"]["spurious"] == 0, a
    landmarks = json.loads((result.folder / "landmarks.json").read_text())["landmarks"]
    assert len(landmarks) == e["landmarks"] and all(lm["signature"] > 0 for lm in landmarks)
    # The planar filter's path keeps the odometry's height and tilt: the park's ground is not flat.
    estimate, odometry = (np.loadtxt(result.folder / f"{name}.tum") for name in ("trajectory", "odometry"))
    assert np.ptp(odometry[:, 3]) > 0.02 and np.allclose(estimate[:, 3], odometry[:, 3])  # 0.041 m of height
    assert not np.allclose(estimate[:, 4:6], 0.0) and "z, roll and pitch" in e["pose_3d"]
    # The 3D pose graph holds the trees too, so `slamkit optimize` on it solves the map, not the odometry alone.
    graph = load_graph(result.folder / "pose_graph.g2o")
    assert graph.landmarks == len(landmarks) and graph.graph.size() > 3 * metrics["frames"]
