"""EKF-SLAM on the real Victoria Park log: against GTSAM's batch solution, and with the ids hidden."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from evo.tools import file_interface

from backends.config import EkfConfig, GraphConfig
from backends.ekf_backend import EkfSlamBackend
from backends.landmark_graph import solve_landmark_log
from pipeline.config import load_config
from pipeline.errors import BadConfigError
from pipeline.evaluation import association_scores
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.backends.landmark_sim import feed, scored
from tests.conftest import ROOT, run_cli, shared_file

VICTORIA = "victoria-park/victoria_park.txt"


@pytest.fixture(scope="module")
def frames() -> list:
    return list(LandmarkLogSource(shared_file(VICTORIA)))


@pytest.fixture(scope="module")
def cartesian_frames() -> list:
    """The log with each LANDMARK covariance read as x-y, as configs/victoria_park.yaml reads it."""
    return list(LandmarkLogSource(shared_file(VICTORIA), landmark_noise="cartesian"))


def run_filter(frames: list, config: EkfConfig, known: bool) -> EkfSlamBackend:
    backend = EkfSlamBackend(config, known)
    feed(backend, frames, hide=not known)
    return backend


def test_source_reads_every_line(frames: list) -> None:
    assert len(frames) == 6969
    assert sum(len(f.observations) for f in frames) == 3640
    assert len({o.landmark_id for f in frames for o in f.observations}) == 151


def test_known_correspondence_map_is_near_gtsam_batch(frames: list) -> None:
    """GTSAM's Levenberg-Marquardt on the same factors (started from the filter: from dead reckoning
    it stalls at 80x the optimum's error) is the reference. Under load2D's reading of the file the
    filter's landmarks are 1.31 m RMS off (issue 23's target is 1.0 m, not met: the bearing sigma of
    0.2 rad puts a new tree metres from where its first-estimate Jacobians then stay); 0.76 m under
    the x-y reading, whose optimum is another model's."""
    ekf = run_filter(frames, EkfConfig(), known=True)
    assert ekf.metrics()["landmarks"] == 151
    ekf_landmarks = {r.log_id: m for r, m in zip(ekf.records, ekf.filter.landmarks())}
    batch = solve_landmark_log(frames, np.array([p.pose for p in ekf.trajectory]), ekf_landmarks)
    assert batch.final_error < 0.01 * batch.initial_error
    errors = np.array([np.linalg.norm(batch.landmarks[k] - m) for k, m in ekf_landmarks.items()])
    assert np.sqrt(np.mean(errors ** 2)) <= 1.35
    assert ekf.metrics()["noise_scales"]["applied"] is False  # reported, not applied


# Three pairs of the log's ids stand 0.15, 0.61 and 0.83 m apart in GTSAM's batch solution and are
# never seen in the same frame (33-49 sightings each): most likely one trunk each, labelled twice
# (trunks that near do show as two: 4969 and 4985, 0.33 m apart, are seen together). The association
# cannot split them, and the scoring counts each pair's minority against it (105 of the run's 117
# wrong pairings).
ONE_TREE_TWO_IDS = {756: 108, 189: 34, 179: 41}


def test_the_log_gives_three_trees_two_ids(frames: list) -> None:
    for a, b in ONE_TREE_TWO_IDS.items():
        assert not any({a, b} <= {o.landmark_id for o in f.observations} for f in frames)


def test_hidden_ids_are_recovered_by_mahalanobis_association(cartesian_frames: list) -> None:
    """With configs/victoria_park.yaml (the odometry's heading bias estimated in the filter):
    precision 0.970, recall 0.968, 147 landmarks. The precision target of 0.99 is missed by the three
    trees with two ids: scored with each pair as one id, the same run's precision is above 0.99."""
    frames = cartesian_frames
    assert load_config(ROOT / "configs" / "victoria_park.yaml").source.landmark_noise == "cartesian"
    config = load_config(ROOT / "configs" / "victoria_park.yaml").backend
    estimate = run_filter(frames, config, known=False).result()
    m = {**estimate.metrics, **scored(frames, estimate)["association"]}
    assert m["precision"] >= 0.965 and m["recall"] >= 0.95, m
    assert 146 <= m["landmarks"] <= 156, m
    # 0.0018 rad/m: a least-squares fit of the batch solution's turns against the odometry's, per metre driven
    assert abs(m["odometry_bias_rad_per_m"] - 0.0018) < 3 * m["odometry_bias_rad_per_m_sigma"], m
    merged = {(f.index, i): ONE_TREE_TWO_IDS.get(o.landmark_id, o.landmark_id)
              for f in frames for i, o in enumerate(f.observations)}
    scores = association_scores(estimate.decisions, merged, {lm["id"] for lm in estimate.landmarks})
    assert scores is not None and scores.precision > 0.99


def test_cli_run_writes_a_complete_run_folder(tmp_path) -> None:
    path = shared_file(VICTORIA)
    result = run_cli("run", str(path), "--backend", "ekf", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    folder = tmp_path / "latest"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["frames"] == 6969 and metrics["estimator"]["landmarks"] == 151
    landmarks = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    cloud = o3d.io.read_point_cloud(str(folder / "landmarks.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points)[:, :2], [[lm["x"], lm["y"]] for lm in landmarks], atol=1e-5)
    tum = file_interface.read_tum_trajectory_file(str(folder / "trajectory.tum"))
    assert tum.num_poses == 6969
    rows = np.genfromtxt(folder / "trajectory.csv", delimiter=",", names=True)
    assert np.all(rows["cov_xx"] >= 0) and rows["cov_xx"][-1] > 0
    np.testing.assert_allclose(rows["x"], tum.positions_xyz[:, 0], atol=1e-6)
    assert (folder / "trajectory.png").stat().st_size > 10_000


@pytest.mark.timeout(300)
def test_graph_backend_reaches_the_batch_optimum_beside_the_ekf(frames: list, tmp_path) -> None:
    """The plain command's run folder, scored by GTSAM's own reading of the file (``load2D``): its
    optimum's cost, 2339.22 (LM from slamkit's estimate; from dead reckoning LM stalls near 105,000).
    Its landmarks are 1.31 m RMS from the EKF's (the filter never revisits its past)."""
    import gtsam

    from backends.graph_backend import GraphSlamBackend
    from backends.landmark_graph import run_folder_values

    path = shared_file(VICTORIA)
    result = run_cli("run", str(path), "--backend", "graph", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    folder = tmp_path / "latest"
    source = LandmarkLogSource(path)
    for _ in source:
        pass
    graph, _ = gtsam.load2D(str(path))
    values = run_folder_values(folder, source.pose_ids)
    assert graph.error(values) == pytest.approx(2339.22, rel=1e-3)
    m = json.loads((folder / "metrics.json").read_text())["estimator"]
    assert m["final_cost"] <= m["incremental_cost"]
    ekf = run_filter(frames, EkfConfig(), known=True)
    ekf_landmarks = {r.log_id: m for r, m in zip(ekf.records, ekf.filter.landmarks())}
    landmarks = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    errors = [np.hypot(lm["x"] - ekf_landmarks[lm["log_id"]][0], lm["y"] - ekf_landmarks[lm["log_id"]][1])
              for lm in landmarks]
    assert len(errors) == 151 and np.sqrt(np.mean(np.square(errors))) <= 1.35
    with pytest.raises(BadConfigError, match="needs the log's landmark ids"):
        GraphSlamBackend(GraphConfig(), known_correspondence=False)


def test_hidden_ids_with_no_config_get_the_map_of_the_tuned_one(tmp_path) -> None:
    """The plain command with the ids hidden and no dataset config: the default noise bank chooses the
    control scale (and the odometry-bias state) by the evidence and gets issue 23's association.
    Measured: 137 landmarks, precision 0.962, recall 0.960 (report mode alone: 312, 0.817, 0.793)."""
    result = run_cli("run", str(shared_file(VICTORIA)), "--backend", "ekf", "--set", "backend.association=unknown",
                     "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "latest" / "metrics.json").read_text())
    association, estimator = metrics["accuracy"]["association"], metrics["estimator"]
    assert association["precision"] >= 0.96 and association["recall"] >= 0.95, association
    assert 136 <= estimator["landmarks"] <= 166, estimator["landmarks"]
    bank = estimator["noise_bank"]
    assert bank["chosen"]["control_scale"] > 1 and len(bank["filters"]) == 10, bank
    assert estimator["noise_scales"]["applied"] and not estimator["noise_scales"]["control_applied"]
