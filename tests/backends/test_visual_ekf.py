"""EKF-SLAM of a camera's 3D points: a synthetic world with exact noise (the map beats the odometry,
the filter's innovations match its covariance, the local map stays bounded), and a simulated RGB-D
walk through ``slamkit run --backend ekf`` and with a black frame in it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backends.config import EkfConfig
from backends.visual_ekf import VisualEkfBackend
from pipeline.config import load_config
from pipeline.errors import BadConfigError
from pipeline.geometry import invert_pose
from pipeline.odometry.config import VisualOdometryConfig
from pipeline.odometry.visual import VisualOdometry
from pipeline.runner import run
from pipeline.sources import open_source
from pipeline.sources.config import SourceConfig
from pipeline.types import EstimatorInput, Image, OdometryStep, PixelFormat, VisualKeyframe
from tests.pipeline.test_visual_odometry import _simulated

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
STEP_COVARIANCE = np.diag([0.01**2] * 3 + [np.radians(0.3) ** 2] * 3)


def _keyframe(k: int, T_world_base: np.ndarray, world: np.ndarray, descriptors: np.ndarray,
              rng: np.random.Generator) -> VisualKeyframe:
    """The world's points in view of a camera at the base (looking along its z), with pixel noise of
    1 px and depth noise of its stated sigma."""
    T_cam_world = invert_pose(T_world_base)
    camera = world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    pixels = camera[:, :2] / camera[:, 2:] * 500.0 + [320.0, 240.0]
    seen = np.flatnonzero((camera[:, 2] > 0.5) & (camera[:, 2] < 8.0) & (pixels[:, 0] > 0) & (pixels[:, 0] < 640)
                          & (pixels[:, 1] > 0) & (pixels[:, 1] < 480))
    depth = camera[seen, 2]
    depth_sigma = 0.002 + 0.002 * depth**2
    return VisualKeyframe(k, T_world_base, np.eye(4), K, None, seen.astype(np.int64),
                          pixels[seen] + rng.normal(0.0, 1.0, (len(seen), 2)), np.ones(len(seen)),
                          depth + rng.normal(0.0, 1.0, len(seen)) * depth_sigma, depth_sigma, world[seen],
                          descriptors[seen], cv2.NORM_HAMMING, np.zeros((len(seen), 3), np.uint8))


def _drive(known: bool, seed: int, frames: int = 200) -> tuple[VisualEkfBackend, float, float]:
    """A 10 m walk past 3,000 points, a keyframe every 5th frame; the filter and the RMS position
    errors of the odometry and of the filter."""
    rng = np.random.default_rng(seed)
    world = rng.uniform([-6, -2, -5], [6, 2, 25], (3000, 3))
    descriptors = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    config = EkfConfig(association="known" if known else "unknown", control_covariance_scale=1.0)
    config.visual.depth_sigma_scale = 1.0  # the stated depth noise is the drawn one
    ekf = VisualEkfBackend(config, known)
    T_true, T_odometry = np.eye(4), np.eye(4)
    odometry_errors, filter_errors = [], []
    for k in range(frames):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec([0.0, 0.01 * np.sin(k / 20), 0.0]).as_matrix()
        step[:3, 3] = [0.0, 0.0, 0.05]
        T_true = T_true @ step
        noise = rng.multivariate_normal(np.zeros(6), STEP_COVARIANCE)
        error = np.eye(4)
        error[:3, :3] = Rotation.from_rotvec(noise[3:]).as_matrix()
        error[:3, 3] = noise[:3]
        measured = step @ error
        T_odometry = T_odometry @ measured
        keyframe = _keyframe(k, T_true, world, descriptors, rng) if k % 5 == 0 else None
        ekf.step(EstimatorInput(k, k * 10**8, OdometryStep(k, k * 10**8, T_odometry, measured, STEP_COVARIANCE),
                                keyframe=keyframe))
        odometry_errors.append(np.linalg.norm(T_odometry[:3, 3] - T_true[:3, 3]))
        filter_errors.append(np.linalg.norm(ekf.T[:3, 3] - T_true[:3, 3]))
    return ekf, float(np.sqrt(np.mean(np.square(odometry_errors)))), float(np.sqrt(np.mean(np.square(filter_errors))))


@pytest.mark.parametrize("known", [True, False])
def test_the_map_of_points_holds_the_walk_closer_than_the_odometry_and_its_innovations_fit(known: bool) -> None:
    for seed in range(2):
        ekf, odometry_rms, filter_rms = _drive(known, seed)
        assert filter_rms < 0.5 * odometry_rms, (seed, filter_rms, odometry_rms)
        assert 2.0 < np.mean(ekf.nis) < 4.0, np.mean(ekf.nis)  # chi-square of 3 dof: mean 3
        assert len(ekf.active) <= ekf.visual.max_landmarks and ekf.retired  # bounded: the old points left the filter
        assert ekf.counts["discarded"] < 0.01 * ekf.counts["paired"]
        # The covariance stays a covariance: symmetric, positive definite.
        assert np.allclose(ekf.P, ekf.P.T) and np.linalg.eigvalsh(ekf.P).min() > 0


def test_a_camera_log_with_a_map_to_localize_on_is_refused_with_the_reason(tmp_path: Path) -> None:
    log = _simulated(tmp_path, "rgbd", 0.5, 10.0)
    with pytest.raises(BadConfigError, match="bounded local map"):
        run(log, load_config(None, ["backend.submaps.enabled=true"], backend="ekf"), tmp_path / "runs")


@pytest.fixture(scope="module")
def rgbd_walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _simulated(tmp_path_factory.mktemp("rgbd"), "rgbd", 4.0, 15.0)


def test_a_simulated_rgbd_walk_is_mapped_by_the_ekf_within_one_percent_of_its_path(rgbd_walk: Path, tmp_path: Path) -> None:
    result = run(rgbd_walk, load_config(backend="ekf"), tmp_path / "runs")
    estimator, accuracy = result.metrics["estimator"], result.metrics["accuracy"]
    assert estimator["mode"] == "visual_ekf_slam" and estimator["keyframes"] >= 3
    assert estimator["observations"]["paired"] > 100
    path = accuracy["odometry"]["truth_distance_m"]
    assert accuracy["ape"]["rmse_m"] <= 0.01 * path, (accuracy["ape"], path)
    assert accuracy["consistency"]["nees_in_95_band"] >= 0.9, accuracy["consistency"]
    landmarks = json.loads((result.folder / "landmarks.json").read_text())["landmarks"]
    assert landmarks and all(lm["sightings"] >= 2 and lm["cov_zz"] > 0 for lm in landmarks)
    walls = np.abs([lm["z"] for lm in landmarks])  # the hallway's points lie between its floor and ceiling
    assert np.quantile(walls, 0.99) < 3.5, np.quantile(walls, 0.99)
    assert (result.folder / "sparse_map.ply").is_file() and (result.folder / "trajectory.png").is_file()


@pytest.mark.parametrize("black", [[20], list(range(20, 26))])
@pytest.mark.parametrize("known", [True, False])
def test_black_frames_do_not_lead_the_map_astray(rgbd_walk: Path, black: list[int], known: bool) -> None:
    """A black image loses the odometry's track: its pose is predicted decimetres uncertain, and in a
    gate that wide the hallway's repeated texture offers copies of the map's points. With the tracks
    correcting first the filter ends within 5 cm (all pairs by likelihood in one pass: 0.5 m); with
    the tracks hidden, Lowe's ratio test on the descriptors holds it to 8-14 cm (without: 0.32 m)."""
    odometry = VisualOdometry(VisualOdometryConfig())
    ekf = VisualEkfBackend(EkfConfig(association="known" if known else "unknown"), known_correspondence=known)
    first, errors = None, []
    for frame in open_source(rgbd_walk, SourceConfig()):
        if frame.index in black:
            frame.data = Image(frame.stamp_ns, frame.data.frame_id, PixelFormat.BGR8, np.zeros_like(frame.data.pixels))
        step = odometry.step(frame)
        ekf.step(EstimatorInput(step.index, step.stamp_ns, step, keyframe=odometry.last_keyframe))
        first = frame.ground_truth.T if first is None else first
        errors.append(np.linalg.norm(ekf.T[:3, 3] - (invert_pose(first) @ frame.ground_truth.T)[:3, 3]))
    assert odometry.metrics()["visual"]["lost_frames"] == len(black)
    assert max(errors[-10:]) < (0.06 if known else 0.2), errors[-10:]
