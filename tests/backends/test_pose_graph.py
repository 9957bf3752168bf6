"""Pose graphs through GTSAM: the same optimum as GTSAM run directly, the toy graph's given optimum,
files written back readable, clear errors."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from backends.pose_graph import load_graph, marginal_covariances, optimize, write_graph
from pipeline.errors import BadLogError
from pipeline.g2o import write_planar_graph, write_se3_graph
from pipeline.geometry import planar_from_pose
from pipeline.types import LandmarkObservation, OdometryStep
from tests.conftest import T0, planar_pose, run_cli, shared_file


def bare_gtsam_cost(path: Path, is3d: bool) -> float:
    graph, initial = gtsam.readG2o(str(path), is3d)
    first = min(initial.keys())
    prior = (gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)) if is3d
             else gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    graph.add(prior)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    return graph.error(gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize())


@pytest.mark.parametrize("name,is3d", [("posegraphs/intel.g2o", False), ("posegraphs/manhattan.g2o", False),
                                       ("posegraphs/pose3example-grid.txt", True)])
def test_final_cost_equals_gtsam_run_directly(name: str, is3d: bool) -> None:
    path = shared_file(name)
    solution = optimize(load_graph(path))
    assert solution.final_error == pytest.approx(bare_gtsam_cost(path, is3d), rel=1e-9)
    assert solution.final_error < 0.5 * solution.initial_error


def test_toy_graph_reaches_its_given_optimum(tmp_path: Path) -> None:
    """GTSAM's file of the optimum was written by an older GTSAM: today's (ours and GTSAM's run
    directly agree) lies within 3 mm of it and has no higher cost."""
    graph = load_graph(shared_file("posegraphs/noisyToyGraph.txt"))
    solved = optimize(graph, tolerance=1e-12).values
    _, reference = gtsam.readG2o(str(shared_file("posegraphs/optimizedNoisyToyGraph.txt")), False)
    for key in reference.keys():
        a, b = solved.atPose2(key), reference.atPose2(key)
        assert np.allclose([a.x(), a.y(), a.theta()], [b.x(), b.y(), b.theta()], atol=3e-3)
    assert graph.graph.error(solved) <= graph.graph.error(reference) + 1e-9


def test_written_graph_reads_back_and_isam2_agrees(tmp_path: Path) -> None:
    graph = load_graph(shared_file("posegraphs/intel.g2o"))
    batch = optimize(graph)
    write_graph(tmp_path / "out.g2o", graph, batch.values)
    again = load_graph(tmp_path / "out.g2o")
    # GTSAM's writer rounds: the re-read graph's cost at the written values is the solution's to 1e-4
    assert again.initial.size() == 1728 and again.graph.error(again.initial) == pytest.approx(batch.final_error, rel=1e-4)
    incremental = optimize(graph, "isam2")
    assert incremental.final_error == pytest.approx(batch.final_error, rel=1e-3)
    covariances = marginal_covariances(graph, batch.values)
    assert len(covariances) == 1728 and all(np.linalg.eigvalsh(c)[0] > 0 for c in covariances.values())


def test_toro_graph_is_read() -> None:
    graph = load_graph(shared_file("posegraphs/w100.graph"))
    assert graph.file_format == "toro" and graph.initial.size() == 100
    assert optimize(graph).final_error < 1.0


def test_cli_prints_costs_and_bad_files_are_clear(tmp_path: Path) -> None:
    result = run_cli("optimize", str(shared_file("posegraphs/pose2example.txt")), "--out", str(tmp_path / "r.g2o"))
    assert result.returncode == 0, result.stderr
    assert "cost before" in result.stdout and "g2o's chi2 is twice this" in result.stdout
    (tmp_path / "bad.txt").write_text("POINT 1 2 3\n")
    with pytest.raises(BadLogError, match="not a g2o or TORO pose graph"):
        load_graph(tmp_path / "bad.txt")
    bad = run_cli("optimize", str(tmp_path / "bad.txt"), "--out", str(tmp_path / "x.g2o"))
    assert bad.returncode == 3 and "Traceback" not in bad.stderr


@pytest.mark.parametrize("name,kernel", [("posegraphs/intel.g2o", "huber"), ("posegraphs/manhattan.g2o", "none"),
                                         ("posegraphs/smallGrid3D.g2o", "tukey")])
def test_a_written_graph_reads_back_at_the_solvers_cost(name: str, kernel: str, tmp_path: Path) -> None:
    """Full precision and every kernel. Through GTSAM's own writer (six significant digits), re-read
    solved costs were intel 22.50212 -> 22.50238 and manhattan 1774.5 -> 5.2e12; it refused robust models."""
    graph = load_graph(shared_file(name), kernel)  # type: ignore[arg-type]
    solution = optimize(graph)
    write_graph(tmp_path / "solved.g2o", graph, solution.values)
    again = load_graph(tmp_path / "solved.g2o", kernel)  # type: ignore[arg-type]
    assert again.graph.error(again.initial) == pytest.approx(solution.final_error, rel=1e-9)
    result = run_cli("optimize", str(shared_file(name)), "--kernel", kernel, "--out", str(tmp_path / "cli.g2o"))
    assert result.returncode == 0, result.stderr


def test_an_empty_graph_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty.g2o").touch()
    result = run_cli("optimize", str(tmp_path / "empty.g2o"), "--out", str(tmp_path / "x.g2o"))
    assert result.returncode == 3 and "the file is empty" in result.stderr and "Traceback" not in result.stderr


def _landmark_world(seed: int = 0) -> tuple[np.ndarray, list[OdometryStep], list, dict[int, np.ndarray]]:
    """A noisy drive once round a circle past 12 landmarks: poses, steps, observations, landmark guesses."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    truth = [planar_pose(10 * np.cos(a), 10 * np.sin(a), a + np.pi / 2, z=0.1 * np.sin(a)) for a in angles]
    centres = {j: np.array([14 * np.cos(b), 14 * np.sin(b)]) for j, b in enumerate(np.linspace(0, 2 * np.pi, 12,
                                                                                                    endpoint=False))}
    covariance = np.diag([0.05, 0.05, 0.01, 0.001, 0.001, 0.002]) ** 2
    steps, poses = [], [truth[0]]
    for k, T in enumerate(truth):
        delta = np.linalg.inv(truth[k - 1]) @ T if k else np.eye(4)
        noisy = delta @ planar_pose(*rng.normal(0, [0.05, 0.05, 0.002]))
        steps.append(OdometryStep(k, T0 + k * 10**8, poses[-1] @ noisy if k else np.eye(4), noisy, covariance))
        if k:
            poses.append(poses[-1] @ noisy)
    observations = []
    for k, T in enumerate(truth):
        for j, c in centres.items():
            body = np.linalg.inv(T) @ np.array([*c, T[2, 3], 1.0])
            if np.hypot(*body[:2]) < 9:
                observations.append((k, j, LandmarkObservation(body[:2] + rng.normal(0, 0.1, 2), np.eye(2) * 0.01)))
    guesses = {j: c + rng.normal(0, 0.5, 2) for j, c in centres.items()}
    return np.stack(poses), steps, observations, guesses


@pytest.mark.parametrize("is3d", [False, True], ids=["planar", "3d"])
def test_landmarks_are_in_the_graph_and_read_back_at_the_solvers_cost(is3d: bool, tmp_path: Path) -> None:
    """A run's pose_graph.g2o with landmarks (EDGE_SE2_XY, which GTSAM's reader passes over, or
    EDGE_SE3_TRACKXYZ): every observation is a factor, and the solved graph re-reads at its cost."""
    poses, steps, observations, guesses = _landmark_world()
    path = tmp_path / "run.g2o"
    if is3d:
        write_se3_graph(path, poses, steps, observations=observations, landmarks=guesses)
    else:
        write_planar_graph(path, np.array([planar_from_pose(T) for T in poses]), steps, observations, guesses)
    graph = load_graph(path)
    assert graph.landmarks == 12 and graph.graph.size() == len(steps) - 1 + len(observations) + 1  # + the gauge
    solution = optimize(graph)
    assert solution.final_error < 0.5 * solution.initial_error
    write_graph(tmp_path / "solved.g2o", graph, solution.values)
    again = load_graph(tmp_path / "solved.g2o")
    assert again.graph.error(again.initial) == pytest.approx(solution.final_error, rel=1e-9)
    assert optimize(graph, "isam2").final_error == pytest.approx(solution.final_error, rel=0.05)  # one pass, not converged
    assert len(marginal_covariances(graph, solution.values)) == len(poses)  # the poses' only
