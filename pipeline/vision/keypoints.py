"""ORB and SIFT keypoints lifted to 3D by RGB-D depth or by a rectified stereo pair.

Detection and description are OpenCV's (SURF is patented and not built into
opencv-python-headless, so it is not offered). What OpenCV does not give is written here: the
lift to 3D with a covariance per point from a depth noise model, and the left-right matching of a
rectified pair along its rows (vectorized over all candidate pairs, with a sub-pixel disparity).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np

from pipeline.vision.config import VisualConfig
from pipeline.errors import BadDataError
from pipeline.types import CameraInfo, Image, PixelFormat, SensorFrame

# A camera's optical frame (x right, y down, z forward) in a base frame (x forward, y left, z up):
# the extrinsics used when TF does not give the camera's.
T_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0],
                           [-1.0, 0.0, 0.0, 0.0],
                           [0.0, -1.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Keypoints:
    """Keypoints of one image: ``pixels`` (N, 2), ``descriptors`` (N, D), ``sigma_px`` (N,) their
    position noise, and where depth is known ``points`` (N, 3, camera optical frame, NaN rows
    where not) with ``covariances`` (N, 3, 3)."""

    pixels: np.ndarray
    descriptors: np.ndarray
    sigma_px: np.ndarray
    points: np.ndarray
    covariances: np.ndarray
    norm: int  # cv2.NORM_HAMMING for ORB, cv2.NORM_L2 for SIFT

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.points[:, 2])

    def subset(self, keep: np.ndarray) -> Keypoints:
        """The keypoints selected by an index or mask."""
        return Keypoints(self.pixels[keep], self.descriptors[keep], self.sigma_px[keep], self.points[keep],
                         self.covariances[keep], self.norm)


def make_detector(kind: Literal["orb", "sift"], max_features: int, fast_threshold: int = 20) -> tuple[cv2.Feature2D, int]:
    """The OpenCV detector-descriptor and the norm its descriptors are compared with."""
    if kind == "orb":
        return cv2.ORB_create(nfeatures=max_features, fastThreshold=fast_threshold), cv2.NORM_HAMMING
    return cv2.SIFT_create(nfeatures=max_features), cv2.NORM_L2


def to_gray(image: Image) -> np.ndarray:
    """An 8-bit grey image from a mono or colour one."""
    if image.encoding is PixelFormat.MONO8:
        return image.pixels
    if image.encoding is PixelFormat.RGB8:
        return cv2.cvtColor(image.pixels, cv2.COLOR_RGB2GRAY)
    if image.encoding is PixelFormat.BGR8:
        return cv2.cvtColor(image.pixels, cv2.COLOR_BGR2GRAY)
    raise BadDataError(f"image {image.frame_id}: keypoints need a mono or colour image, got {image.encoding.value}")


def _level_scale(keypoints: Sequence[cv2.KeyPoint], kind: str) -> np.ndarray:
    """How much coarser than the finest level each keypoint was found (its position noise scales so)."""
    octave = np.array([k.octave for k in keypoints], dtype=np.int64)
    if kind == "orb":
        return 1.2 ** octave  # ORB's default scale factor between levels
    level = (octave & 255).astype(np.int8).astype(np.float64)  # SIFT packs the octave in the low byte
    return 2.0 ** level


def detect(gray: np.ndarray, kind: Literal["orb", "sift"], config: VisualConfig,
           mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Pixels (N, 2), descriptors, position sigmas (N,) and the descriptor norm of one grey image."""
    detector, norm = make_detector(kind, config.max_features)
    found, descriptors = detector.detectAndCompute(gray, mask)
    if kind == "orb" and len(found) < config.weak_texture_share * config.max_features:
        # A weakly textured or blurred image: FAST's corners again at a lower contrast, as ORB-SLAM does.
        detector, norm = make_detector(kind, config.max_features, config.weak_fast_threshold)
        found, descriptors = detector.detectAndCompute(gray, mask)
    if descriptors is None or not found:
        width = 32 if kind == "orb" else 128
        return (np.empty((0, 2)), np.empty((0, width), np.uint8 if kind == "orb" else np.float32),
                np.empty(0), norm)
    pixels = np.array([k.pt for k in found], dtype=np.float64)
    return pixels, descriptors, config.pixel_sigma * _level_scale(found, kind), norm


def back_project(pixels: np.ndarray, depth: np.ndarray, sigma_px: np.ndarray, sigma_z: np.ndarray,
                 K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) of pixels at depths, and their covariances J diag(su², sv², sz²) Jᵀ with J the
    back-projection's Jacobian in (u, v, z)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = (pixels[:, 0] - cx) / fx
    y = (pixels[:, 1] - cy) / fy
    points = np.column_stack((x * depth, y * depth, depth))
    J = np.zeros((len(depth), 3, 3))
    J[:, 0, 0] = depth / fx
    J[:, 0, 2] = x
    J[:, 1, 1] = depth / fy
    J[:, 1, 2] = y
    J[:, 2, 2] = 1.0
    variances = np.column_stack((sigma_px ** 2, sigma_px ** 2, sigma_z ** 2))
    return points, np.einsum("nij,nj,nkj->nik", J, variances, J)


def depth_at(pixels: np.ndarray, depth_m: np.ndarray, config: VisualConfig) -> np.ndarray:
    """The depth under each pixel, NaN where there is none, it is out of range, or it lies on an edge."""
    h, w = depth_m.shape
    iu = np.clip(np.rint(pixels[:, 0]).astype(np.int64), 1, w - 2)
    iv = np.clip(np.rint(pixels[:, 1]).astype(np.int64), 1, h - 2)
    window = np.stack([depth_m[iv + dv, iu + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1)
    z = window[:, 4]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN window's median is NaN, refused below
        median = np.nanmedian(window, axis=1)
    good = (np.abs(z - median) <= config.depth_edge_tolerance * z) & (z >= config.min_depth_m) & (z <= config.max_depth_m)
    return np.where(good, z, np.nan)


def undistort(pixels: np.ndarray, K: np.ndarray, D: np.ndarray | None) -> np.ndarray:
    """Pixels of an ideal pinhole camera with the same K, where the lens has distortion D (plumb bob)."""
    if D is None or len(pixels) == 0 or not np.any(D):
        return pixels
    return cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)


def rgbd_keypoints(gray: np.ndarray, depth_m: np.ndarray, K: np.ndarray, kind: Literal["orb", "sift"],
                   config: VisualConfig, D: np.ndarray | None = None) -> Keypoints:
    """Keypoints of an image with a registered depth image (same size, metres, NaN where unknown);
    their pixels are undistorted by D (the depth is read where they were found)."""
    if depth_m.shape != gray.shape[:2]:
        raise BadDataError(f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]} but the colour image is "
                           f"{gray.shape[1]}x{gray.shape[0]}; slamkit needs depth registered to the colour camera")
    found, descriptors, sigma_px, norm = detect(gray, kind, config)
    z = depth_at(found, depth_m, config)
    pixels = undistort(found, K, D)
    a, b = config.depth_sigma_m
    points, covariances = back_project(pixels, z, sigma_px, a + b * (z - 0.4) ** 2, K)
    return Keypoints(pixels, descriptors, sigma_px, points, covariances, norm)


def descriptor_distances(a: np.ndarray, b: np.ndarray, norm: int) -> np.ndarray:
    """All pairwise descriptor distances (len(a), len(b)), float32: Hamming for binary descriptors,
    Euclidean otherwise, both as one matrix product (|a|² + |b|² - 2 a·b over bits or values)."""
    if norm == cv2.NORM_HAMMING:
        a = np.unpackbits(a, axis=1)
        b = np.unpackbits(b, axis=1)
    a = a.astype(np.float32)
    b = b.astype(np.float32)
    squared = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * (a @ b.T)
    squared = np.maximum(squared, 0.0)
    return squared if norm == cv2.NORM_HAMMING else np.sqrt(squared)


def best_matches(distances: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the mutual nearest neighbours that pass Lowe's ratio test
    (infinite distances are pairs ruled out beforehand)."""
    if distances.shape[0] == 0 or distances.shape[1] < 2:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    nearest_two = np.argpartition(distances, 1, axis=1)[:, :2]
    rows = np.arange(len(distances))
    d = distances[rows[:, None], nearest_two]
    order = np.argsort(d, axis=1)
    best = nearest_two[rows, order[:, 0]]
    d_best, d_second = d[rows, order[:, 0]], d[rows, order[:, 1]]
    passes = np.isfinite(d_best) & (d_best < ratio * d_second)
    mutual = np.argmin(distances, axis=0)[best] == rows
    keep = passes & mutual
    return rows[keep], best[keep]


def stereo_keypoints(left: np.ndarray, right: np.ndarray, K: np.ndarray, baseline_m: float,
                     kind: Literal["orb", "sift"], config: VisualConfig) -> Keypoints:
    """Keypoints of the left image of a rectified pair, with depth f B / d where a right keypoint
    on the same row matches (d the disparity, refined to sub-pixel on the image rows)."""
    if baseline_m <= 0:
        raise BadDataError(f"stereo baseline must be positive, got {baseline_m} m")
    pixels, descriptors, sigma_px, norm = detect(left, kind, config)
    right_pixels, right_descriptors, _, _ = detect(right, kind, config)
    rows, cols = _row_band_pairs(pixels, right_pixels, config.max_row_offset_px * sigma_px)
    disparity = pixels[rows, 0] - right_pixels[cols, 0]
    keep = (disparity > 0) & (disparity <= config.max_disparity_px)
    rows, cols = rows[keep], cols[keep]
    rows, cols = mutual_best_pairs(rows, cols, pair_distances(descriptors[rows], right_descriptors[cols], norm),
                                   config.match_ratio)
    d = refine_disparity(left, right, pixels[rows], pixels[rows, 0] - right_pixels[cols, 0])
    z = np.full(len(pixels), np.nan)
    z[rows] = np.where(d >= config.min_disparity_px, K[0, 0] * baseline_m / np.maximum(d, 1e-9), np.nan)
    z[z < config.min_depth_m] = np.nan
    sigma_z = z ** 2 / (K[0, 0] * baseline_m) * config.disparity_sigma_px
    points, covariances = back_project(pixels, z, sigma_px, sigma_z, K)
    return Keypoints(pixels, descriptors, sigma_px, points, covariances, norm)


def _row_band_pairs(left: np.ndarray, right: np.ndarray, half_width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (left, right) pair of keypoints whose rows differ by at most the left's ``half_width``:
    the right keypoints sorted by row, each left one's band found by binary search."""
    order = np.argsort(right[:, 1], kind="stable")
    v = right[order, 1]
    start = np.searchsorted(v, left[:, 1] - half_width, side="left")
    stop = np.searchsorted(v, left[:, 1] + half_width, side="right")
    counts = stop - start
    rows = np.repeat(np.arange(len(left)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return rows, order[np.repeat(start, counts) + offsets]


def refine_disparity(left: np.ndarray, right: np.ndarray, pixels: np.ndarray, disparity: np.ndarray,
                     half_window: int = 5, search: int = 2) -> np.ndarray:
    """Sub-pixel disparities: the sum of absolute differences of a patch around each left pixel
    against the right image shifted by d-search..d+search, and a parabola through its minimum."""
    h, w = left.shape
    offsets = np.arange(-half_window, half_window + 1)
    u = np.rint(pixels[:, 0]).astype(np.int64)
    v = np.rint(pixels[:, 1]).astype(np.int64)
    d0 = np.rint(disparity).astype(np.int64)
    inside = ((v - half_window >= 0) & (v + half_window < h) & (u - half_window >= 0) & (u + half_window < w)
              & (u - d0 - search - half_window >= 0) & (u - d0 + search + half_window < w))
    refined = np.asarray(disparity, dtype=np.float64).copy()
    if not inside.any():
        return refined
    iu, iv, idl = u[inside], v[inside], d0[inside]
    rows = iv[:, None, None] + offsets[None, :, None]
    cols = iu[:, None, None] + offsets[None, None, :]
    patch = left[rows, cols].astype(np.float32)
    shifts = np.arange(-search, search + 1)
    costs = np.stack([np.abs(patch - right[rows, cols - (idl + s)[:, None, None]].astype(np.float32)).sum(axis=(1, 2))
                      for s in shifts], axis=1)
    k = np.clip(np.argmin(costs, axis=1), 1, len(shifts) - 2)
    n = np.arange(len(k))
    c_minus, c0, c_plus = costs[n, k - 1], costs[n, k], costs[n, k + 1]
    curvature = c_minus - 2 * c0 + c_plus
    step = np.where(curvature > 0, 0.5 * (c_minus - c_plus) / np.where(curvature > 0, curvature, 1.0), 0.0)
    refined[inside] = idl + shifts[k] + np.clip(step, -1.0, 1.0)
    return refined


def camera_info_from_k(K: np.ndarray, width: int, height: int, baseline_m: float = 0.0,
                       frame_id: str = "camera", stamp_ns: int = 0) -> CameraInfo:
    """A CameraInfo for an undistorted pinhole camera (a rectified right camera when ``baseline_m``)."""
    P = np.zeros((3, 4))
    P[:, :3] = K
    P[0, 3] = -K[0, 0] * baseline_m
    return CameraInfo(stamp_ns, frame_id, width, height, K, np.zeros(5), "plumb_bob", P)


def frame_keypoints(frame: SensorFrame, kind: Literal["orb", "sift"], config: VisualConfig) -> Keypoints:
    """A camera frame's keypoints lifted by its depth image (RGB-D) or by its right image (stereo)."""
    image = frame.data
    if not isinstance(image, Image):
        raise BadDataError(f"{frame.topic} frame {frame.index}: {kind} keypoints are found in images")
    info = frame.camera_info
    if info is None:
        raise BadDataError(f"{frame.topic} frame {frame.index}: {kind} keypoints need the camera's intrinsics "
                           "(set source.camera_info_topic)")
    fx, fy = float(info.K[0, 0]), float(info.K[1, 1])
    if not (np.isfinite(info.K).all() and fx != 0 and fy != 0):
        raise BadDataError(f"{frame.topic} frame {frame.index}: its CameraInfo has fx={fx}, fy={fy} (an uncalibrated "
                           "camera); calibrate it, or give the intrinsics with --set source.camera_intrinsics=[fx,fy,cx,cy]")
    if frame.depth is not None:
        return rgbd_keypoints(to_gray(image), frame.depth.depth_m(), info.K, kind, config, info.D)
    if frame.stereo_right is not None and frame.stereo_right_info is not None:
        baseline = frame.stereo_right_info.stereo_baseline_m
        return stereo_keypoints(to_gray(image), to_gray(frame.stereo_right), info.K, baseline, kind, config)
    raise BadDataError(f"{frame.topic} frame {frame.index}: {kind} keypoints need a depth image or the right image of "
                       "a stereo pair with each image (set source.depth_topic or source.stereo_right_topic)")


def pair_distances(a: np.ndarray, b: np.ndarray, norm: int) -> np.ndarray:
    """Descriptor distances of row-paired descriptors a[i], b[i] (Hamming for binary ones, else Euclidean):
    for the few candidate pairs of a guided search, without the full matrix."""
    if norm == cv2.NORM_HAMMING:
        words = np.uint64 if a.shape[1] % 8 == 0 else np.uint8  # 64 bits a popcount where the width allows
        xor = np.bitwise_xor(np.ascontiguousarray(a).view(words), np.ascontiguousarray(b).view(words))
        return np.bitwise_count(xor).sum(axis=1, dtype=np.float32)
    return np.linalg.norm(a.astype(np.float32) - b.astype(np.float32), axis=1)


def mutual_best_pairs(rows: np.ndarray, cols: np.ndarray, d: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Of candidate pairs (rows[k], cols[k]) at descriptor distance d[k], those best for their row and
    for their column that pass the ratio test against the row's second-best candidate."""
    if len(rows) == 0:
        return rows, cols
    # One argsort of (group, distance) folded into a float key: twice as fast as lexsort's two keys.
    span = float(d.max()) + 1.0
    by_row = np.argsort(rows * span + d)
    first = np.ones(len(by_row), bool)
    first[1:] = rows[by_row][1:] != rows[by_row][:-1]
    best = by_row[first]
    has_second = np.append(~first[1:], False)[first]  # the next pair in row order belongs to the same row
    second_d = np.where(has_second, d[by_row[np.minimum(np.flatnonzero(first) + 1, len(by_row) - 1)]], np.inf)
    best = best[d[best] < ratio * second_d]
    by_col = np.argsort(cols * span + d)
    col_first = np.ones(len(by_col), bool)
    col_first[1:] = cols[by_col][1:] != cols[by_col][:-1]
    mutual = np.zeros(len(rows), bool)
    mutual[by_col[col_first]] = True
    best = best[mutual[best]]
    return rows[best], cols[best]
