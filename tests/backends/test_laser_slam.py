"""2D laser SLAM on simulated logs with exact truth: the pose graph closes the corridor's loop (and
holds against injected false closures), EKF-SLAM maps the corridor's corners."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from backends.laser_graph import LaserGraphBackend, ScanMatch
from pipeline.config import load_config
from pipeline.evaluation import aligned_ate_rmse, evaluate
from pipeline.runner import RunResult, run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate


def corridor_log(folder: Path, duration_s: float, speed_mps: float | None, rate_hz: float) -> Path:
    cfg = SimulationConfig(world="corridor", duration_s=duration_s, seed=0)
    for name in ("lidar", "imu"):
        getattr(cfg, name).enabled = False
    cfg.laser.enabled, cfg.laser.rate_hz, cfg.motion.speed_mps = True, rate_hz, speed_mps
    log = folder / "corridor.mcap"
    simulate(cfg, log)
    return log


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    """Once round the 120 m ring corridor at 3 m/s and back past the start."""
    folder = tmp_path_factory.mktemp("corridor-loop")
    log = corridor_log(folder, 50.0, 3.0, 5.0)
    return run(log, load_config(None, ["source.primary_topic=/scan"], backend="graph"), out_root=folder / "runs")


def test_the_graph_closes_the_loop(loop_run: RunResult) -> None:
    folder, metrics = loop_run.folder, loop_run.metrics["estimator"]
    assert metrics["loop_closures"] >= 5 and metrics["submaps"] >= 5
    estimate = evaluate(folder / "trajectory.tum", folder / "ground_truth.tum")["ape_m"]["rmse"]
    odometry = evaluate(folder / "odometry.tum", folder / "ground_truth.tum")["ape_m"]["rmse"]
    print(f"corridor loop ATE: graph {estimate:.3f} m, odometry {odometry:.3f} m")
    assert estimate <= 0.3 * odometry  # measured 0.015 and 0.102 m
    graph, _ = gtsam.readG2o(str(folder / "pose_graph.g2o"), False)  # the matches are in the exported graph
    assert graph.size() == metrics["frames"] - 1 + metrics["matches"] + metrics["loop_closures"]
    assert (folder / "occupancy.pgm").exists() and (folder / "occupancy.yaml").exists()


def _ate(backend: LaserGraphBackend, truth: list[tuple[int, np.ndarray]]) -> float:
    true = dict(truth)
    records = [r for r in backend.trajectory if r.stamp_ns in true]
    return aligned_ate_rmse(np.array([r.pose[:2] for r in records]), np.array([true[r.stamp_ns][:2, 3] for r in records]))


def test_ten_percent_false_closures_do_not_wreck_the_map(loop_run: RunResult) -> None:
    backend = loop_run.estimator
    assert isinstance(backend, LaserGraphBackend)
    clean = _ate(backend, loop_run.truth)
    true_closures = [m for m in backend.matches if m.loop]
    rng = np.random.default_rng(0)
    nodes = len(backend.node_frames)
    wrong = []
    for _ in range(int(np.ceil(0.1 * len(true_closures)))):
        old, new = sorted(rng.choice(nodes, 2, replace=False))
        # a look-alike stretch of corridor: a plausible pose, as confident as the true closures
        pose = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)])
        wrong.append(ScanMatch(int(old), int(new), pose, true_closures[0].covariance, 0.9, True))
    backend.add_matches(wrong)
    corrupted = _ate(backend, loop_run.truth)
    print(f"ATE with {len(wrong)} false closures among {len(true_closures)}: {corrupted:.4f} m (clean {clean:.4f} m)")
    assert corrupted <= 1.2 * clean


def test_ekf_slam_maps_the_corridor_corners(tmp_path: Path) -> None:
    log = corridor_log(tmp_path, 30.0, None, 10.0)
    config = load_config(None, ["source.primary_topic=/scan", "mapping.enabled=false"], backend="ekf")
    result = run(log, config, out_root=tmp_path / "runs")
    accuracy = result.metrics["accuracy"]
    association, consistency = accuracy["association"], accuracy["consistency"]
    print(association, consistency)
    assert association["precision"] >= 0.95 and association["recall"] >= 0.9  # measured 1.000 and 1.000
    assert consistency["nees_in_95_band"] >= 0.9  # measured 0.95
    assert result.metrics["estimator"]["confirmed_landmarks"] >= 5
    assert accuracy["estimate"]["ratio_to_odometry"] < 1.0
    assert (result.folder / "landmarks.csv").exists()
