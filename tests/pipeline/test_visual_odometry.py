"""Camera odometry: the pose refinement's Gauss-Newton, simulated RGB-D and stereo logs through
``slamkit run`` against exact truth (ORB and SIFT), a black frame and a tracking loss, TUM RGB-D and
KITTI stereo folders, and the real RGB-D frames of ch5 and ch12 against their given poses."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.config import load_config
from pipeline.errors import BadDataError
from pipeline.odometry.config import VisualOdometryConfig
from pipeline.odometry.visual import VisualOdometry
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.sources import open_source
from pipeline.sources.config import SourceConfig
from pipeline.sources.image_folders import KittiStereoSource, TumRgbdSource
from pipeline.types import CameraInfo, Image, PixelFormat
from pipeline.vision.motion import project, refine_pose
from tests.conftest import shared_file
from tests.features.test_visual import motion_error, pose

K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])


def test_refine_pose_recovers_the_pose_and_its_information_is_gauss_newtons() -> None:
    rng = np.random.default_rng(3)
    world = rng.uniform([-3, -2, 2], [3, 2, 8], (300, 3))
    T_true = pose((1.0, -2.0, 0.5), (0.2, -0.1, 0.3))
    pixels = project(np.linalg.inv(T_true), world, K) + rng.normal(0, 0.5, (300, 2))
    depth = (world @ np.linalg.inv(T_true)[:3, :3].T + np.linalg.inv(T_true)[:3, 3])[:, 2]
    depth_sigma = np.full(300, 0.02)
    depth = np.where(np.arange(300) % 2 == 0, depth + rng.normal(0, 0.02, 300), np.nan)  # half without depth
    start = T_true @ pose((1.5, 1.0, -1.0), (0.05, 0.04, -0.06))
    refined = refine_pose(start, world, pixels, np.full(300, 0.5), depth, depth_sigma, K, huber=10.0)
    metres, degrees = motion_error(refined.T_world_cam, T_true)
    assert metres < 0.005 and degrees < 0.05, (metres, degrees)
    assert np.median(refined.pixel_error) < 0.8

    # The information is J^T J of the residuals in sigmas, J by finite differences of T exp(xi).
    def residuals(xi: np.ndarray) -> np.ndarray:
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
        D[:3, 3] = xi[:3]
        T_cw = np.linalg.inv(refined.T_world_cam @ D)
        p = world @ T_cw[:3, :3].T + T_cw[:3, 3]
        uv = project(T_cw, world, K)
        has = np.isfinite(depth)
        return np.concatenate(((uv - pixels).ravel() / 0.5, (p[has, 2] - depth[has]) / 0.02))

    J = np.column_stack([(residuals(e) - residuals(-e)) / 2e-6 for e in np.eye(6) * 1e-6])
    assert np.allclose(refined.information, J.T @ J, rtol=1e-3, atol=1e-3 * np.abs(J.T @ J).max())


def _simulated(folder: Path, sensor: str, duration_s: float, rate_hz: float, **camera_fields: object) -> Path:
    simulation = SimulationConfig(world="hallway", duration_s=duration_s, seed=0)
    simulation.lidar.enabled = False
    camera = getattr(simulation, sensor)
    camera.enabled, camera.rate_hz = True, rate_hz
    for name, value in camera_fields.items():
        setattr(camera, name, value)
    log = folder / f"{sensor}.mcap"
    simulate(simulation, log)
    return log


@pytest.fixture(scope="module")
def rgbd_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _simulated(tmp_path_factory.mktemp("rgbd"), "rgbd", 4.0, 15.0)


@pytest.mark.parametrize("detector", ["orb", "sift"])
def test_a_simulated_rgbd_walk_is_tracked_within_one_percent_of_its_path(rgbd_log: Path, tmp_path: Path,
                                                                          detector: str) -> None:
    result = run(rgbd_log, load_config(None, [f"odometry.visual.detector={detector}"], backend="none"), tmp_path)
    visual = result.metrics["odometry"]["visual"]
    accuracy = result.metrics["accuracy"]
    assert visual["lost_frames"] == 0 and visual["keyframes"] >= 3
    path = accuracy["odometry"]["truth_distance_m"]
    assert path > 3.0
    assert accuracy["ape"]["rmse_m"] <= 0.01 * path, (detector, accuracy["ape"], path)
    assert (result.folder / "map.ply").is_file()  # the depth images make the point-cloud map


@pytest.mark.parametrize("rig", ["rectified", "raw"])
def test_a_simulated_stereo_walk_is_tracked_within_one_percent_of_its_path(tmp_path: Path, rig: str) -> None:
    """Raw: each lens distorts (k1 -0.28) and each camera is turned 2 degrees toward the other, as the
    CameraInfos' D and R say; the source rectifies the pair (unrectified, this walk is 3.5 m off)."""
    raw = {"distortion": (-0.28, 0.07, 0.001, -0.0015, 0.0), "toe_in_deg": 2.0} if rig == "raw" else {}
    log = _simulated(tmp_path, "stereo", 4.0, 10.0, **raw)
    result = run(log, load_config(backend="none"), tmp_path / "runs")  # the left image leads, unasked
    accuracy = result.metrics["accuracy"]
    assert result.metrics["odometry"]["visual"]["lost_frames"] == 0
    path = accuracy["odometry"]["truth_distance_m"]
    assert accuracy["ape"]["rmse_m"] <= 0.01 * path, (accuracy["ape"], path)


def test_a_black_frame_is_predicted_and_the_odometry_goes_on_in_its_first_frame(rgbd_log: Path,
                                                                                caplog: pytest.LogCaptureFixture) -> None:
    """A black image has no keypoints: its pose is predicted and reported lost; the next keyframe
    that sees what the keyframes before it saw brings the odometry back into their frame."""
    odometry = VisualOdometry(VisualOdometryConfig())
    errors = []
    first_truth = None
    with caplog.at_level(logging.WARNING):
        for frame in open_source(rgbd_log, SourceConfig()):
            if frame.index == 20:
                frame.data = Image(frame.stamp_ns, frame.data.frame_id, PixelFormat.BGR8, np.zeros_like(frame.data.pixels))
            step = odometry.step(frame)
            truth = frame.ground_truth.T
            first_truth = truth if first_truth is None else first_truth
            errors.append(np.linalg.norm(step.T_odom_base[:3, 3] - (np.linalg.inv(first_truth) @ truth)[:3, 3]))
    visual = odometry.metrics()["visual"]
    assert visual["frames_without_keypoints"] == 1 and visual["lost_frames"] == 1
    assert visual["rejoined_frames"] >= 1
    assert "black, blurred or blank" in caplog.text
    assert max(errors[-10:]) < 0.1, errors[-10:]


def test_a_camera_info_of_zeros_is_refused_with_the_fix(rgbd_log: Path) -> None:
    frame = next(iter(open_source(rgbd_log, SourceConfig())))
    info = frame.camera_info
    frame.camera_info = CameraInfo(info.stamp_ns, info.frame_id, info.width, info.height, np.zeros((3, 3)), info.D,
                                   info.distortion_model, info.P)
    with pytest.raises(BadDataError, match="source.camera_intrinsics"):
        VisualOdometry(VisualOdometryConfig()).step(frame)


def test_a_depth_image_of_another_size_is_refused_with_the_reason(rgbd_log: Path) -> None:
    frame = next(iter(open_source(rgbd_log, SourceConfig())))
    depth = frame.depth
    frame.depth = Image(depth.stamp_ns, depth.frame_id, depth.encoding, depth.pixels[::2, ::2])
    with pytest.raises(BadDataError, match="registered to the colour camera"):
        VisualOdometry(VisualOdometryConfig()).step(frame)


def write_tum_folder(folder: Path, colours: list[np.ndarray], depths: list[np.ndarray], poses: list[np.ndarray],
                     stamps: list[float], depth_suffix: str = "png") -> Path:
    """A TUM RGB-D folder: rgb.txt, depth.txt (stamped 5 ms after each colour), groundtruth.txt."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, depth, truth = ["# timestamp filename"], [], []
    for k, (colour, d, T, t) in enumerate(zip(colours, depths, poses, stamps)):
        cv2.imwrite(str(folder / "rgb" / f"{k}.png"), colour)
        cv2.imwrite(str(folder / "depth" / f"{k}.{depth_suffix}"), d)
        rgb.append(f"{t:.6f} rgb/{k}.png")
        depth.append(f"{t + 0.005:.6f} depth/{k}.{depth_suffix}")
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        truth.append(f"{t:.6f} {T[0, 3]} {T[1, 3]} {T[2, 3]} {x} {y} {z} {w}")
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(truth) + "\n")
    return folder


def test_a_tum_folder_pairs_colour_with_depth_and_reads_its_camera(tmp_path: Path,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    colour = np.full((48, 64, 3), 100, np.uint8)
    depth = np.full((48, 64), 10000, np.uint16)  # 2 m at TUM's 5000 units per metre
    poses = [pose((0, 0, 0), (0.1 * k, 0, 0)) for k in range(3)]
    folder = write_tum_folder(tmp_path / "rgbd_dataset_freiburg1_xyz", [colour] * 3, [depth] * 3, poses,
                              [10.0, 10.1, 10.2])
    with open(folder / "rgb.txt", "a") as f:
        f.write("10.500000 rgb/0.png\n")  # no depth image within 0.02 s of it
    with caplog.at_level(logging.WARNING):
        source = TumRgbdSource(folder, SourceConfig())
    assert source.frame_count == 3 and source.unpaired == 1 and "no depth image within 0.02 s" in caplog.text
    frames = list(source)
    assert np.allclose(frames[0].camera_info.K[0], [517.3, 0.0, 318.6])  # freiburg1's, by the folder's name
    assert frames[0].camera_info.D[0] == pytest.approx(0.2624)
    assert np.nanmedian(frames[1].depth.depth_m()) == pytest.approx(2.0)
    assert frames[1].ground_truth.T[0, 3] == pytest.approx(0.1)
    assert frames[1].stamp_ns == 10_100_000_000


def test_a_kitti_stereo_folder_of_a_still_pair_gives_no_motion(tmp_path: Path) -> None:
    """The real KITTI pair of ch5/stereo, twice: the folder reader's baseline from P0 and P1, and stereo
    odometry that does not move between two identical frames."""
    left = cv2.imread(str(shared_file("rgbd-stereo/ch5/stereo/left.png")), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(shared_file("rgbd-stereo/ch5/stereo/right.png")), cv2.IMREAD_GRAYSCALE)
    folder = tmp_path / "00"
    for side, image in (("image_0", left), ("image_1", right)):
        (folder / side).mkdir(parents=True)
        for k in range(2):
            cv2.imwrite(str(folder / side / f"{k:06d}.png"), image)
    fx, cx, cy, baseline = 718.856, 607.1928, 185.2157, 0.573
    (folder / "calib.txt").write_text(f"P0: {fx} 0 {cx} 0 0 {fx} {cy} 0 0 0 1 0\n"
                                      f"P1: {fx} 0 {cx} {-fx * baseline} 0 {fx} {cy} 0 0 0 1 0\n")
    (folder / "times.txt").write_text("0.0\n0.1\n")
    source = open_source(folder, SourceConfig())
    assert isinstance(source, KittiStereoSource) and source.baseline_m == pytest.approx(baseline)
    odometry = VisualOdometry(VisualOdometryConfig())
    steps = [odometry.step(frame) for frame in source]
    metres, degrees = motion_error(steps[1].T_odom_base, np.eye(4))
    assert metres < 0.01 and degrees < 0.05, (metres, degrees)
    assert odometry.metrics()["visual"]["median_inliers"] > 200


def _book_folder(tmp_path: Path, relative: str, depth_suffix: str) -> Path:
    """One of the book's RGB-D folders (color/N.png, depth/N.*, pose.txt) written as a TUM folder, 1 s apart."""
    source = shared_file(relative)
    values = np.loadtxt(source / "pose.txt")
    poses = []
    for row in values:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(row[3:]).as_matrix()
        T[:3, 3] = row[:3]
        poses.append(T)
    colours = [cv2.imread(str(source / "color" / f"{k}.png")) for k in range(1, 6)]
    depths = [cv2.imread(str(source / "depth" / f"{k}.{depth_suffix}"), cv2.IMREAD_UNCHANGED) for k in range(1, 6)]
    return write_tum_folder(tmp_path / relative.replace("/", "_"), colours, depths, poses,
                            [1000.0 + k for k in range(5)])


def _tum_poses(path: Path) -> list[np.ndarray]:
    poses = []
    for row in np.loadtxt(path, ndmin=2):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(row[4:]).as_matrix()
        T[:3, 3] = row[1:4]
        poses.append(T)
    return poses


def _errors(run_folder: Path, relative: bool) -> list[tuple[float, float]]:
    """Each step's (relative) or each pose's error from the first pose against the given poses."""
    estimate, truth = _tum_poses(run_folder / "trajectory.tum"), _tum_poses(run_folder / "ground_truth.tum")
    if relative:
        pairs = [(np.linalg.inv(a) @ b, np.linalg.inv(c) @ d)
                 for a, b, c, d in zip(estimate, estimate[1:], truth, truth[1:])]
    else:
        pairs = [(np.linalg.inv(estimate[0]) @ e, np.linalg.inv(truth[0]) @ t) for e, t in zip(estimate, truth)]
    return [motion_error(e, t) for e, t in pairs]


@pytest.mark.realdata
@pytest.mark.parametrize("backend", ["none", "ekf"])
def test_the_real_ch5_rgbd_frames_follow_their_given_poses(tmp_path: Path, backend: str) -> None:
    """Five real Kinect frames 0.2-0.7 m and up to 25 degrees apart: every step within 6 cm and 1 degree
    (the worst 4.9 cm when first measured, 5.04 cm with the same code on a later machine and libraries:
    the given poses are an estimate too, and a millimetre is within their error), by the odometry alone
    and with the EKF's map of points (5.0, 2.0, 1.3, 1.7 cm when first measured)."""
    folder = _book_folder(tmp_path, "rgbd-stereo/ch5/rgbd", "pgm")
    config = load_config(None, ["source.depth_units_per_m=1000", "source.camera_intrinsics=[518.0,519.0,325.5,253.5]"],
                         backend=backend)
    result = run(folder, config, tmp_path / "runs")
    assert result.metrics["odometry"]["visual"]["lost_frames"] == 0
    steps = _errors(result.folder, relative=True)
    assert len(steps) == 4
    assert all(metres <= 0.06 and degrees <= 1.0 for metres, degrees in steps), steps


@pytest.mark.realdata
def test_the_ch12_views_that_overlap_are_relocalized_and_the_others_reported_lost(tmp_path: Path) -> None:
    """ch12's five rendered views of a room are 13-91 degrees apart and mostly do not overlap: those
    frames are reported lost, and the third, which sees what the first saw, is relocalized into its
    frame to within 2 cm and 1 degree of its given pose."""
    folder = _book_folder(tmp_path, "rgbd-stereo/ch12/dense_RGBD/data", "png")
    config = load_config(None, ["source.camera_intrinsics=[481.2,-480.0,319.5,239.5]"], backend="none")
    result = run(folder, config, tmp_path / "runs")
    visual = result.metrics["odometry"]["visual"]
    assert visual["lost_frames"] >= 1 and visual["rejoined_frames"] >= 1
    metres, degrees = _errors(result.folder, relative=False)[2]
    assert metres <= 0.02 and degrees <= 1.0, (metres, degrees)


def test_place_index_finds_a_keyframe_by_its_descriptors_among_others() -> None:
    from backends.place_recognition import PlaceIndex

    rng = np.random.default_rng(5)
    for norm, make in ((6, lambda n: rng.integers(0, 256, (n, 32), dtype=np.uint8)),
                       (4, lambda n: rng.random((n, 128)).astype(np.float32))):
        index = PlaceIndex()
        keyframes = [make(500) for _ in range(20)]
        for descriptors in keyframes:
            index.add(descriptors, norm)
        seen_again = keyframes[7].copy()
        if norm == 6:  # 8 of 256 bits flipped in every descriptor: a close ORB match
            flips = rng.integers(0, 256, (500, 8))
            bits = np.unpackbits(seen_again, axis=1)
            np.put_along_axis(bits, flips, 1 - np.take_along_axis(bits, flips, axis=1), axis=1)
            seen_again = np.packbits(bits, axis=1)
        else:
            seen_again += rng.normal(0, 0.02, seen_again.shape).astype(np.float32)
        found = index.most_alike(seen_again, norm, before=20, count=3)
        assert found[0][0] == 7 and found[0][1] > 3 * found[1][1], (norm, found)
        assert index.most_alike(seen_again, norm, before=7, count=3)[0][0] != 7  # only the keyframes before


def test_walking_there_and_back_closes_loops_and_the_graph_undoes_the_drift(tmp_path: Path) -> None:
    """A camera carried 6 m down the hallway and backed up to the start, facing forward: on the way
    back each keyframe sees what one on the way out saw; the bundle adjustment with those loops
    brings the end back to the start better than the odometry does, and writes the sparse and the
    dense map."""
    times = np.arange(0.0, 12.05, 0.1)
    x = 150.0 + np.minimum(times, 12.0 - times)
    trajectory = tmp_path / "there_and_back.tum"
    np.savetxt(trajectory, np.column_stack((times, x, np.zeros((len(times), 5)), np.ones(len(times)))), fmt="%.6f")
    simulation = SimulationConfig(world="hallway", duration_s=12.0, seed=0)
    simulation.motion.trajectory_file = trajectory
    simulation.lidar.enabled = False
    simulation.rgbd.enabled, simulation.rgbd.rate_hz = True, 10.0
    log = tmp_path / "there_and_back.mcap"
    simulate(simulation, log)
    result = run(log, load_config(None, ["backend.visual.loop_min_keyframes_apart=8"], backend="graph"), tmp_path / "runs")
    estimator, accuracy = result.metrics["estimator"], result.metrics["accuracy"]
    assert estimator["loop_closures"] >= 3, estimator
    assert accuracy["estimate"]["final_error_m"] <= 0.5 * accuracy["odometry"]["final_error_m"], accuracy
    assert accuracy["estimate"]["rmse_m"] <= 0.01 * accuracy["odometry"]["truth_distance_m"], accuracy
    import open3d as o3d

    sparse = o3d.io.read_point_cloud(str(result.folder / "sparse_map.ply"))
    dense = o3d.io.read_point_cloud(str(result.folder / "dense_map.ply"))
    assert len(sparse.points) == estimator["map_points"] and sparse.has_colors()
    assert len(dense.points) > 10_000 and dense.has_colors()
    walls = np.abs(np.asarray(dense.points)[:, 1])  # the hallway's walls: the dense points lie within them
    assert np.quantile(walls, 0.99) < 1.5, np.quantile(walls, 0.99)


def test_a_camera_swung_by_hand_at_bare_walls_is_held_by_the_gyro_and_its_pixels(tmp_path: Path) -> None:
    """A handheld RGB-D camera in the hallway (yaw swings of up to 60 degrees within a second, 15 Hz):
    a third of its frames face a striped wall with too few corners to track. The gyroscope predicts
    each turn and Open3D's dense RGB-D alignment measures the frames keypoints cannot; the walk stays
    within 2% of its path."""
    simulation = SimulationConfig(world="hallway", duration_s=5.0, seed=1)
    simulation.motion.profile = "handheld"
    simulation.lidar.enabled = False
    simulation.rgbd.enabled, simulation.rgbd.rate_hz = True, 15.0
    log = tmp_path / "handheld.mcap"
    simulate(simulation, log)
    result = run(log, load_config(backend="none"), tmp_path / "runs")
    visual, accuracy = result.metrics["odometry"]["visual"], result.metrics["accuracy"]
    assert visual["frames_without_keypoints"] >= 10 and visual["dense_frames"] >= 10, visual
    assert visual["gyro_predictions"] == visual["frames"] - 1
    path = accuracy["odometry"]["truth_distance_m"]
    assert accuracy["ape"]["rmse_m"] <= 0.02 * path, (accuracy["ape"], path)


def test_a_scene_beyond_the_depth_range_does_not_run_away(tmp_path: Path) -> None:
    """The simulated park seen by an RGB-D camera: its trunks stand beyond the 8 m of depth used, so
    keypoints with depth are few and most frames are aligned densely, one from the other. Such a chain
    once amplified its rounding (rotations 1e-15 off SO(3) tripled a frame, until steps of 1e26 m);
    each pose is now kept a rotation, and every step stays a step a vehicle could make."""
    simulation = SimulationConfig(world="park", duration_s=4.0, seed=0)
    simulation.lidar.enabled = False
    simulation.rgbd.enabled, simulation.rgbd.rate_hz = True, 10.0
    log = tmp_path / "park.mcap"
    simulate(simulation, log)
    odometry = VisualOdometry(VisualOdometryConfig())
    steps = [odometry.step(frame) for frame in open_source(log, SourceConfig())]
    assert odometry.metrics()["visual"]["dense_frames"] >= 10
    assert max(np.linalg.norm(s.T_delta[:3, 3]) for s in steps) < 1.0  # 3 m/s at 10 Hz: 0.3 m a frame
    R = steps[-1].T_odom_base[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
