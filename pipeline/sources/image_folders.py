"""Folders of camera images as SensorFrames, in the two layouts visual SLAM users have on disk.

- A TUM RGB-D sequence: ``rgb.txt`` and ``depth.txt`` (``stamp file`` a line), the images they name
  (colour PNG, 16-bit depth PNG at 5,000 units per metre, registered to the colour camera) and
  ``groundtruth.txt`` (``stamp tx ty tz qx qy qz qw``, the colour camera in the mocap frame). Colour
  and depth are paired by nearest stamp within 0.02 s, as TUM's ``associate.py`` does.
- A KITTI odometry sequence's grey stereo pair: ``image_0`` and ``image_1`` (rectified), ``calib.txt``
  (``P0``, ``P1``), ``times.txt``, and the left camera's poses in ``poses.txt`` beside them or in
  KITTI's ``../../poses/<sequence>.txt``.

The camera is the base (its poses are what both datasets' ground truth gives). Images are read one
frame at a time; an image that cannot be read is skipped with a warning and counted.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.errors import BadLogError
from pipeline.geometry import interpolate_pose, pose_from_translation_quat
from pipeline.sources.config import SourceConfig
from pipeline.sources.scan_folder import find_kitti_poses, parse_numbers, read_times
from pipeline.types import CameraInfo, Image, PixelFormat, PoseStamped, SensorFrame, SensorKind

log = logging.getLogger(__name__)

_TUM_PAIRING_NS = 20_000_000  # associate.py's default max_difference, 0.02 s
_TUM_DEPTH_UNITS_PER_M = 5000.0
_MAX_TRUTH_GAP_NS = 100_000_000  # truth is interpolated between samples at most 0.1 s apart
# TUM's published intrinsics and distortion (k1 k2 p1 p2 k3) of each Kinect, by the sequence's name;
# its depth images are registered to the colour camera, whose images fr1 and fr2 are not undistorted.
TUM_CAMERAS: dict[str, tuple[tuple[float, float, float, float], tuple[float, ...]]] = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
TUM_DEFAULT_CAMERA = ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0))  # TUM's "ROS default"


def image_folder_kind(path: Path) -> str | None:
    """"tum" for a TUM RGB-D sequence, "kitti_stereo" for a KITTI one's image_0/image_1, else None."""
    if not path.is_dir():
        return None
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if (path / "image_0").is_dir() and (path / "image_1").is_dir():
        return "kitti_stereo"
    return None


def _imread(path: Path, mode: str) -> np.ndarray | None:
    """An image file as "colour" (BGR), "grey" or "depth" (as stored); None when OpenCV cannot read it."""
    import cv2  # only an image folder pays for OpenCV

    flags = {"colour": cv2.IMREAD_COLOR, "grey": cv2.IMREAD_GRAYSCALE, "depth": cv2.IMREAD_UNCHANGED}[mode]
    return cv2.imread(str(path), flags)


def _stamped_files(list_path: Path) -> list[tuple[int, Path]]:
    """``stamp file`` lines of a TUM list (comments skipped), stamps in nanoseconds, in time order."""
    rows = []
    for number, line in enumerate(list_path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise BadLogError(f"{list_path}:{number}: expected 'stamp file', got {line!r}")
        stamp = parse_numbers(list_path, parts[0], number, 1)[0]
        rows.append((int(round(stamp * 1e9)), list_path.parent / parts[1]))
    if not rows:
        raise BadLogError(f"{list_path}: lists no images")
    stamps = [s for s, _ in rows]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        log.warning("%s: stamps out of order; the images are read in time order", list_path)
        rows.sort(key=lambda row: row[0])
    return rows


def _tum_truth(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Stamps (ns) and poses of a TUM ground-truth file, or None when there is none."""
    if not path.is_file():
        return None
    stamps, poses = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        v = parse_numbers(path, line, number, 8)
        stamps.append(int(round(v[0] * 1e9)))
        poses.append(pose_from_translation_quat(v[1:4], np.array([v[7], v[4], v[5], v[6]])))
    order = np.argsort(stamps, kind="stable")
    return np.array(stamps, np.int64)[order], np.array(poses)[order]


def _truth_at(truth: tuple[np.ndarray, np.ndarray] | None, stamp: int) -> PoseStamped | None:
    """The true pose interpolated at ``stamp`` between samples at most 0.1 s apart, else None."""
    if truth is None:
        return None
    stamps, poses = truth
    k = int(np.searchsorted(stamps, stamp))
    if k < len(stamps) and stamps[k] == stamp:
        return PoseStamped(stamp, "world", poses[k])
    if k == 0 or k == len(stamps) or stamps[k] - stamps[k - 1] > _MAX_TRUTH_GAP_NS:
        return None
    fraction = (stamp - stamps[k - 1]) / (stamps[k] - stamps[k - 1])
    return PoseStamped(stamp, "world", interpolate_pose(poses[k - 1], poses[k], fraction))


def _camera_info(K: np.ndarray, D: np.ndarray, width: int, height: int, frame_id: str, stamp: int,
                 baseline_m: float = 0.0) -> CameraInfo:
    P = np.zeros((3, 4))
    P[:, :3] = K
    P[0, 3] = -K[0, 0] * baseline_m
    return CameraInfo(stamp, frame_id, width, height, K, D, "plumb_bob", P)


def _matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class TumRgbdSource:
    """SensorFrames of a TUM RGB-D folder: colour (BGR8) with its paired depth (16UC1) and intrinsics."""

    def __init__(self, path: Path, config: SourceConfig) -> None:
        self.path, self.config = path, config
        self.kind = SensorKind.CAMERA
        self.primary_topic = f"{path.name}/rgb"
        colour = _stamped_files(path / "rgb.txt")
        depth = _stamped_files(path / "depth.txt")
        depth_stamps = np.array([s for s, _ in depth], np.int64)
        self.pairs: list[tuple[int, Path, Path]] = []
        for stamp, file in colour:
            k = int(np.argmin(np.abs(depth_stamps - stamp)))
            if abs(int(depth_stamps[k]) - stamp) <= _TUM_PAIRING_NS:
                self.pairs.append((stamp, file, depth[k][1]))
        if not self.pairs:
            raise BadLogError(f"{path}: no colour image has a depth image within 0.02 s (rgb.txt against depth.txt)")
        self.unpaired = len(colour) - len(self.pairs)
        if self.unpaired:
            log.warning("%s: %d colour images have no depth image within 0.02 s and are left out", path, self.unpaired)
        self.frame_count: int | None = len(self.pairs)
        self.truth = _tum_truth(path / "groundtruth.txt")
        self.K, self.D = self._intrinsics()
        self.units = config.depth_units_per_m or _TUM_DEPTH_UNITS_PER_M
        self.unreadable = 0

    def _intrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        if self.config.camera_intrinsics is not None:
            return _matrix(*self.config.camera_intrinsics), np.array(self.config.camera_distortion or (0.0,) * 5)
        name = str(self.path.resolve()).lower()
        found = next((camera for key, camera in TUM_CAMERAS.items() if key in name), None)
        if found is None:
            found = TUM_DEFAULT_CAMERA
            log.warning("%s: the folder's name names no TUM camera (freiburg1/2/3): TUM's default intrinsics "
                        "fx=fy=525, cx=319.5, cy=239.5 are used; set source.camera_intrinsics if they are not the "
                        "camera's", self.path)
        (fx, fy, cx, cy), D = found
        return _matrix(fx, fy, cx, cy), np.array(D)

    def __iter__(self) -> Iterator[SensorFrame]:
        index = 0
        for stamp, colour_file, depth_file in self.pairs:
            colour, depth = _imread(colour_file, "colour"), _imread(depth_file, "depth")
            if colour is None or depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
                self.unreadable += 1
                log.warning("%s / %s: unreadable, or the depth is not a 16-bit single-channel PNG; frame skipped",
                            colour_file, depth_file)
                continue
            h, w = colour.shape[:2]
            yield SensorFrame(
                index, stamp, self.primary_topic, SensorKind.CAMERA, Image(stamp, "camera", PixelFormat.BGR8, colour),
                T_base_sensor=np.eye(4), ground_truth=_truth_at(self.truth, stamp),
                camera_info=_camera_info(self.K, self.D, w, h, "camera", stamp),
                depth=Image(stamp, "camera", PixelFormat.DEPTH_16UC1, depth, self.units))
            index += 1


def _kitti_projections(path: Path) -> dict[str, np.ndarray]:
    """The 3x4 projection matrices of a KITTI ``calib.txt`` by name (P0..P3)."""
    if not path.is_file():
        raise BadLogError(f"{path}: missing; a KITTI stereo folder needs its calib.txt (P0 and P1)")
    found = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("P0", "P1", "P2", "P3"):
            found[key.strip()] = parse_numbers(path, rest, number, 12).reshape(3, 4)
    if "P0" not in found or "P1" not in found:
        raise BadLogError(f"{path}: no P0 and P1 lines (the left and right grey cameras' projections)")
    return found


class KittiStereoSource:
    """SensorFrames of a KITTI odometry sequence's rectified grey pair: left (MONO8) with the right image."""

    def __init__(self, path: Path, config: SourceConfig) -> None:
        self.path = path
        self.kind = SensorKind.CAMERA
        self.primary_topic = f"{path.name}/image_0"
        self.left = sorted((path / "image_0").glob("*.png"))
        self.right = {f.name: f for f in (path / "image_1").glob("*.png")}
        if not self.left:
            raise BadLogError(f"{path / 'image_0'}: no PNG images")
        P = _kitti_projections(path / "calib.txt")
        self.K = P["P0"][:, :3].copy() if config.camera_intrinsics is None else _matrix(*config.camera_intrinsics)
        self.baseline_m = float(P["P0"][0, 3] - P["P1"][0, 3]) / self.K[0, 0]
        if self.baseline_m <= 0:
            raise BadLogError(f"{path / 'calib.txt'}: P1 is not to the right of P0 (baseline {self.baseline_m:.3f} m)")
        self.stamps = self._stamps()
        self.frame_count: int | None = len(self.left)
        self.truth = find_kitti_poses(path, len(self.left), "images")
        self.unreadable = 0

    def _stamps(self) -> list[int]:
        stamps = read_times(self.path, len(self.left), "images")
        if stamps is None:
            log.warning("%s: no times.txt; frames are stamped 0.1 s apart (KITTI's 10 Hz)", self.path)
            return [k * 100_000_000 for k in range(len(self.left))]
        return stamps

    def __iter__(self) -> Iterator[SensorFrame]:
        index = 0
        for k, (left_file, stamp) in enumerate(zip(self.left, self.stamps)):
            right_file = self.right.get(left_file.name)
            left = _imread(left_file, "grey")
            right = None if right_file is None else _imread(right_file, "grey")
            if left is None or right is None or left.shape != right.shape:
                self.unreadable += 1
                log.warning("%s: unreadable, or no right image of its size in image_1; frame skipped", left_file)
                continue
            h, w = left.shape
            truth = None if self.truth is None else PoseStamped(stamp, "world", self.truth[k])
            D = np.zeros(5)
            yield SensorFrame(
                index, stamp, self.primary_topic, SensorKind.CAMERA, Image(stamp, "camera_0", PixelFormat.MONO8, left),
                T_base_sensor=np.eye(4), ground_truth=truth,
                camera_info=_camera_info(self.K, D, w, h, "camera_0", stamp),
                stereo_right=Image(stamp, "camera_1", PixelFormat.MONO8, right),
                stereo_right_info=_camera_info(self.K, D, w, h, "camera_1", stamp, self.baseline_m))
            index += 1
