"""Stereo rectification by the CameraInfos' D, R and P: the remap tables follow ROS's convention
(X_rect = R X_raw), a rectified pair passes untouched, and a model OpenCV cannot undo is refused."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pipeline.errors import BadDataError
from pipeline.types import CameraInfo, Image, PixelFormat, SensorFrame, SensorKind
from pipeline.sources.rectify import StereoRectifier, rectify_maps

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
D = np.array([-0.28, 0.07, 0.001, -0.0015, 0.0])


def _turn(degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _info(R: np.ndarray, baseline_m: float = 0.0, distortion: np.ndarray = D, model: str = "plumb_bob") -> CameraInfo:
    P = np.hstack((K, np.array([[-K[0, 0] * baseline_m], [0.0], [0.0]])))
    return CameraInfo(0, "cam", 640, 480, K, distortion, model, P, R)


def test_the_tables_send_each_rectified_pixel_to_where_the_raw_lens_sees_its_ray() -> None:
    R = _turn(2.0)
    map_u, map_v = rectify_maps(_info(R), "test")
    rng = np.random.default_rng(0)
    rect = rng.integers([40, 40], [600, 440], (200, 2))
    rays = np.column_stack((rect, np.ones(len(rect)))) @ np.linalg.inv(K).T  # the rectified camera's rays
    raw, _ = cv2.projectPoints(rays @ R, np.zeros(3), np.zeros(3), K, D)  # X_raw = R^T X_rect, row by row
    raw = raw.reshape(-1, 2)
    found = np.column_stack((map_u[rect[:, 1], rect[:, 0]], map_v[rect[:, 1], rect[:, 0]]))
    assert np.abs(found - raw).max() < 0.01
    assert np.abs(raw - rect).max() > 5  # the lens and the turn move pixels: the test can fail


def _frame(left: CameraInfo, right: CameraInfo) -> SensorFrame:
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    return SensorFrame(index=0, stamp_ns=1, topic="/stereo/left/image", kind=SensorKind.CAMERA,
                       data=Image(1, "left", PixelFormat.MONO8, pixels), T_base_sensor=np.eye(4),
                       camera_info=left, stereo_right=Image(1, "right", PixelFormat.MONO8, pixels.copy()),
                       stereo_right_info=right)


def test_a_raw_pair_is_remapped_and_its_extrinsic_turned_and_a_rectified_pair_passes_untouched() -> None:
    rectifier = StereoRectifier()
    R = _turn(2.0)
    raw = _frame(_info(R), _info(R.T, baseline_m=0.5))
    rectified = rectifier(raw)
    assert not np.array_equal(rectified.data.pixels, raw.data.pixels)
    assert np.allclose(rectified.camera_info.D, 0) and np.allclose(rectified.camera_info.R, np.eye(3))
    assert rectified.stereo_right_info.stereo_baseline_m == pytest.approx(0.5)
    assert np.allclose(rectified.T_base_sensor[:3, :3], R.T)  # the rectified left camera, in the base
    ideal = _frame(_info(np.eye(3), distortion=np.zeros(5)), _info(np.eye(3), 0.5, np.zeros(5)))
    assert rectifier(ideal) is ideal


def test_a_distortion_model_opencv_cannot_undo_is_refused_with_the_fix() -> None:
    frame = _frame(_info(np.eye(3), model="kannala_brandt_9"), _info(np.eye(3), 0.5))
    with pytest.raises(BadDataError, match="kannala_brandt_9.*rectify the images first"):
        StereoRectifier()(frame)


def test_a_calibration_of_another_size_than_its_image_is_refused() -> None:
    frame = _frame(replace(_info(_turn(1.0)), width=1280, height=960), _info(np.eye(3), 0.5))
    with pytest.raises(BadDataError, match="640x480 with a CameraInfo of 1280x960"):
        StereoRectifier()(frame)
