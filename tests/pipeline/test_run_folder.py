"""Every output of the run folder, re-read with a real reader; export; an interrupted run's folder."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml
from evo.tools import file_interface
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.config import SlamkitConfig
from pipeline.mapping.cloud_map import write_point_cloud
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.types import SensorFrame
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def city_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("city")
    cfg = SimulationConfig(world="city", duration_s=3.0, seed=2)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    simulate(cfg, tmp / "city.mcap")
    return run(tmp / "city.mcap", SlamkitConfig(), tmp / "runs").folder


def read_pgm(path: Path) -> np.ndarray:
    data = path.read_bytes()
    magic, comment, size, maximum, pixels = data.split(b"\n", 4)
    assert magic == b"P5" and comment.startswith(b"#") and maximum == b"255"
    width, height = map(int, size.split())
    return np.frombuffer(pixels, np.uint8).reshape(height, width)


def test_trajectories_read_back_with_evo(city_run: Path) -> None:
    tum = file_interface.read_tum_trajectory_file(str(city_run / "trajectory.tum"))
    kitti = file_interface.read_kitti_poses_file(str(city_run / "trajectory.kitti"))
    truth = file_interface.read_tum_trajectory_file(str(city_run / "ground_truth.tum"))
    assert tum.num_poses == kitti.num_poses == truth.num_poses == 30
    np.testing.assert_allclose(np.array(tum.poses_se3), np.array(kitti.poses_se3), atol=1e-6)
    rows = np.genfromtxt(city_run / "trajectory.csv", delimiter=",", names=True)
    np.testing.assert_allclose(rows["x"], tum.positions_xyz[:, 0], atol=1e-6)
    metrics = json.loads((city_run / "metrics.json").read_text())
    ape = metrics["accuracy"]["ape"]
    assert ape["matched_poses"] == 30 and ape["rmse_m"] < 0.5


def test_point_cloud_map_reads_back_with_open3d(city_run: Path) -> None:
    ply = o3d.io.read_point_cloud(str(city_run / "map.ply"))
    pcd = o3d.io.read_point_cloud(str(city_run / "map.pcd"))
    points = np.asarray(ply.points)
    assert len(points) > 10_000 and len(pcd.points) == len(points)
    np.testing.assert_allclose(np.asarray(pcd.points), points, atol=1e-5)
    # voxel-downsampled: the frames overlap, so the map holds far fewer points than were kept
    kept = json.loads((city_run / "metrics.json").read_text())["map_points_kept"]
    assert len(points) < 0.7 * kept
    # the map is in the world frame: it spans the drive, not one scan's neighbourhood around the origin
    truth = np.loadtxt(city_run / "ground_truth.tum")
    assert np.linalg.norm(np.ptp(truth[:, 1:3], axis=0)) > 10


def test_map_files_written_without_open3d_read_back_in_it_exactly(tmp_path: Path) -> None:
    points = np.random.default_rng(4).uniform(-2000.0, 2000.0, (5000, 3))
    ply = o3d.io.read_point_cloud(str(write_point_cloud(tmp_path / "map.ply", points)))
    pcd = o3d.io.read_point_cloud(str(write_point_cloud(tmp_path / "map.pcd", points)))
    np.testing.assert_array_equal(np.asarray(ply.points), points)  # doubles: the map's coordinates as computed
    np.testing.assert_allclose(np.asarray(pcd.points), points, rtol=1e-7)  # PCL's float32 fields
    with pytest.raises(ValueError, match="ply or .pcd"):
        write_point_cloud(tmp_path / "map.xyz", points)


def test_occupancy_grid_is_a_map_server_map(city_run: Path) -> None:
    meta = yaml.safe_load((city_run / "occupancy.yaml").read_text())
    assert meta["image"] == "occupancy.pgm" and meta["mode"] == "trinary" and meta["negate"] == 0
    image = read_pgm(city_run / meta["image"])
    values, counts = np.unique(image, return_counts=True)
    assert set(values) <= {0, 205, 254} and {0, 254} <= set(values)
    free = dict(zip(values, counts))[254]
    assert free > 20 * dict(zip(values, counts))[0]  # rays sweep much more free space than walls
    # the robot drove through free space: the cells of its path are free in the image
    truth = np.loadtxt(city_run / "trajectory.tum")
    res, (ox, oy, _) = meta["resolution"], meta["origin"]
    cols = ((truth[:, 1] - ox) / res).astype(int)
    rows = image.shape[0] - 1 - ((truth[:, 2] - oy) / res).astype(int)
    assert np.mean(image[rows, cols] == 254) > 0.9


def test_results_mcap_has_foxglove_schemas(city_run: Path) -> None:
    with open(city_run / "results.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schemas == {"/slamkit/pose": "foxglove.PoseInFrame", "/slamkit/trajectory": "foxglove.PosesInFrame",
                           "/slamkit/ground_truth": "foxglove.PosesInFrame", "/slamkit/map": "foxglove.PointCloud",
                           "/slamkit/occupancy": "foxglove.Grid"}
        messages = {channel.topic: message for _, channel, _, message in reader.iter_decoded_messages()}
    assert len(messages["/slamkit/trajectory"].poses) == 30
    cloud = messages["/slamkit/map"]
    assert len(cloud.data) // cloud.point_stride == len(o3d.io.read_point_cloud(str(city_run / "map.ply")).points)
    grid, image = messages["/slamkit/occupancy"], read_pgm(city_run / "occupancy.pgm")
    assert grid.column_count == image.shape[1] and len(grid.data) // grid.row_stride == image.shape[0]
    cells = np.frombuffer(grid.data, np.uint8).reshape(image.shape)[::-1]  # the grid's rows run up, the image's down
    assert np.all(image[cells == 255] == 205)  # never observed: unknown in both
    assert np.all(cells[image == 0] >= 65) and np.all(cells[image == 254] <= 20)  # occupied and free agree


def test_pose_graph_reads_back_with_gtsam(city_run: Path) -> None:
    import gtsam

    graph, values = gtsam.readG2o(str(city_run / "pose_graph.g2o"), True)
    assert values.size() == 30 and graph.size() == 29


def test_report_lists_the_figures_and_plots(city_run: Path) -> None:
    report = (city_run / "report.md").read_text()
    assert "| frames | 30 |" in report and "ATE RMSE" in report
    assert "![Trajectory and map](trajectory.png)" in report and (city_run / "errors.png").stat().st_size > 5000


def test_export_writes_one_output_again_with_new_settings(city_run: Path, tmp_path: Path) -> None:
    result = run_cli("export", str(city_run), "--format", "occupancy", "--out", str(tmp_path),
                     "--set", "mapping.grid_resolution_m=0.2")
    assert result.returncode == 0, result.stderr
    coarse = read_pgm(tmp_path / "occupancy.pgm")
    fine = read_pgm(city_run / "occupancy.pgm")
    assert yaml.safe_load((tmp_path / "occupancy.yaml").read_text())["resolution"] == 0.2
    assert abs(coarse.shape[0] * 2 - fine.shape[0]) <= 2
    assert run_cli("export", str(city_run), "--format", "pcd", "--out", str(tmp_path)).returncode == 0
    assert len(o3d.io.read_point_cloud(str(tmp_path / "map.pcd")).points) > 10_000
    bad = run_cli("export", str(tmp_path), "--format", "ply")
    assert bad.returncode == 2 and "no record.npz" in bad.stderr and "Traceback" not in bad.stderr


def test_an_interrupted_run_writes_complete_maps(tmp_path: Path) -> None:
    cfg = SimulationConfig(world="city", duration_s=2.0, seed=3)
    cfg.lidar.beams, cfg.lidar.columns = 16, 360
    simulate(cfg, tmp_path / "city.mcap")

    def stop_after_eight(frames: Iterator[SensorFrame], total: int | None) -> Iterator[SensorFrame]:
        for frame in frames:
            if frame.index == 8:
                raise KeyboardInterrupt
            yield frame

    folder = run(tmp_path / "city.mcap", SlamkitConfig(), tmp_path / "runs", progress=stop_after_eight).folder
    assert len(o3d.io.read_point_cloud(str(folder / "map.ply")).points) > 1000
    assert read_pgm(folder / "occupancy.pgm").size > 0
    assert "**Incomplete:** interrupted by the user" in (folder / "report.md").read_text()
    assert not list(folder.glob(".*"))


def test_output_formats_choose_the_files_and_export_writes_the_rest(tmp_path: Path) -> None:
    cfg = SimulationConfig(world="city", duration_s=1.0, seed=4)
    cfg.lidar.beams, cfg.lidar.columns = 16, 360
    simulate(cfg, tmp_path / "city.mcap")
    config = SlamkitConfig()
    config.output.formats = ["kitti"]
    folder = run(tmp_path / "city.mcap", config, tmp_path / "runs").folder
    written = {p.name for p in folder.iterdir()}
    assert {"trajectory.kitti", "trajectory.tum", "ground_truth.tum", "record.npz", "metrics.json"} <= written
    assert not written & {"trajectory.png", "map.ply", "occupancy.pgm", "pose_graph.g2o", "results.mcap", "trajectory.csv"}
    assert json.loads((folder / "metrics.json").read_text())["accuracy"]["ape"]["matched_poses"] > 5
    assert run_cli("export", str(folder), "--format", "ply", "--out", str(tmp_path)).returncode == 0
    assert len(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points) > 1000
