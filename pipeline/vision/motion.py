"""The relative motion of a camera between two frames from keypoints with depth.

Descriptor matches seed a PnP RANSAC (OpenCV: the 3D points of the first frame against the pixels
of the second); the motion is then refined on the reprojection errors in both images (each frame's
depth checked by the other's pixels, Huber-weighted), and guided matching (every keypoint with
depth projected into the other image and matched by descriptor near where it lands) gathers the
correspondences the ratio test missed before a last refinement. OpenCV has the RANSAC and the
one-sided refinement; the two-sided, guided refinement is the few lines here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.vision.keypoints import Keypoints, best_matches, descriptor_distances, mutual_best_pairs
from pipeline.errors import EstimationError
from pipeline.geometry import invert_pose


@dataclass(frozen=True)
class RelativeMotion:
    """``T_a_b``: the pose of camera b in camera a's optical frame (it maps b's points into a's);
    ``matches`` the correspondences the final refinement used, ``median_px`` their median reprojection error in b."""

    T_a_b: np.ndarray
    matches: int
    ransac_inliers: int
    median_px: float


def _pose(params: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(params[:3]).as_matrix()
    T[:3, 3] = params[3:]
    return T


def _params(T: np.ndarray) -> np.ndarray:
    return np.concatenate((Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]))


def project(T: np.ndarray, points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of ``points`` moved by ``T`` (NaN behind the camera)."""
    p = points @ T[:3, :3].T + T[:3, 3]
    z = np.where(p[:, 2] > 1e-6, p[:, 2], np.nan)
    return np.column_stack((K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]))


def _refine(T_b_a: np.ndarray, a: Keypoints, b: Keypoints, ia: np.ndarray, ib: np.ndarray, K: np.ndarray,
            huber_px: float) -> np.ndarray:
    """T_b_a minimizing the reprojection errors of a's points in b and of b's points in a, in sigmas."""
    in_b = a.has_depth[ia]
    in_a = b.has_depth[ib]
    pa, pb = a.points[ia[in_b]], b.points[ib[in_a]]
    ua, ub = a.pixels[ia[in_a]], b.pixels[ib[in_b]]
    sa, sb = a.sigma_px[ia[in_a], None], b.sigma_px[ib[in_b], None]

    def residuals(params: np.ndarray) -> np.ndarray:
        T = _pose(params)
        back = invert_pose(T)
        return np.concatenate((((project(T, pa, K) - ub) / sb).ravel(), ((project(back, pb, K) - ua) / sa).ravel()))

    solution = least_squares(residuals, _params(T_b_a), loss="huber", f_scale=huber_px)
    return _pose(solution.x)


def guided_pairs(landed: np.ndarray, pixels: np.ndarray, radii: np.ndarray,
                 distance: Callable[[np.ndarray, np.ndarray], np.ndarray], ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) of points that land at ``landed[i]`` within ``radii[j]`` pixels of keypoints at
    ``pixels[j]`` whose descriptors match best both ways and pass the ratio test among those
    candidates; ``distance(i, j)`` gives the descriptor distances of candidate pairs."""
    seen = np.flatnonzero(np.isfinite(landed).all(axis=1))
    if len(seen) == 0 or len(pixels) == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    pairs = cKDTree(landed[seen]).sparse_distance_matrix(
        cKDTree(pixels), float(radii.max()), output_type="ndarray")
    rows, cols = seen[pairs["i"]], pairs["j"]
    near = pairs["v"] <= radii[cols]
    rows, cols = rows[near], cols[near]
    if len(rows) == 0:
        return rows, cols
    return mutual_best_pairs(rows, cols, distance(rows, cols), ratio)


def _guided_matches(T_b_a: np.ndarray, a: Keypoints, b: Keypoints, distances: np.ndarray, K: np.ndarray,
                    radius_px: float, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Guided pairs of a's keypoints, landed in b under T_b_a, and b's."""
    return guided_pairs(project(T_b_a, a.points, K), b.pixels, radius_px * b.sigma_px,
                        lambda rows, cols: distances[rows, cols], ratio)


def relative_motion(a: Keypoints, b: Keypoints, K: np.ndarray, ratio: float = 0.8, min_inliers: int = 20,
                    ransac_px: float = 3.0, guided_radius_px: float = 8.0, guided_rounds: int = 3) -> RelativeMotion:
    """The motion of the camera from frame a to frame b (both with depth where known)."""
    a = a.subset(a.has_depth)  # only a's keypoints with depth can seed or be projected
    distances = descriptor_distances(a.descriptors, b.descriptors, a.norm)
    ia, ib = best_matches(distances, ratio)
    if len(ia) < min_inliers:
        raise EstimationError(f"relative motion: {len(ia)} descriptor matches with depth, fewer than {min_inliers}")
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        a.points[ia], b.pixels[ib], K, None, reprojectionError=ransac_px, iterationsCount=1000, confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP)
    if not found or inliers is None or len(inliers) < min_inliers:
        count = 0 if inliers is None else len(inliers)
        raise EstimationError(f"relative motion: PnP RANSAC kept {count} of {len(ia)} matches, fewer than {min_inliers}")
    inliers = inliers[:, 0]
    T_b_a = _pose(np.concatenate((rvec[:, 0], tvec[:, 0])))
    ja, jb = ia[inliers], ib[inliers]
    T_b_a = _refine(T_b_a, a, b, ja, jb, K, huber_px=1.5)
    for _ in range(guided_rounds):
        ja, jb = _guided_matches(T_b_a, a, b, distances, K, guided_radius_px, ratio=0.9)
        if len(ja) < min_inliers:
            raise EstimationError(f"relative motion: guided matching found {len(ja)} pairs, fewer than {min_inliers}")
        T_b_a = _refine(T_b_a, a, b, ja, jb, K, huber_px=1.5)
    error = np.linalg.norm(project(T_b_a, a.points[ja], K) - b.pixels[jb], axis=1)
    return RelativeMotion(invert_pose(T_b_a), int(len(ja)), int(len(inliers)), float(np.nanmedian(error)))


@dataclass(frozen=True)
class RefinedPose:
    """A motion-only refinement's result: the pose, its information (J^T W J, right perturbation in
    x y z and rotation), and each match's reprojection error in pixels."""

    T_world_cam: np.ndarray
    information: np.ndarray
    pixel_error: np.ndarray


def refine_pose(T_world_cam: np.ndarray, world: np.ndarray, pixels: np.ndarray, sigma_px: np.ndarray,
                depth: np.ndarray, depth_sigma: np.ndarray, K: np.ndarray, huber: float,
                iterations: int = 6) -> RefinedPose:
    """The camera pose minimizing the reprojection errors of ``world`` points at ``pixels`` and, where
    ``depth`` is finite, their depth errors, each in its sigmas and Huber-weighted: Gauss-Newton with
    the analytic Jacobian of a right perturbation T exp(xi) (SciPy's numeric one costs seven
    projections per step, on the odometry's critical path)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    has_depth = np.isfinite(depth)
    T = T_world_cam
    information = np.zeros((6, 6))
    for _ in range(iterations):
        T_cw = invert_pose(T)
        p = world @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = np.maximum(p[:, 2], 1e-6)
        x, y = p[:, 0] / z, p[:, 1] / z
        r_pixels = np.column_stack((fx * x + cx - pixels[:, 0], fy * y + cy - pixels[:, 1])) / sigma_px[:, None]
        r_depth = np.where(has_depth, (z - depth) / depth_sigma, 0.0)
        # d p / d xi for T exp(xi): the point moves by exp(-xi), -I in translation and [p]x in rotation.
        dp = np.zeros((len(p), 3, 6))
        dp[:, :, :3] = -np.eye(3)
        dp[:, 0, 4], dp[:, 0, 5] = -p[:, 2], p[:, 1]
        dp[:, 1, 3], dp[:, 1, 5] = p[:, 2], -p[:, 0]
        dp[:, 2, 3], dp[:, 2, 4] = -p[:, 1], p[:, 0]
        du = np.stack((fx / z, np.zeros_like(z), -fx * x / z), axis=1)
        dv = np.stack((np.zeros_like(z), fy / z, -fy * y / z), axis=1)
        J_u = np.einsum("nk,nkj->nj", du, dp) / sigma_px[:, None]
        J_v = np.einsum("nk,nkj->nj", dv, dp) / sigma_px[:, None]
        J_z = dp[:, 2, :] / np.where(has_depth, depth_sigma, 1.0)[:, None]
        norm_pixels = np.hypot(r_pixels[:, 0], r_pixels[:, 1])
        w_pixels = np.minimum(1.0, huber / np.maximum(norm_pixels, 1e-12))
        w_depth = np.where(has_depth, np.minimum(1.0, huber / np.maximum(np.abs(r_depth), 1e-12)), 0.0)
        information = ((J_u * w_pixels[:, None]).T @ J_u + (J_v * w_pixels[:, None]).T @ J_v
                       + (J_z * w_depth[:, None]).T @ J_z)
        gradient = (J_u.T @ (w_pixels * r_pixels[:, 0]) + J_v.T @ (w_pixels * r_pixels[:, 1])
                    + J_z.T @ (w_depth * r_depth))
        try:
            xi = -np.linalg.solve(information, gradient)
        except np.linalg.LinAlgError:
            break
        T = T @ _pose(np.concatenate((xi[3:], xi[:3])))
        if np.linalg.norm(xi) < 1e-8:
            break
    T_cw = invert_pose(T)
    landed = project(T_cw, world, K)
    return RefinedPose(T, information, np.linalg.norm(landed - pixels, axis=1))
