"""The simulator: deterministic logs, exact geometry, honest sensors, readable by the MCAP source."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import LANDMARK_SCHEMA, build_world_and_track, simulate, wheel_odometry
from pipeline.simulation.sensors import Scene
from pipeline.simulation.world import BUILDERS
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from tests.conftest import shared_file


def small_config(**changes: object) -> SimulationConfig:
    """A short city drive with every sensor on, at sizes that keep tests fast."""
    cfg = SimulationConfig(world="city", duration_s=1.0, seed=3)
    cfg.lidar.beams, cfg.lidar.columns = 16, 256
    cfg.laser.enabled = True
    for camera in (cfg.rgbd, cfg.stereo):
        camera.enabled, camera.width, camera.height, camera.fx, camera.rate_hz = True, 160, 120, 130.0, 2.0
    for key, value in changes.items():
        section, _, name = key.partition("__")
        setattr(getattr(cfg, section), name, value) if name else setattr(cfg, section, value)
    return cfg


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    simulate(small_config(), a)
    simulate(small_config(), b)
    simulate(small_config(seed=4), c)
    assert digest(a) == digest(b)
    assert digest(a) != digest(c)


def test_every_sensor_is_read_back_by_the_source(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    result = simulate(small_config(), path)
    expected = {"/lidar/points": 10, "/scan": 10, "/camera/image": 3, "/camera/depth": 3, "/stereo/left/image": 3,
                "/stereo/right/image": 3, "/imu": 101, "/odom": 21, "/ground_truth": 51}
    for topic, count in expected.items():
        assert result.messages[topic] == count, topic
    frames = list(McapSource(path, SourceConfig(primary_topic="/lidar/points")))
    assert len(frames) == 10
    for frame in frames:
        assert frame.ground_truth is not None and frame.T_base_sensor is not None
        assert frame.data.times is not None and frame.data.times.max() == pytest.approx(0.1, abs=1e-3)
    assert all(len(f.imu) == 10 and len(f.wheel_odometry) == 2 for f in frames[1:])
    rgbd = list(McapSource(path, SourceConfig(primary_topic="/camera/image")))
    assert len(rgbd) == 3 and rgbd[0].depth is not None and rgbd[0].camera_info is not None


def test_landmarks_are_attached_in_the_documented_schema(tmp_path: Path) -> None:
    path = tmp_path / "park.mcap"
    result = simulate(small_config(world="park", lidar__enabled=False, laser__enabled=False, rgbd__enabled=False,
                                   stereo__enabled=False), path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        [attachment] = list(reader.iter_attachments())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    document = json.loads(attachment.data)
    assert attachment.name == "landmarks.json" and document["schema"] == LANDMARK_SCHEMA
    assert len(document["landmarks"]) == len(result.world.landmarks) >= 100
    first = document["landmarks"][0]
    assert first["kind"] == "trunk" and len(first["position"]) == 3 and first["radius"] > 0
    assert json.loads(metadata["slamkit.simulation"]["config"])["world"] == "park"


def test_deskewing_with_the_true_poses_puts_points_on_the_surfaces(tmp_path: Path) -> None:
    cfg = small_config(laser__enabled=False, rgbd__enabled=False, stereo__enabled=False)
    cfg.lidar.range_noise_m, cfg.lidar.dropout = 0.0, 0.0
    cfg.lidar.columns = 512
    path = tmp_path / "deskew.mcap"
    result = simulate(cfg, path)
    scene = Scene(result.world)
    t0 = cfg.start_time_ns
    errors_deskewed, errors_rigid = [], []
    for frame in McapSource(path, SourceConfig()):
        cloud = frame.data
        point_times = (cloud.start_ns - t0) / 1e9 + cloud.times
        unique, inverse = np.unique(point_times, return_inverse=True)
        T_map_lidar = result.track.matrices(unique) @ frame.T_base_sensor
        deskewed = np.einsum("nij,nj->ni", T_map_lidar[inverse][:, :3, :3], cloud.points_xyz) + T_map_lidar[inverse][:, :3, 3]
        rigid = cloud.points_xyz @ T_map_lidar[0][:3, :3].T + T_map_lidar[0][:3, 3]
        errors_deskewed.append(scene.distance(deskewed))
        errors_rigid.append(scene.distance(rigid))
    deskewed_err, rigid_err = np.concatenate(errors_deskewed), np.concatenate(errors_rigid)
    assert np.percentile(deskewed_err, 99.9) < 0.01  # float32 points: well under a centimetre
    assert np.median(rigid_err) > 10 * np.median(deskewed_err) and np.percentile(rigid_err, 90) > 0.05


def test_wheel_odometry_integrates_the_commanded_controls() -> None:
    exact = small_config(duration_s=3.0)
    exact.motion.alphas = (0.0,) * 6
    world, track = build_world_and_track(exact)
    odom = wheel_odometry(track, exact, np.random.default_rng(0))
    R, p = track.at(track.times_s)
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    c, s = np.cos(yaw[0]), np.sin(yaw[0])
    relative = (p[:, :2] - p[0, :2]) @ np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(odom[:, :2], relative, atol=1e-6)  # without motion noise they agree exactly
    noisy = small_config(duration_s=3.0)
    _, noisy_track = build_world_and_track(noisy)
    noisy_odom = wheel_odometry(noisy_track, noisy, np.random.default_rng(0))
    Rn, pn = noisy_track.at(noisy_track.times_s)
    end = np.linalg.norm(noisy_odom[-1, :2]) - np.linalg.norm(pn[-1, :2] - pn[0, :2])
    assert 1e-4 < abs(end) < 1.0  # the alpha noise shows, and stays plausible


def test_imu_measures_the_true_turn_rate_and_gravity(tmp_path: Path) -> None:
    cfg = small_config(world="park", duration_s=8.0, lidar__enabled=False, laser__enabled=False, rgbd__enabled=False,
                       stereo__enabled=False)
    cfg.imu.gyro_bias = cfg.imu.accel_bias = 0.0
    path = tmp_path / "imu.mcap"
    result = simulate(cfg, path)
    from pipeline.sources.mcap_records import McapMessageStream
    from pipeline.ros2.convert import to_imu
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    samples = [to_imu(factory.decoder_for("cdr", m.schema)(bytes(m.data)), "/imu")
               for m in McapMessageStream(path) if m.channel.topic == "/imu"]
    gyro_z = np.array([s.angular_velocity[2] for s in samples])
    accel = np.array([s.linear_acceleration for s in samples])
    R, _ = result.track.at(np.array([0.0, 7.99]))
    turned = np.unwrap([np.arctan2(r[1, 0], r[0, 0]) for r in R])
    assert gyro_z[:-1].mean() * 8.0 == pytest.approx(turned[1] - turned[0], abs=0.05)
    assert np.median(accel[:, 2]) == pytest.approx(9.81, abs=0.1)


def test_rgbd_frames_have_texture_and_true_depth(tmp_path: Path) -> None:
    cfg = small_config(lidar__enabled=False, laser__enabled=False, stereo__enabled=False)
    cfg.rgbd.width, cfg.rgbd.height, cfg.rgbd.fx, cfg.rgbd.depth_noise = 640, 480, 525.0, 0.0
    path = tmp_path / "rgbd.mcap"
    result = simulate(cfg, path)
    frame = next(iter(McapSource(path, SourceConfig())))
    gray = cv2.cvtColor(frame.data.pixels, cv2.COLOR_BGR2GRAY)
    assert len(cv2.ORB_create(2000).detect(gray)) > 200
    depth = frame.depth.depth_m()
    v, u = np.nonzero(np.isfinite(depth))
    pick = np.random.default_rng(0).choice(len(u), 500, replace=False)
    z = depth[v[pick], u[pick]]
    K = frame.camera_info.K
    optical = np.column_stack(((u[pick] + 0.5 - K[0, 2]) / K[0, 0] * z, (v[pick] + 0.5 - K[1, 2]) / K[1, 1] * z, z))
    T = result.track.matrices(np.array([0.0]))[0] @ frame.T_base_sensor
    world_points = optical @ T[:3, :3].T + T[:3, 3]
    assert np.percentile(Scene(result.world).distance(world_points), 95) < 0.01  # millimetre rounding only


def test_stereo_pair_is_rectified_with_its_baseline(tmp_path: Path) -> None:
    path = tmp_path / "stereo.mcap"
    simulate(small_config(lidar__enabled=False, laser__enabled=False, rgbd__enabled=False), path)
    source = McapSource(path, SourceConfig(primary_topic="/stereo/right/image"))
    frame = next(iter(source))
    assert frame.camera_info.stereo_baseline_m == pytest.approx(0.5)
    left = source.tf.lookup("base_link", "stereo_left_optical", frame.stamp_ns)
    right = source.tf.lookup("base_link", "stereo_right_optical", frame.stamp_ns)
    np.testing.assert_allclose(np.linalg.inv(left) @ right[:, 3], [0.5, 0, 0, 1], atol=1e-9)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_worlds_have_structure_landmarks_and_a_clear_route(name: str) -> None:
    world = BUILDERS[name](0)
    kinds = {lm.kind for lm in world.landmarks}
    if name == "hallway":  # bare by design: nothing along it fixes the position
        assert not world.landmarks and len(world.triangles) > 500
    else:
        assert len(world.triangles) > 1000 and len(world.landmarks) > 50
        assert kinds >= ({"corner"} if name == "corridor" else {"trunk"})
    route = np.column_stack((world.route_xy, world.ground_height(world.route_xy[:, 0], world.route_xy[:, 1]) + 1.0))
    assert Scene(world).distance(route).min() > 0.5  # nothing stands on the road
    z = world.ground_height(world.route_xy[:, 0], world.route_xy[:, 1])
    if not world.indoor:
        assert 0.05 < np.ptp(z) < 3.0  # gently uneven ground


def test_a_handheld_sensor_swings_and_a_thinned_log_keeps_one_sweep_in_five(tmp_path: Path) -> None:
    cfg = small_config(duration_s=6.0, laser__enabled=False, rgbd__enabled=False, stereo__enabled=False)
    cfg.motion.profile, cfg.lidar.frame_rate_hz = "handheld", 2.0
    world, track = build_world_and_track(cfg)
    yaw, pitch, roll = np.degrees(track.rotations.as_euler("ZYX")).T
    heading = np.degrees(np.unwrap(np.arctan2(*np.diff(track.positions[:, :2], axis=0).T[::-1])))
    look = (yaw[1:] - heading + 180) % 360 - 180
    rate = np.abs(np.diff(np.unwrap(np.radians(yaw)))) * 200.0
    assert 40 < np.abs(look).max() < 62 and np.degrees(rate.max()) > 150  # swings of up to 60 degrees within a second
    assert 3 < np.abs(pitch).max() < 12 and 2 < np.abs(roll).max() < 9
    speed = np.linalg.norm(np.diff(track.positions[:, :2], axis=0), axis=1).sum() / track.duration_s
    assert 1.2 < speed < 1.6  # walking pace
    path = tmp_path / "handheld.mcap"
    result = simulate(cfg, path)
    assert result.messages["/lidar/points"] == 12 and "/odom" not in result.messages  # no wheels
    frames = list(McapSource(path, SourceConfig()))
    assert np.allclose(np.diff([f.stamp_ns for f in frames]), 0.5e9)
    assert np.all([f.data.times.max() < 0.1 for f in frames])  # each sweep still lasts one revolution
    with pytest.raises(ValueError, match="cannot be published more often"):
        SimulationConfig(lidar={"rate_hz": 10.0, "frame_rate_hz": 20.0})


@pytest.mark.realdata
def test_a_real_kitti_trajectory_drives_the_simulation(tmp_path: Path) -> None:
    kitti = shared_file("trajectories/KITTI_00_gt.txt")
    cfg = small_config(duration_s=2.0, laser__enabled=False, rgbd__enabled=False, stereo__enabled=False)
    cfg.motion.trajectory_file = kitti
    world, track = build_world_and_track(cfg)
    poses = np.loadtxt(kitti, max_rows=30).reshape(-1, 3, 4)
    times = np.loadtxt(shared_file("trajectories/KITTI_00_gt_times.txt"), max_rows=30)
    camera_forward = poses[:, :, 3][:, 2]  # KITTI z (forward) becomes base x
    np.testing.assert_allclose(track.at(times[:15] - times[0])[1][:, 0], camera_forward[:15], atol=1e-4)  # 200 Hz resampling
    path = tmp_path / "kitti.mcap"
    result = simulate(cfg, path)
    frames = list(McapSource(path, SourceConfig()))
    assert len(frames) == 19 and result.distance_m > 10
    assert len(world.landmarks) > 5
