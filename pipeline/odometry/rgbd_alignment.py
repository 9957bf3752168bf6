"""The camera's motion between two RGB-D frames from all their pixels, where keypoints are too few:
Open3D's RGB-D odometry (Steinbrücker et al. 2011's photometric term with Park et al. 2017's
geometric one), run coarse to fine from the predicted motion.

A bare wall or a blurred frame has no corners to match, but its depth and its shading still say
how the camera moved against the last frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import orthonormalized

_FROM_OPEN3D = np.array([3, 4, 5, 0, 1, 2])  # Open3D's (rotation, translation) -> slamkit's (x, y, z, roll, pitch, yaw)


@dataclass(frozen=True)
class RgbdFrame:
    """What the next frame is aligned against: grey intensities and depth in metres (0: none)."""

    grey: np.ndarray
    depth: np.ndarray


def rgbd_frame(grey: np.ndarray, depth_m: np.ndarray) -> RgbdFrame:
    return RgbdFrame(np.ascontiguousarray(grey, np.uint8), np.ascontiguousarray(np.nan_to_num(depth_m, nan=0.0), np.float32))


def dense_motion(previous: RgbdFrame, current: RgbdFrame, K: np.ndarray, predicted: np.ndarray,
                 max_depth_m: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``T_prev_cur`` (the current camera in the previous one) and its 6x6 information in slamkit's
    order, or None when Open3D's alignment does not converge. Open3D perturbs the motion on the left;
    taken here as a right perturbation of the current pose, which for one frame's motion differs
    by a rotation of a few degrees."""
    import open3d as o3d  # only a frame that keypoints cannot track pays for it

    h, w = current.depth.shape

    def image(frame: RgbdFrame) -> o3d.geometry.RGBDImage:
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(frame.grey), o3d.geometry.Image(frame.depth), depth_scale=1.0, depth_trunc=max_depth_m,
            convert_rgb_to_intensity=True)

    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    option = o3d.pipelines.odometry.OdometryOption(depth_diff_max=0.07, depth_min=0.3, depth_max=max_depth_m)
    # Open3D's motion maps the source's points into the target: with the current frame as the source it is T_prev_cur.
    found, T_prev_cur, information = o3d.pipelines.odometry.compute_rgbd_odometry(
        image(current), image(previous), intrinsic, predicted, o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(),
        option)
    if not found or not np.isfinite(T_prev_cur).all() or not np.isfinite(information).all():
        return None
    if np.allclose(T_prev_cur, predicted, rtol=0.0, atol=1e-12):  # Open3D found nothing to align and says so only thus
        return None
    return orthonormalized(T_prev_cur), information[np.ix_(_FROM_OPEN3D, _FROM_OPEN3D)]
