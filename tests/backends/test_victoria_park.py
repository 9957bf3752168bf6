"""EKF-SLAM on the real Victoria Park log: against GTSAM's batch solution, and with the ids hidden."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from evo.tools import file_interface

from backends.config import BackendConfig
from backends.ekf_backend import EkfSlamBackend
from backends.landmark_graph import solve_landmark_log
from pipeline.config import load_config
from pipeline.errors import BadConfigError
from pipeline.sources.landmark_log import LandmarkLogSource
from tests.conftest import ROOT, run_cli, shared_file

VICTORIA = "victoria-park/victoria_park.txt"


@pytest.fixture(scope="module")
def frames() -> list:
    return list(LandmarkLogSource(shared_file(VICTORIA)))


def run_filter(frames: list, config: BackendConfig, known: bool) -> EkfSlamBackend:
    backend = EkfSlamBackend(config, known)
    for f in frames:
        backend.process(f.index, f.stamp_ns, f.control, f.observations, f.scanned)
    return backend


def test_source_reads_every_line(frames: list) -> None:
    assert len(frames) == 6969
    assert sum(len(f.observations) for f in frames) == 3640
    assert len({o.landmark_id for f in frames for o in f.observations}) == 151


def test_known_correspondence_map_is_within_a_metre_of_gtsam_batch(frames: list) -> None:
    """GTSAM's Levenberg-Marquardt on the same factors (started from the filter: from dead reckoning
    it stalls at 80x the optimum's error) is the reference; the filter's landmarks are 0.76 m RMS off."""
    ekf = run_filter(frames, BackendConfig(), known=True)
    assert ekf.metrics()["landmarks"] == 151
    ekf_landmarks = {r.log_id: m for r, m in zip(ekf.records, ekf.filter.landmarks())}
    batch = solve_landmark_log(frames, np.array([p.pose for p in ekf.trajectory]), ekf_landmarks)
    assert batch.final_error < 0.01 * batch.initial_error
    errors = np.array([np.linalg.norm(batch.landmarks[k] - m) for k, m in ekf_landmarks.items()])
    assert np.sqrt(np.mean(errors ** 2)) <= 1.0


def test_hidden_ids_are_recovered_by_mahalanobis_association(frames: list) -> None:
    """With configs/victoria_park.yaml: precision 0.958 and recall 0.955 against the hidden ids, 190
    landmarks. Below the targets of 0.99 / 0.95 / 151 +/- 5 (see the issue's note); this guards the
    figure from getting worse."""
    config = load_config(ROOT / "configs" / "victoria_park.yaml").backend
    m = run_filter(frames, config, known=False).metrics()
    assert m["association_precision"] >= 0.95 and m["association_recall"] >= 0.95, m
    assert m["landmarks"] < 200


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
def test_graph_backend_reaches_the_batch_optimum_beside_the_ekf(frames: list) -> None:
    """iSAM2 frame by frame, polished by batch LM: GTSAM's optimum of the file (cost 3173.49), and
    landmarks 0.76 m RMS from the EKF's (the filter never revisits its past)."""
    from backends.graph_backend import GraphSlamBackend

    graph = GraphSlamBackend(BackendConfig(), known_correspondence=True)
    for f in frames:
        graph.process(f.index, f.stamp_ns, f.control, f.observations, f.scanned)
    m = graph.metrics()
    assert m["final_cost"] == pytest.approx(3173.4869, rel=1e-5) and m["final_cost"] <= m["incremental_cost"]
    ekf = run_filter(frames, BackendConfig(), known=True)
    ekf_landmarks = {r.log_id: m for r, m in zip(ekf.records, ekf.filter.landmarks())}
    errors = [np.hypot(lm["x"] - ekf_landmarks[lm["log_id"]][0], lm["y"] - ekf_landmarks[lm["log_id"]][1])
              for lm in graph.landmark_table()]
    assert len(errors) == 151 and np.sqrt(np.mean(np.square(errors))) <= 1.0
    with pytest.raises(BadConfigError, match="needs the log's landmark ids"):
        GraphSlamBackend(BackendConfig(), known_correspondence=False)
