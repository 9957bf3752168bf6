"""The relative motion of a camera between two frames from keypoints with depth.

Descriptor matches seed a PnP RANSAC (OpenCV: the 3D points of the first frame against the pixels
of the second); the motion is then refined on the reprojection errors in both images (each frame's
depth checked by the other's pixels, Huber-weighted), and guided matching (every keypoint with
depth projected into the other image and matched by descriptor near where it lands) gathers the
correspondences the ratio test missed before a last refinement. OpenCV has the RANSAC and the
one-sided refinement; the two-sided, guided refinement is the few lines here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from features.visual import Keypoints, best_matches, descriptor_distances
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


def _guided_matches(T_b_a: np.ndarray, a: Keypoints, b: Keypoints, distances: np.ndarray, K: np.ndarray,
                    radius_px: float, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs whose descriptors match best (both ways, passing the ratio test) among the keypoints of b
    within ``radius_px`` sigmas of where a's land under T_b_a."""
    landed = project(T_b_a, a.points, K)
    seen = np.flatnonzero(np.isfinite(landed).all(axis=1))
    pairs = cKDTree(landed[seen]).sparse_distance_matrix(
        cKDTree(b.pixels), radius_px * float(b.sigma_px.max()), output_type="ndarray")
    rows, cols = seen[pairs["i"]], pairs["j"]
    near = pairs["v"] <= radius_px * b.sigma_px[cols]
    rows, cols = rows[near], cols[near]
    d = distances[rows, cols]
    by_row = np.lexsort((d, rows))
    first = np.ones(len(by_row), bool)
    first[1:] = rows[by_row][1:] != rows[by_row][:-1]
    best = by_row[first]
    has_second = np.append(~first[1:], False)[first]  # the next pair in row order belongs to the same row
    second_d = np.where(has_second, d[by_row[np.minimum(np.flatnonzero(first) + 1, len(by_row) - 1)]], np.inf)
    best = best[d[best] < ratio * second_d]
    by_col = np.lexsort((d, cols))
    col_first = np.ones(len(by_col), bool)
    col_first[1:] = cols[by_col][1:] != cols[by_col][:-1]
    mutual = np.zeros(len(rows), bool)
    mutual[by_col[col_first]] = True
    best = best[mutual[best]]
    return rows[best], cols[best]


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
