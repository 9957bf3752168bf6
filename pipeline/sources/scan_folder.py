"""Folders of LiDAR scans as SensorFrames: a KITTI odometry sequence (``velodyne/*.bin``,
``times.txt``, ``calib.txt``, and its ground truth in ``poses.txt`` beside them or in KITTI's
``../../poses/<sequence>.txt``), or a folder of ``.pcd`` / ``.ply`` scans stamped by ``times.txt``
or by their file names. Found by content, not by name; read one scan at a time.

KITTI's poses are of the left camera in its first frame; slamkit's base is the LiDAR, so each is
taken to the velodyne by ``calib.txt``'s ``Tr`` (velodyne to camera 0): T_w_velo = Tr^-1 P Tr.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.errors import BadLogError
from pipeline.types import PointCloud, PoseStamped, SensorFrame, SensorKind

_SCAN_SUFFIXES = (".pcd", ".ply")
_NANOSECOND_DIGITS = 16  # a file name of this many digits or more is a stamp in nanoseconds


def folder_kind(path: Path) -> str | None:
    """"kitti" or "scans" for a folder of LiDAR scans, else None."""
    if not path.is_dir():
        return None
    if (path / "velodyne").is_dir() and any((path / "velodyne").glob("*.bin")):
        return "kitti"
    if any(p.suffix.lower() in _SCAN_SUFFIXES for p in path.iterdir()):
        return "scans"
    return None


def parse_numbers(path: Path, line: str, number: int, count: int | None = None) -> np.ndarray:
    try:
        values = np.array([float(v) for v in line.split()])
    except ValueError as exc:
        raise BadLogError(f"{path}:{number}: not numbers: {exc}") from exc
    if count is not None and len(values) != count:
        raise BadLogError(f"{path}:{number}: {len(values)} numbers, expected {count}")
    if not np.isfinite(values).all():
        raise BadLogError(f"{path}:{number}: NaN or Inf")
    return values


def read_kitti_poses(path: Path) -> list[np.ndarray]:
    """KITTI poses: 12 numbers a line, the first three rows of a 4x4 pose."""
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            T = np.eye(4)
            T[:3] = parse_numbers(path, line, number, 12).reshape(3, 4)
            poses.append(T)
    return poses


def read_times(folder: Path, count: int, what: str) -> list[int] | None:
    """The stamps (ns) of a folder's ``times.txt`` (seconds, one line per file in order), or None without one."""
    times = folder / "times.txt"
    if not times.is_file():
        return None
    lines = [(n, line) for n, line in enumerate(times.read_text().splitlines(), start=1) if line.strip()]
    if len(lines) != count:
        raise BadLogError(f"{times}: {len(lines)} stamps for {count} {what}; one line per file, in file order")
    return [int(round(float(parse_numbers(times, line, n, 1)[0]) * 1e9)) for n, line in lines]


def find_kitti_poses(folder: Path, count: int, what: str) -> list[np.ndarray] | None:
    """The poses in ``poses.txt`` beside the files or in KITTI's ``../../poses/<sequence>.txt``, one per
    file, or None where there are none."""
    candidates = [folder / "poses.txt", folder.parent.parent / "poses" / f"{folder.name}.txt"]
    found = next((p for p in candidates if p.is_file()), None)
    if found is None:
        return None
    poses = read_kitti_poses(found)
    if len(poses) != count:
        raise BadLogError(f"{found}: {len(poses)} poses for {count} {what}")
    return poses


def _calibration(path: Path) -> np.ndarray:
    """``Tr`` of a KITTI ``calib.txt``: the velodyne in camera 0's frame (identity without the file)."""
    if not path.is_file():
        return np.eye(4)
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            T = np.eye(4)
            T[:3] = parse_numbers(path, rest, number, 12).reshape(3, 4)
            return T
    raise BadLogError(f"{path}: no 'Tr:' line (the velodyne-to-camera transform KITTI's odometry calib has)")


def _stamps_from_names(files: list[Path]) -> list[int]:
    stamps = []
    for f in files:
        stem = f.stem
        if re.fullmatch(r"\d{%d,}" % _NANOSECOND_DIGITS, stem):
            stamps.append(int(stem))
        elif re.fullmatch(r"\d+\.\d+", stem):
            seconds, fraction = stem.split(".")
            stamps.append(int(seconds) * 1_000_000_000 + int(fraction.ljust(9, "0")[:9]))
        else:
            raise BadLogError(f"{f}: its name is no stamp (seconds like 1502792570.283, or nanoseconds of 16+ digits), "
                              f"and {f.parent} has no times.txt (a stamp in seconds per scan, in file order)")
    return stamps


class ScanFolderSource:
    """SensorFrames of a folder of scans; ``kind`` LIDAR, ``primary_topic`` the folder's name."""

    def __init__(self, path: str | Path, layout: str) -> None:
        self.path, self.layout = Path(path), layout
        self.kind = SensorKind.LIDAR
        scans = self.path / "velodyne" if layout == "kitti" else self.path
        suffixes = (".bin",) if layout == "kitti" else _SCAN_SUFFIXES
        self.files = sorted((p for p in scans.iterdir() if p.suffix.lower() in suffixes), key=lambda p: p.name)
        self.primary_topic = self.path.name
        self.frame_count: int | None = len(self.files)
        self.stamps = self._stamps()
        if any(b <= a for a, b in zip(self.stamps, self.stamps[1:])):
            raise BadLogError(f"{self.path}: the scans' stamps do not increase in file order; name or stamp them in order")
        self.truth = self._truth()

    def _stamps(self) -> list[int]:
        stamps = read_times(self.path, len(self.files), "scans")
        return _stamps_from_names(self.files) if stamps is None else stamps

    def _truth(self) -> list[np.ndarray] | None:
        """The LiDAR's true poses in its first frame, when the folder (or KITTI's poses/) has them."""
        poses = find_kitti_poses(self.path, len(self.files), "scans")
        if poses is None:
            return None
        if self.layout != "kitti":
            return poses
        Tr = _calibration(self.path / "calib.txt")
        Tr_inverse = np.linalg.inv(Tr)
        return [Tr_inverse @ P @ Tr for P in poses]

    def _points(self, f: Path) -> tuple[np.ndarray, np.ndarray | None]:
        if self.layout == "kitti":
            raw = np.fromfile(f, dtype=np.float32)
            if raw.size % 4:
                raise BadLogError(f"{f}: {raw.size * 4} bytes is not a whole number of KITTI points (x y z intensity, "
                                  "4 float32 each)")
            raw = raw.reshape(-1, 4)
            return raw[:, :3].astype(np.float64), raw[:, 3]
        import open3d as o3d  # only a folder of .pcd / .ply scans pays for it

        cloud = o3d.io.read_point_cloud(str(f))
        if not cloud.has_points():
            raise BadLogError(f"{f}: Open3D reads no points from it (damaged, or not a point cloud)")
        return np.asarray(cloud.points), None

    def __iter__(self) -> Iterator[SensorFrame]:
        for index, (f, stamp) in enumerate(zip(self.files, self.stamps)):
            points, intensity = self._points(f)
            finite = np.isfinite(points).all(axis=1)
            cloud = PointCloud(stamp, "velodyne" if self.layout == "kitti" else "lidar", points[finite],
                               intensity=None if intensity is None else intensity[finite],
                               dropped_invalid=int((~finite).sum()))
            truth = None if self.truth is None else PoseStamped(stamp, "map", self.truth[index])
            yield SensorFrame(index, stamp, self.primary_topic, SensorKind.LIDAR, cloud, T_base_sensor=np.eye(4),
                              ground_truth=truth)
