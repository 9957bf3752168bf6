"""ORB/SIFT with depth: covariances, matching, stereo depth, the relative motion of two RGB-D frames
(synthetic and the real ch5 frames), stereo depth against KITTI's disparity image, and a camera log
through ``slamkit features``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from features.config import FeaturesConfig
from pipeline.vision.config import VisualConfig
from features.visual import ImageFeatureExtractor
from pipeline.vision.keypoints import (back_project, best_matches, camera_info_from_k, descriptor_distances,
                                       rgbd_keypoints, stereo_keypoints)
from pipeline.vision.motion import relative_motion
from pipeline.config import SlamkitConfig
from pipeline.errors import BadDataError
from pipeline.feature_survey import survey
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.types import Image, PixelFormat, PoseStamped, SensorFrame, SensorKind
from tests.conftest import T0, shared_file

K_TUM = np.array([[518.0, 0.0, 325.5], [0.0, 519.0, 253.5], [0.0, 0.0, 1.0]])  # ch5/rgbd, from the book's code
K_KITTI = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
KITTI_BASELINE_M = 0.573


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A grey image with blobs at several scales, rich in corners for ORB and SIFT."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width), np.float32)
    for cells in (8, 24, 64):
        coarse = rng.uniform(0, 1, (cells * height // width + 1, cells)).astype(np.float32)
        image += cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    image = (image - image.min()) / np.ptp(image)
    return (255 * image).astype(np.uint8)


def pose(rotvec_deg: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def motion_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (degrees) of T_true⁻¹ T_est."""
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())))


def test_back_projection_covariance_is_the_spread_of_sampled_points() -> None:
    rng = np.random.default_rng(1)
    pixel, z, s_px, s_z = np.array([[500.0, 80.0]]), np.array([3.0]), np.array([1.5]), np.array([0.05])
    _, covariance = back_project(pixel, z, s_px, s_z, K_TUM)
    n = 200_000
    samples, _ = back_project(pixel + rng.normal(0, s_px[0], (n, 2)), z + rng.normal(0, s_z[0], n),
                              np.ones(n), np.ones(n), K_TUM)
    np.testing.assert_allclose(np.cov(samples.T), covariance[0], rtol=0.03, atol=1e-7)


@pytest.mark.parametrize("kind", ["orb", "sift"])
def test_descriptor_distances_are_opencvs(kind: str) -> None:
    gray = texture(240, 320)
    detector = cv2.ORB_create(200) if kind == "orb" else cv2.SIFT_create(200)
    norm = cv2.NORM_HAMMING if kind == "orb" else cv2.NORM_L2
    _, a = detector.detectAndCompute(gray, None)
    _, b = detector.detectAndCompute(cv2.GaussianBlur(gray, (3, 3), 0), None)
    ours = descriptor_distances(a, b, norm)
    theirs = np.array([[cv2.norm(x, y, norm) for y in b[:20]] for x in a[:20]])
    np.testing.assert_allclose(ours[:20, :20], theirs, rtol=1e-4, atol=1e-2)
    rows, cols = best_matches(ours, 0.8)
    assert len(rows) == len(set(cols.tolist()))  # mutual: no keypoint of b is matched twice


def test_stereo_depth_of_a_shifted_texture_is_f_b_over_the_disparity() -> None:
    disparity = 12.5  # sub-pixel: the patch refinement must find the half pixel
    left = texture(376, 900, seed=3)
    shift = np.float32([[1, 0, -disparity], [0, 1, 0]])
    right = cv2.warpAffine(left, shift, (left.shape[1], left.shape[0]), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
    found = stereo_keypoints(left, right, K_KITTI, KITTI_BASELINE_M, "orb", VisualConfig(max_features=800))
    z = found.points[found.has_depth, 2]
    assert len(z) > 100
    true_z = K_KITTI[0, 0] * KITTI_BASELINE_M / disparity
    assert abs(np.median(z) - true_z) < 0.01 * true_z
    assert np.mean(np.abs(z - true_z) < 0.03 * true_z) > 0.9


def plane_view(T_b_a: np.ndarray, gray_a: np.ndarray, depth_a_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera b's image and depth of a fronto-parallel textured plane that camera a sees at ``depth_a_m``."""
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    H = K_TUM @ (R + np.outer(t, [0.0, 0.0, 1.0 / depth_a_m])) @ np.linalg.inv(K_TUM)
    h, w = gray_a.shape
    gray_b = cv2.warpPerspective(gray_a, H, (w, h), flags=cv2.INTER_LINEAR)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.linalg.inv(K_TUM) @ np.stack((u.ravel(), v.ravel(), np.ones(u.size)))
    in_a = R.T @ rays  # a ray of b, in a's axes; the point lies where a's z reaches the plane
    depth_b = ((depth_a_m + (R.T @ t)[2]) / in_a[2]).reshape(h, w).astype(np.float32)
    covered = cv2.warpPerspective(np.ones_like(gray_a), H, (w, h), flags=cv2.INTER_NEAREST) > 0
    return gray_b, np.where(covered, depth_b, np.nan).astype(np.float32)


def test_relative_motion_of_a_synthetic_rgbd_pair() -> None:
    gray_a = texture(480, 640, seed=5)
    depth_a = np.full(gray_a.shape, 2.5, np.float32)
    T_a_b = pose((2.0, -6.0, 1.0), (0.15, -0.03, 0.10))
    gray_b, depth_b = plane_view(np.linalg.inv(T_a_b), gray_a, 2.5)
    config = VisualConfig()
    a = rgbd_keypoints(gray_a, depth_a, K_TUM, "orb", config)
    b = rgbd_keypoints(gray_b, depth_b, K_TUM, "orb", config)
    found = relative_motion(a, b, K_TUM)
    metres, degrees = motion_error(found.T_a_b, T_a_b)
    assert metres < 0.01 and degrees < 0.2, (metres, degrees)


def read_ch5_frame(index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour (BGR), depth (uint16 mm) and camera-to-world pose of ch5/rgbd frame ``index`` (1-based)."""
    folder = shared_file("rgbd-stereo/ch5/rgbd")
    colour = cv2.imread(str(folder / "color" / f"{index}.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(folder / "depth" / f"{index}.pgm"), cv2.IMREAD_UNCHANGED)
    values = np.array((folder / "pose.txt").read_text().split()[7 * (index - 1):7 * index], float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(values[3:]).as_matrix()
    T[:3, 3] = values[:3]
    return colour, depth, T


@pytest.mark.realdata
def test_orb_with_depth_gives_the_ch5_camera_motion() -> None:
    frames = [read_ch5_frame(i) for i in range(1, 6)]
    config = VisualConfig()
    keypoints = [rgbd_keypoints(cv2.cvtColor(c, cv2.COLOR_BGR2GRAY), np.where(d > 0, d / 1000.0, np.nan).astype(np.float32),
                                K_TUM, "orb", config) for c, d, _ in frames]
    for i in range(4):
        found = relative_motion(keypoints[i], keypoints[i + 1], K_TUM)
        truth = np.linalg.inv(frames[i][2]) @ frames[i + 1][2]
        metres, degrees = motion_error(found.T_a_b, truth)
        assert metres <= 0.05 and degrees <= 2.0, (i + 1, i + 2, metres, degrees)


@pytest.mark.realdata
@pytest.mark.parametrize("kind", ["orb", "sift"])
def test_kitti_stereo_depths_agree_with_the_disparity_image(kind: str) -> None:
    left = cv2.imread(str(shared_file("rgbd-stereo/ch5/stereo/left.png")), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(shared_file("rgbd-stereo/ch5/stereo/right.png")), cv2.IMREAD_GRAYSCALE)
    reference = cv2.imread(str(shared_file("rgbd-stereo/ch8/disparity.png")), cv2.IMREAD_UNCHANGED).astype(float)
    found = stereo_keypoints(left, right, K_KITTI, KITTI_BASELINE_M, kind, VisualConfig(max_features=2000))
    pixels, z = found.pixels[found.has_depth], found.points[found.has_depth, 2]
    ours = K_KITTI[0, 0] * KITTI_BASELINE_M / z
    theirs = reference[np.rint(pixels[:, 1]).astype(int), np.rint(pixels[:, 0]).astype(int)]
    valid = theirs > 0
    gap = np.abs(ours[valid] - theirs[valid])
    assert valid.sum() > 300
    assert np.median(gap) < 0.5 and np.mean(gap <= 2.0) > 0.85, (np.median(gap), np.mean(gap <= 2.0))


def write_ch5_log(path: Path) -> None:
    """The five ch5 RGB-D frames as a ROS 2 log: colour, depth, camera info, ground truth at 1 Hz."""
    info = camera_info_from_k(K_TUM, 640, 480, frame_id="camera_color_optical_frame")
    with Ros2LogWriter(path) as log:
        for i in range(1, 6):
            colour, depth, T = read_ch5_frame(i)
            stamp = T0 + i * 1_000_000_000
            log.write_camera_info("/camera/color/camera_info", camera_info_from_k(info.K, 640, 480, stamp_ns=stamp))
            log.write_image("/camera/depth/image_raw", Image(stamp, "camera_color_optical_frame", PixelFormat.DEPTH_16UC1, depth))
            log.write_image("/camera/color/image_raw",
                            Image(stamp, "camera_color_optical_frame", PixelFormat.BGR8, colour))
            log.write_pose("/ground_truth", PoseStamped(stamp, "map", T))


@pytest.mark.realdata
def test_features_survey_of_an_rgbd_log(tmp_path: Path) -> None:
    log = tmp_path / "ch5.mcap"
    write_ch5_log(log)
    config = SlamkitConfig(features=FeaturesConfig(extractors=["orb", "sift", "lines"]))
    result = survey(log, config)
    assert result["frames"] == 5 and set(result["extractors"]) == {"orb", "sift"}  # lines read no images
    for name in ("orb", "sift"):
        assert result["extractors"][name]["per_frame_min"] > 200  # keypoints with depth in every frame


def test_an_image_without_depth_is_refused_with_the_fix() -> None:
    image = Image(0, "camera", PixelFormat.MONO8, texture(120, 160))
    frame = SensorFrame(0, 0, "/camera/image", SensorKind.CAMERA, image)
    with pytest.raises(BadDataError, match="camera_info_topic"):
        ImageFeatureExtractor("orb", VisualConfig()).extract(frame)


def test_observations_are_in_the_base_frame() -> None:
    gray = texture(480, 640, seed=7)
    depth = np.full(gray.shape, 2.0, np.float32)
    frame = SensorFrame(0, 0, "/camera/color", SensorKind.CAMERA, Image(0, "camera", PixelFormat.MONO8, gray),
                        camera_info=camera_info_from_k(K_TUM, 640, 480),
                        depth=Image(0, "camera", PixelFormat.DEPTH_32FC1, depth))
    observations = ImageFeatureExtractor("orb", VisualConfig()).extract(frame)
    z = np.array([o.z for o in observations])
    assert len(z) > 100 and np.allclose(z[:, 0], 2.0)  # the optical axis is the base's x (forward)
    assert all(o.descriptor is not None and o.descriptor.shape == (32,) for o in observations)


def test_stereo_frames_of_a_simulated_log_give_the_camera_motion(tmp_path: Path) -> None:
    """The source pairs .../left/image with .../right/image (and its CameraInfo, for the baseline);
    ORB with stereo depth then gives each 0.6 m step of the camera within 5 cm and 0.5 degrees."""
    from pipeline.config import load_config
    from pipeline.simulation.config import SimulationConfig
    from pipeline.simulation.simulate import simulate
    from pipeline.sources import open_source

    log = tmp_path / "stereo.mcap"
    simulation = SimulationConfig(world="park", duration_s=2.0, seed=0)
    simulation.lidar.enabled, simulation.imu.enabled, simulation.stereo.enabled = False, False, True
    simulate(simulation, log)
    config = load_config(None, ["source.primary_topic=/stereo/left/image"])
    extractor = ImageFeatureExtractor("orb", VisualConfig())
    previous = None
    steps = 0
    for frame in open_source(log, config.source):
        assert frame.stereo_right is not None and frame.stereo_right_info.stereo_baseline_m > 0
        keypoints, T_world_camera = extractor.keypoints(frame), frame.ground_truth.T @ frame.T_base_sensor
        if previous is not None:
            found = relative_motion(previous[0], keypoints, frame.camera_info.K)
            metres, degrees = motion_error(found.T_a_b, np.linalg.inv(previous[1]) @ T_world_camera)
            assert metres < 0.05 and degrees < 0.5, (frame.index, metres, degrees)
            steps += 1
        previous = keypoints, T_world_camera
    assert steps >= 8
