"""PNG figures of a run: the trajectories and the landmark map from above, the error over time."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection  # noqa: E402

_ELLIPSE_SIGMA = float(np.sqrt(5.991))  # the 95% region of a 2D Gaussian


def covariance_ellipses(covariances: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Widths, heights and angles (degrees) of the 95% ellipses of (N, 2, 2) covariances."""
    values, vectors = np.linalg.eigh(covariances)
    values = np.clip(values, 0.0, None)
    widths = 2 * _ELLIPSE_SIGMA * np.sqrt(values[:, 1])
    heights = 2 * _ELLIPSE_SIGMA * np.sqrt(values[:, 0])
    angles = np.degrees(np.arctan2(vectors[:, 1, 1], vectors[:, 0, 1]))
    return widths, heights, angles


_NICE_SCALES = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


def ellipse_scale(widths: np.ndarray, extent_m: float) -> int:
    """How many times the ellipses are drawn larger so the median one is about 1% of the plot's
    extent (1 when they are visible as they are)."""
    median = float(np.median(widths)) if len(widths) else 0.0
    wanted = 0.01 * extent_m / max(median, 1e-9)
    return next((s for s in _NICE_SCALES if s >= wanted), _NICE_SCALES[-1]) if wanted > 1 else 1


def plot_map(path: Path, estimate: np.ndarray, odometry: np.ndarray | None = None, truth: np.ndarray | None = None,
             landmarks: np.ndarray | None = None, landmark_covariances: np.ndarray | None = None,
             true_landmarks: np.ndarray | None = None, title: str = "",
             occupancy: tuple[np.ndarray, tuple[float, float, float, float]] | None = None) -> Path:
    """Trajectories (N, 2) from above over the map: the occupancy grid (probabilities, NaN where
    unobserved, and its extent x0, x1, y0, y1) and the landmarks with their 95% covariance ellipses."""
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    if occupancy is not None:
        probabilities, extent = occupancy
        ax.imshow(_for_display(probabilities), origin="lower", extent=extent, cmap="Greys", vmin=0.0, vmax=1.0,
                  interpolation="nearest", zorder=0)
        ax.set_facecolor("0.88")  # unobserved cells (NaN) show the background: grey, as map_server draws them
    if truth is not None and len(truth):
        ax.plot(truth[:, 0], truth[:, 1], color="0.2", lw=1.2, label="ground truth")
    if odometry is not None and len(odometry):
        ax.plot(odometry[:, 0], odometry[:, 1], color="tab:orange", lw=0.9, alpha=0.8, label="odometry only")
    ax.plot(estimate[:, 0], estimate[:, 1], color="tab:blue", lw=1.2, label="estimate")
    if true_landmarks is not None and len(true_landmarks):
        ax.scatter(true_landmarks[:, 0], true_landmarks[:, 1], marker="x", s=14, color="0.3", label="true landmarks")
    scale = 1
    if landmarks is not None and len(landmarks):
        ax.scatter(landmarks[:, 0], landmarks[:, 1], s=6, color="tab:red", label=f"landmarks ({len(landmarks)})")
        if landmark_covariances is not None:
            widths, heights, angles = covariance_ellipses(landmark_covariances)
            everything = np.vstack([a for a in (estimate, landmarks, truth, odometry) if a is not None and len(a)])
            scale = ellipse_scale(widths, float(np.ptp(everything, axis=0).max()))
            ax.add_collection(EllipseCollection(widths * scale, heights * scale, angles, units="xy", offsets=landmarks,
                                                offset_transform=ax.transData, facecolors="none",
                                                edgecolors="tab:red", linewidths=0.6, alpha=0.7))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    drawn = "" if scale == 1 else f", drawn {scale}x"
    ax.set_title(title or ("trajectory and map" + (f" (ellipses: 95%{drawn})" if landmarks is not None and len(landmarks)
                                                    else "")))
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _for_display(probabilities: np.ndarray, max_side: int = 1200) -> np.ndarray:
    """The grid pooled to at most ``max_side`` cells a side for the figure (880 pixels across), each
    block its most occupied cell (NaN where none was observed): a long drive's grid of millions of
    cells otherwise costs matplotlib seconds and gigabytes to resample into the same pixels."""
    k = int(np.ceil(max(probabilities.shape) / max_side))
    if k <= 1:
        return probabilities
    rows, columns = (-(-n // k) * k for n in probabilities.shape)
    padded = np.full((rows, columns), np.nan)
    padded[:probabilities.shape[0], :probabilities.shape[1]] = probabilities
    blocks = padded.reshape(rows // k, k, columns // k, k)
    observed = np.isfinite(blocks).any(axis=(1, 3))
    pooled = np.where(np.isfinite(blocks), blocks, -np.inf).max(axis=(1, 3))
    return np.where(observed, pooled, np.nan)


def plot_errors(path: Path, times_s: np.ndarray, errors: dict[str, np.ndarray], ylabel: str = "position error [m]") -> Path:
    """Error curves over time, one per estimate."""
    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=110)
    for name, values in errors.items():
        ax.plot(times_s, values, lw=1.0, label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> Path:
    """Save under a temporary name, then rename: an interrupted run never leaves half a PNG."""
    fig.tight_layout()
    temporary = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(temporary)
    plt.close(fig)
    os.replace(temporary, path)
    return path


def plot_scan_features(path: Path, points: np.ndarray, segments: list, observations: dict[str, list], title: str) -> Path:
    """One 2D scan from above: its points, line segments and the point features of each extractor."""
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    ax.scatter(points[:, 0], points[:, 1], s=3, color="0.5", label=f"scan ({len(points)} points)")
    for k, seg in enumerate(segments):
        ax.plot([seg.start[0], seg.end[0]], [seg.start[1], seg.end[1]], color="tab:blue", lw=2,
                label=f"lines ({len(segments)})" if k == 0 else None)
    markers = {"corners": ("s", "tab:red"), "minima": ("o", "tab:green")}
    for name, found in observations.items():
        if name in markers and found:
            xy = np.array([o.z for o in found])
            marker, color = markers[name]
            ax.scatter(xy[:, 0], xy[:, 1], marker=marker, s=40, facecolors="none", edgecolors=color, lw=1.5,
                       label=f"{name} ({len(found)})")
            widths, heights, angles = covariance_ellipses(np.array([o.R for o in found]) * 9)  # 3x the 95% region, to be seen
            ax.add_collection(EllipseCollection(widths, heights, angles, units="xy", offsets=xy,
                                                offset_transform=ax.transData, facecolors="none", edgecolors=color, lw=0.5))
    ax.scatter([0], [0], marker="^", s=60, color="k", label="robot")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (base frame)")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)
