"""2D laser SLAM on simulated logs with exact truth: the pose graph closes the corridor's loop (and
holds against injected false closures), EKF-SLAM maps the corridor's corners; and the graph on
the start of the real Intel log."""

from __future__ import annotations

import itertools
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backends.config import GraphConfig
from backends.laser_graph import LaserGraphBackend, ScanMatch
from pipeline.config import load_config
from pipeline.evaluation import aligned_ate_rmse, evaluate
from pipeline.geometry import planar_from_pose
from pipeline.odometry.config import LaserMatcherConfig
from pipeline.odometry.laser import LaserOdometry
from pipeline.relations import relation_errors, sample_relations
from pipeline.runner import RunResult, run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources.carmen import CarmenSource, corrected_reference
from pipeline.types import EstimatorInput
from tests.conftest import shared_file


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


def test_ekf_slam_maps_the_corridor_corners_round_the_loop(tmp_path: Path) -> None:
    log = corridor_log(tmp_path, 110.0, None, 10.0)  # 132 m at 1.2 m/s: once round and past the start
    config = load_config(None, ["source.primary_topic=/scan", "mapping.enabled=false"], backend="ekf")
    result = run(log, config, out_root=tmp_path / "runs")
    accuracy = result.metrics["accuracy"]
    association, consistency = accuracy["association"], accuracy["consistency"]
    print(association, consistency)
    assert association["precision"] >= 0.95 and association["recall"] >= 0.9  # measured 0.989 and 0.985
    assert consistency["nees_in_95_band"] >= 0.9  # measured 0.958
    assert result.metrics["estimator"]["confirmed_landmarks"] >= 5
    assert accuracy["estimate"]["ratio_to_odometry"] < 1.0
    assert (result.folder / "landmarks.csv").exists()


@pytest.mark.realdata
def test_the_graph_beats_scan_matching_on_the_start_of_the_intel_log() -> None:
    """The first 3,000 scans of the raw Intel log (the lab's loop is closed in them), scored with
    relations sampled from the corrected log."""
    raw = shared_file("laser-2d/intel.clf.bz2")
    stamps, reference = corrected_reference(raw, shared_file("laser-2d/intel-corrected.log.gz"))
    odometry, backend = LaserOdometry(LaserMatcherConfig()), LaserGraphBackend(GraphConfig())
    steps = []
    for frame in itertools.islice(CarmenSource(raw), 3000):
        step = odometry.step(frame)
        backend.step(EstimatorInput(step.index, step.stamp_ns, step, (), odometry.last_points_base))
        steps.append(step)
    ours = np.array([s.stamp_ns for s in steps])
    inside = stamps <= ours[-1]
    relations = sample_relations(stamps[inside], reference[inside])
    scan_matching = relation_errors(ours, np.array([planar_from_pose(s.T_odom_base) for s in steps]), relations)
    graph = relation_errors(ours, np.array([r.pose for r in backend.trajectory]), relations)
    print(f"{len(relations)} relations: scan matching {scan_matching['translation_mean_m']:.3f} m "
          f"{scan_matching['rotation_mean_deg']:.2f} deg, graph {graph['translation_mean_m']:.3f} m "
          f"{graph['rotation_mean_deg']:.2f} deg, {len(backend.matches)} matches")
    assert sum(m.loop for m in backend.matches) >= 50
    assert graph["translation_mean_m"] < 0.8 * scan_matching["translation_mean_m"]  # measured 0.060 and 0.084 m
    assert graph["rotation_mean_deg"] < scan_matching["rotation_mean_deg"]  # measured 0.41 and 0.53 deg
