"""A planar world of point landmarks of any size, written as a landmark log in GTSAM's ``load2D``
text format (Victoria Park's), with its exact truth beside it.

The robot drives a serpentine over a square whose side grows with the landmark count (a constant
density), then drives it again backwards, so every place is revisited; each step's control and
each sighting carry Gaussian noise. The log states the noise it was drawn with, times
``stated_noise_scale`` (a log that misstates its noise). Everything is in the frame of the first
pose, where the controls start. Beside ``world.txt`` go
``world.truth.tum`` (the true pose of every frame, stamped as ``slamkit run`` stamps the frames:
frame k at k seconds) and ``world.landmarks.csv`` (id, x, y). This is what the FastSLAM, SEIF,
submap, EKF and graph backends are scaled and compared on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.geometry import wrap_angle
from pipeline.outputs import write_text


class LandmarkWorldConfig(BaseModel):
    """A landmark world (``slamkit simulate --landmarks N --out world.txt``, ``--set KEY=VALUE``)."""

    model_config = ConfigDict(extra="forbid")

    landmarks: int = Field(1000, ge=1, description="Landmarks in the world")
    seed: int = Field(0, description="Seed of the world and every noise")
    spacing_m: float = Field(8.0, gt=0, description="Mean distance between neighbouring landmarks (the density)")
    lane_m: float = Field(20.0, gt=0, description="Distance between the serpentine's lanes")
    step_m: float = Field(1.0, gt=0, description="Distance driven per frame")
    steps: int | None = Field(None, ge=1, description="Frames to write; None: the serpentine forth and back")
    view_range_m: float = Field(15.0, gt=0, description="Landmarks within this range are seen")
    view_fov_deg: float = Field(180.0, gt=0, le=360, description="Field of view, centred ahead")
    control_sigma: tuple[float, float, float] = Field(
        (0.02, 0.005, 0.002), description="Standard deviation of each step's dx, dy (m) and dtheta (rad)")
    observation_sigma_m: float = Field(
        0.2, gt=0, description="Standard deviation of a sighting's range (m); its bearing's is this / sqrt(10) in radians, "
        "as GTSAM's load2D reads the variance the log states")
    stated_noise_scale: float = Field(
        1.0, gt=0, description="The log states its noise's standard deviations times this (0.2: five times too small)")


@dataclass(frozen=True)
class LandmarkWorld:
    """What was written: the true poses (K, 3), the landmarks (N, 2) and the sightings' count."""

    poses: np.ndarray
    landmarks: np.ndarray
    sightings: int


def _route(side: float, lane: float) -> np.ndarray:
    """The serpentine's corners over a square of ``side``, forth and then back."""
    ys = np.arange(lane / 2, side, lane) if side > lane else np.array([side / 2])
    corners = []
    for k, y in enumerate(ys):
        xs = (0.0, side) if k % 2 == 0 else (side, 0.0)
        corners += [(xs[0], y), (xs[1], y)]
    forth = np.array(corners)
    return np.concatenate((forth, forth[-2::-1]))


def _poses_along(corners: np.ndarray, step: float, count: int | None) -> np.ndarray:
    """Poses every ``step`` metres along the corners, heading along the path (K, 3)."""
    segments = np.diff(corners, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    keep = lengths > 1e-9
    corners = np.concatenate((corners[:1], corners[1:][keep]))
    segments, lengths = segments[keep], lengths[keep]
    travelled = np.concatenate(([0.0], np.cumsum(lengths)))
    total = travelled[-1]
    count = count or int(total // step) + 1
    at = np.minimum(np.arange(count) * step, total)
    segment = np.clip(np.searchsorted(travelled, at, side="right") - 1, 0, len(segments) - 1)
    fraction = (at - travelled[segment]) / lengths[segment]
    xy = corners[segment] + fraction[:, None] * segments[segment]
    heading = np.arctan2(segments[segment, 1], segments[segment, 0])
    return np.column_stack((xy, heading))


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each motion from poses a to poses b (K, 3) in the frame of a."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(b[:, 2] - a[:, 2])))


def _sighted(z: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """Robot-frame points ``z`` (K, 2) seen with noise as ``load2D`` reads a stated variance sigma^2: range
    noise sigma (m) and bearing noise sigma / sqrt(10) (rad), so a log means what GTSAM and slamkit read."""
    r, b = np.hypot(z[:, 0], z[:, 1]), np.arctan2(z[:, 1], z[:, 0])
    r = r + rng.normal(0.0, sigma_m, len(z))
    b = b + rng.normal(0.0, sigma_m / np.sqrt(10.0), len(z))
    return np.column_stack((r * np.cos(b), r * np.sin(b)))


def simulate_landmark_world(config: LandmarkWorldConfig, out: Path) -> LandmarkWorld:
    """Write the world's landmark log to ``out`` and its truth beside it."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(config.seed)
    side = config.spacing_m * np.sqrt(config.landmarks)
    landmarks = rng.uniform(0.0, side, (config.landmarks, 2))
    poses = _poses_along(_route(side, config.lane_m), config.step_m, config.steps)
    if config.steps is not None and len(poses) < config.steps:  # past the route's end: stand still
        poses = np.concatenate((poses, np.repeat(poses[-1:], config.steps - len(poses), axis=0)))
    # In the frame of the first pose, where the log's controls and every estimator start.
    c0, s0 = np.cos(poses[0, 2]), np.sin(poses[0, 2])
    to_start = np.array([[c0, s0], [-s0, c0]])
    landmarks = (landmarks - poses[0, :2]) @ to_start.T
    poses = np.column_stack(((poses[:, :2] - poses[0, :2]) @ to_start.T, wrap_angle(poses[:, 2] - poses[0, 2])))
    controls = _relative(poses[:-1], poses[1:]) + rng.normal(0.0, config.control_sigma, (len(poses) - 1, 3))
    stated = config.stated_noise_scale**2
    c11, c22, c33 = (np.square(config.control_sigma) * stated).tolist()
    r = config.observation_sigma_m**2 * stated
    tree = cKDTree(landmarks)
    half_fov = np.radians(config.view_fov_deg) / 2
    lines: list[str] = []
    sightings = 0
    for k, pose in enumerate(poses):
        if k:
            dx, dy, dtheta = controls[k - 1]
            lines.append(f"ODOMETRY {k - 1} {k} {dx:.6f} {dy:.6f} {dtheta:.7f} {c11:.6g} 0 0 {c22:.6g} 0 {c33:.6g}")
        near = np.array(tree.query_ball_point(pose[:2], config.view_range_m), dtype=np.int64)
        if len(near) == 0:
            continue
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = landmarks[near] - pose[:2]
        z = np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]))
        seen = np.abs(np.arctan2(z[:, 1], z[:, 0])) <= half_fov
        z = _sighted(z[seen], config.observation_sigma_m, rng)
        for landmark, (x, y) in zip(near[seen], z):
            lines.append(f"LANDMARK {k} {landmark} {x:.5f} {y:.5f} {r:.6g} 0 {r:.6g}")
        sightings += len(z)
    if len(poses) == 1:  # the format needs a line: one odometry step of no motion
        lines.insert(0, f"ODOMETRY 0 1 0 0 0 {c11:.6g} 0 0 {c22:.6g} 0 {c33:.6g}")
    write_text(out, "\n".join(lines) + "\n")
    stem = out.with_suffix("")
    quaternion = np.column_stack((np.zeros((len(poses), 2)), np.sin(poses[:, 2] / 2), np.cos(poses[:, 2] / 2)))
    truth = np.column_stack((np.arange(len(poses), dtype=float), poses[:, :2], np.zeros(len(poses)), quaternion))
    write_text(Path(f"{stem}.truth.tum"), "\n".join(" ".join(f"{v:.9f}" for v in row) for row in truth) + "\n")
    write_text(Path(f"{stem}.landmarks.csv"),
               "id,x,y\n" + "\n".join(f"{i},{x:.6f},{y:.6f}" for i, (x, y) in enumerate(landmarks)) + "\n")
    return LandmarkWorld(poses, landmarks, sightings)
