"""Writers of the run folder: trajectories (TUM, KITTI, CSV), landmark maps (CSV, JSON, PLY), the
resolved config, metrics.

Every file is written to a temporary name and renamed into place, so an interrupted run never
leaves a half-written file behind.
"""

from __future__ import annotations

import json
import os
import pickle
import tempfile
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline.errors import BadConfigError
from pipeline.geometry import quat_wxyz_from_matrix
from pipeline.types import Trajectory


_UMASK = os.umask(0)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK  # what open() would give; mkstemp's own files are private (0600)


def atomic_write(path: Path, write: Callable[[IO[str]], object]) -> Path:
    """Write a text file through ``write`` into a temporary file beside it, then rename it."""
    return _atomic(path, "w", write)


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write a binary file to a temporary name beside it, then rename it."""
    return _atomic(path, "wb", lambda f: f.write(data))


def atomic_pickle(path: Path, value: object) -> int:
    """Pickle ``value`` into a temporary file beside ``path``, then rename it; the pickle is written
    frame by frame, never held whole in memory (a 50,000-landmark run's state is gigabytes). Returns
    its size in bytes."""
    _atomic(path, "wb", lambda f: pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL))
    return path.stat().st_size


def _atomic(path: Path, mode: str, write: Callable[[IO], object]) -> Path:
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
        os.chmod(temporary, _FILE_MODE)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"
_TUM_ROW = "%d.%09d %.9f %.9f %.9f %.12f %.12f %.12f %.12f\n"
_KITTI_ROW = " ".join(["%.12e"] * 12) + "\n"
# The writers format every row with one %-string from plain lists: an f-string per number, over a
# landmark log's 7,000 poses, took most of a second of the outputs.


def tum_line(stamp_ns: int, T: np.ndarray, quat_wxyz: np.ndarray) -> str:
    """One TUM line: t in seconds with nanosecond precision, position, quaternion x y z w."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    w, x, y, z = quat_wxyz
    return _TUM_ROW % (sec, nsec, T[0, 3], T[1, 3], T[2, 3], x, y, z, w)


def write_tum(path: Path, trajectory: Trajectory) -> Path:
    """TUM: ``t x y z qx qy qz qw`` per line, t in seconds with nanosecond precision."""
    quats = quat_wxyz_from_matrix(trajectory.poses[:, :3, :3]) if len(trajectory) else np.zeros((0, 4))
    values = np.column_stack((trajectory.poses[:, :3, 3], quats[:, 1:], quats[:, :1])).tolist()
    seconds = [divmod(int(stamp), 1_000_000_000) for stamp in trajectory.stamps_ns]
    return atomic_write(path, lambda f: f.write(TUM_HEADER + "".join(_TUM_ROW % (*t, *v) for t, v in zip(seconds, values))))


def write_kitti(path: Path, trajectory: Trajectory) -> Path:
    """KITTI: the first three rows of each pose, row-major, 12 numbers per line."""
    rows = trajectory.poses[:, :3, :4].reshape(-1, 12).tolist()
    return atomic_write(path, lambda f: f.write("".join(_KITTI_ROW % tuple(row) for row in rows)))


def write_trajectory_csv(path: Path, trajectory: Trajectory, planar_covariances: np.ndarray | None = None) -> Path:
    """CSV with a header: time, position, quaternion and, when given, the planar (x, y, yaw)
    covariance's six upper-triangle entries per pose."""
    quats = quat_wxyz_from_matrix(trajectory.poses[:, :3, :3]) if len(trajectory) else np.zeros((0, 4))
    columns = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    if planar_covariances is not None:
        columns += ["cov_xx", "cov_xy", "cov_xyaw", "cov_yy", "cov_yyaw", "cov_yawyaw"]
    values = np.column_stack((trajectory.stamps_ns / 1e9, trajectory.poses[:, :3, 3], quats[:, 1:], quats[:, :1]))
    row = ",".join(["%.9f"] * 4 + ["%.12f"] * 4)
    if planar_covariances is not None:
        upper = np.triu_indices(3)
        values = np.column_stack((values, np.asarray(planar_covariances).reshape(-1, 3, 3)[:, upper[0], upper[1]]))
        row += "," + ",".join(["%.9e"] * 6)
    row += "\n"

    def write(f: IO[str]) -> None:
        f.write(",".join(columns) + "\n")
        f.write("".join(row % tuple(v) for v in values.tolist()))

    return atomic_write(path, write)


LANDMARK_COLUMNS = ("id", "log_id", "x", "y", "cov_xx", "cov_xy", "cov_yy", "sightings", "existence", "confirmed", "signature")


def write_landmarks(folder: Path, landmarks: list[dict[str, Any]], stem: str = "landmarks") -> list[Path]:
    """The landmark map as CSV, JSON and PLY (x, y, z (0 for a planar map) with the covariance and existence as
    vertex properties); a 3D map's z and its covariance's other terms are in the JSON."""
    def write_csv(f: IO[str]) -> None:
        f.write(",".join(LANDMARK_COLUMNS) + "\n")
        for lm in landmarks:
            f.write(",".join("" if lm[c] is None else str(lm[c]) for c in LANDMARK_COLUMNS) + "\n")

    def write_ply(f: IO[str]) -> None:
        f.write("ply\nformat ascii 1.0\ncomment slamkit landmark map\n"
                f"element vertex {len(landmarks)}\nproperty double x\nproperty double y\nproperty double z\n"
                "property double cov_xx\nproperty double cov_xy\nproperty double cov_yy\nproperty double existence\n"
                "property int id\nend_header\n")
        for lm in landmarks:
            f.write(f"{lm['x']:.6f} {lm['y']:.6f} {lm.get('z', 0.0):.6f} {lm['cov_xx']:.6e} {lm['cov_xy']:.6e} "
                    f"{lm['cov_yy']:.6e} {lm['existence']:.6f} {lm['id']}\n")

    return [atomic_write(folder / f"{stem}.csv", write_csv),
            write_json(folder / f"{stem}.json", {"landmarks": landmarks}),
            atomic_write(folder / f"{stem}.ply", write_ply)]


def write_coloured_points(path: Path, points: np.ndarray, colours: np.ndarray) -> Path:
    """Points with their RGB colours as a binary PLY (a visual map's sparse points, an RGB-D log's dense map):
    one structured array written whole, which an ASCII loop takes seconds for at a dense map's size."""
    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points[:, 0], points[:, 1], points[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment slamkit coloured points\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return atomic_write_bytes(path, header.encode() + vertex.tobytes())


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Strict JSON (NaN and infinities written as null, which every parser reads)."""
    return atomic_write(path, lambda f: json.dump(_finite(data), f, indent=2, default=_jsonable, allow_nan=False))


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, Inf) replaced by None, through dicts and lists."""
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_finite(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    return value


def write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda f: f.write(text))


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def make_run_folder(root: Path, log_path: Path, now: datetime | None = None) -> Path:
    """``root/<log stem>-<YYYYmmdd-HHMMSS>/`` (suffixed when taken), with ``root/latest`` pointing at it."""
    if root.exists() and not root.is_dir():
        raise BadConfigError(f"--out {root} is a file; give the folder run folders are made in")
    root.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    folder = root / f"{log_path.stem}-{stamp}"
    suffix = 1
    while folder.exists():
        suffix += 1
        folder = root / f"{log_path.stem}-{stamp}-{suffix}"
    folder.mkdir()
    latest = root / "latest"
    temporary = root / f".latest-{os.getpid()}"
    temporary.unlink(missing_ok=True)
    temporary.symlink_to(folder.name)
    os.replace(temporary, latest)
    return folder
