"""Rectifies a stereo pair recorded raw: each image undistorted by its CameraInfo's D and turned by
its R into the common image plane its P describes, as ROS's ``image_proc`` does.

The keypoints downstream take a pair as rectified (matches along the same row, depth f B / d), so a
pair whose CameraInfos give a distortion or a rectifying rotation is remapped here once per frame,
with the two remap tables built once per calibration by OpenCV (imported on first use: every MCAP
source holds a rectifier, and OpenCV costs a fifth of a second to import).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.errors import BadDataError
from pipeline.types import CameraInfo, Image, SensorFrame

_PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "")
_FISHEYE_MODELS = ("equidistant", "fisheye")


def needs_rectification(info: CameraInfo) -> bool:
    """Whether a camera's images must be remapped: its lens has distortion or R turns it."""
    return bool(np.any(info.D)) or not np.allclose(info.R, np.eye(3), atol=1e-9)


def rectified_info(info: CameraInfo) -> CameraInfo:
    """The CameraInfo of the rectified image: K from P, no distortion, no rotation left."""
    P = info.P if np.any(info.P[:, :3]) else np.hstack((info.K, np.zeros((3, 1))))
    return replace(info, K=P[:, :3].copy(), D=np.zeros(5), distortion_model="plumb_bob", P=P.copy(), R=np.eye(3))


def rectify_maps(info: CameraInfo, where: str) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's remap tables from the rectified image to the raw one of this camera."""
    import cv2

    rectified = rectified_info(info)
    size = (info.width, info.height)
    model = info.distortion_model.lower()
    if model in _FISHEYE_MODELS:
        if len(info.D) < 4:
            raise BadDataError(f"{where}: an equidistant (fisheye) CameraInfo needs 4 coefficients in D, got {len(info.D)}")
        return cv2.fisheye.initUndistortRectifyMap(info.K, info.D[:4], info.R, rectified.K, size, cv2.CV_32FC1)
    if model not in _PINHOLE_MODELS:
        raise BadDataError(f"{where}: distortion model '{info.distortion_model}' is not one slamkit can undo (it reads "
                           f"{', '.join(m for m in _PINHOLE_MODELS + _FISHEYE_MODELS if m)}); rectify the images first")
    if len(info.D) not in (0, 4, 5, 8, 12, 14):
        raise BadDataError(f"{where}: D has {len(info.D)} coefficients; OpenCV's models take 4, 5, 8, 12 or 14")
    return cv2.initUndistortRectifyMap(info.K, info.D, info.R, rectified.K, size, cv2.CV_32FC1)


class StereoRectifier:
    """Remaps the frames of a raw stereo pair into a rectified one; keeps the tables of the last calibration."""

    def __init__(self) -> None:
        self._calibration: tuple[bytes, bytes] | None = None
        self._maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def __call__(self, frame: SensorFrame) -> SensorFrame:
        """The frame itself when its pair is rectified already, else the frame with both images
        rectified, their CameraInfos rectified, and the extrinsic of the rectified left camera."""
        left_info, right_info = frame.camera_info, frame.stereo_right_info
        if (left_info is None or right_info is None or frame.stereo_right is None or not isinstance(frame.data, Image)
                or not (needs_rectification(left_info) or needs_rectification(right_info))):
            return frame
        where = f"{frame.topic} frame {frame.index}"
        left_maps, right_maps = self._tables(left_info, right_info, where)
        left = _remapped(frame.data, left_maps, left_info, where)
        right = _remapped(frame.stereo_right, right_maps, right_info, where)
        T_base_sensor = frame.T_base_sensor
        if T_base_sensor is not None:
            # X_rect = R X_raw, so the rectified camera sits at the raw one turned by R^T.
            turn = np.eye(4)
            turn[:3, :3] = left_info.R.T
            T_base_sensor = T_base_sensor @ turn
        return replace(frame, data=left, stereo_right=right, camera_info=rectified_info(left_info),
                       stereo_right_info=rectified_info(right_info), T_base_sensor=T_base_sensor)

    def _tables(self, left: CameraInfo, right: CameraInfo, where: str) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        key = (_calibration_bytes(left), _calibration_bytes(right))
        if key != self._calibration or self._maps is None:
            self._maps = (rectify_maps(left, f"{where} (left CameraInfo)"), rectify_maps(right, f"{where} (right CameraInfo)"))
            self._calibration = key
        return self._maps


def _calibration_bytes(info: CameraInfo) -> bytes:
    return b"".join(a.tobytes() for a in (info.K, info.D, info.R, info.P)) + f"{info.width}x{info.height}".encode()


def _remapped(image: Image, maps: tuple[np.ndarray, np.ndarray], info: CameraInfo, where: str) -> Image:
    import cv2

    height, width = image.pixels.shape[:2]
    if (width, height) != (info.width, info.height):
        raise BadDataError(f"{where}: an image of {width}x{height} with a CameraInfo of {info.width}x{info.height}; "
                           "the calibration must be of the camera that took the image")
    pixels = cv2.remap(image.pixels, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return replace(image, pixels=pixels)
