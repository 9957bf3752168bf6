"""Folders of LiDAR scans: a KITTI odometry sequence and a folder of .ply scans, both made from the
real scan pair of ../shared/data/scan-pair-3d, give the frames the same scans give as MCAP, and
KISS-ICP registers the pair to the reference transform through the run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from pipeline.errors import BadLogError
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.sources import open_source
from pipeline.sources.config import SourceConfig
from pipeline.sources.inspect import inspect_log
from pipeline.sources.scan_folder import ScanFolderSource
from tests.conftest import run_cli, shared_file

T0 = 1_700_000_000_000_000_000


def _pair() -> tuple[list[np.ndarray], np.ndarray]:
    """The two scans (source first: the sensor moves from it to the target) and the target's pose in
    the source's frame."""
    folder = shared_file("scan-pair-3d")
    scans = [np.asarray(o3d.io.read_point_cloud(str(folder / f"{name}.ply")).points) for name in ("source", "target")]
    T_target_source = np.loadtxt(folder / "T_target_source.txt")
    return scans, np.linalg.inv(T_target_source)


def kitti_folder(root: Path) -> Path:
    """A KITTI layout: sequences/00/{velodyne,times.txt,calib.txt} and poses/00.txt (camera poses)."""
    scans, T_source_target = _pair()
    sequence = root / "sequences" / "00"
    (sequence / "velodyne").mkdir(parents=True)
    for i, points in enumerate(scans):
        np.hstack([points, np.zeros((len(points), 1))]).astype(np.float32).tofile(sequence / "velodyne" / f"{i:06d}.bin")
    (sequence / "times.txt").write_text("0.000000e+00\n1.000000e-01\n")
    Tr = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1.0]])  # KITTI's velodyne-to-camera
    (sequence / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, Tr[:3].ravel())) + "\n")
    (root / "poses").mkdir()
    camera_poses = [Tr @ T @ np.linalg.inv(Tr) for T in (np.eye(4), T_source_target)]
    (root / "poses" / "00.txt").write_text("".join(" ".join(repr(float(v)) for v in P[:3].ravel()) + "\n" for P in camera_poses))
    return sequence


def test_a_kitti_folder_and_a_ply_folder_give_the_frames_of_an_mcap(tmp_path: Path) -> None:
    scans, T_source_target = _pair()
    kitti = kitti_folder(tmp_path / "kitti")
    plys = tmp_path / "plys"
    plys.mkdir()
    for name, stamp in (("source", "1700000000.0"), ("target", "1700000000.1")):
        shutil.copy(shared_file(f"scan-pair-3d/{name}.ply"), plys / f"{stamp}.ply")
    mcap = tmp_path / "pair.mcap"
    with Ros2LogWriter(mcap) as writer:
        for i, points in enumerate(scans):
            structured = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
            structured["x"], structured["y"], structured["z"] = points.T
            writer.write_pointcloud("/points", structured, T0 + i * 100_000_000, "lidar")
    reference = list(open_source(mcap, SourceConfig()))
    for folder, offset in ((kitti, T0), (plys, 0)):
        frames = list(open_source(folder, SourceConfig()))
        assert [f.stamp_ns + offset for f in frames] == [f.stamp_ns for f in reference]
        for ours, theirs in zip(frames, reference):
            assert np.array_equal(ours.data.points_xyz.astype(np.float32), theirs.data.points_xyz.astype(np.float32))
    truth = [f.ground_truth.T for f in open_source(kitti, SourceConfig())]
    assert np.allclose(truth[1], T_source_target, atol=1e-9)  # the camera's poses taken to the velodyne by Tr
    info = inspect_log(kitti)
    assert info.profile == "kitti folder" and [t.message_count for t in info.topics] == [2, 2]


def test_the_run_registers_the_real_pair_from_a_kitti_folder(tmp_path: Path) -> None:
    kitti = kitti_folder(tmp_path / "kitti")
    result = run_cli("run", str(kitti), "--out", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stderr
    folder = (tmp_path / "runs" / "latest").resolve()
    estimate, truth = (np.loadtxt(folder / f"{name}.tum") for name in ("trajectory", "ground_truth"))
    assert np.linalg.norm(estimate[1, 1:4] - truth[1, 1:4]) < 0.05  # 0.50 m moved
    assert json.loads((folder / "metrics.json").read_text())["frames"] == 2


def test_a_folder_that_cannot_be_read_says_why(tmp_path: Path) -> None:
    kitti = kitti_folder(tmp_path / "kitti")
    (kitti / "times.txt").write_text("0.0\n")
    with pytest.raises(BadLogError, match="1 stamps for 2 scans"):
        ScanFolderSource(kitti, "kitti")
    (kitti / "times.txt").unlink()
    with pytest.raises(BadLogError, match="000000.bin: its name is no stamp"):
        ScanFolderSource(kitti, "kitti")
    (kitti / "times.txt").write_text("0.0\n0.1\n")
    (kitti / "velodyne" / "000001.bin").write_bytes(b"\0" * 10)
    with pytest.raises(BadLogError, match="not a whole number of KITTI points"):
        list(ScanFolderSource(kitti, "kitti"))
