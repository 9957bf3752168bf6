"""A small planar landmark world for the estimator tests: a robot on a circle among point landmarks."""

from __future__ import annotations

import numpy as np

from pipeline.motion_models import compose_motion
from pipeline.geometry import planar_pose
from pipeline.sources.landmark_log import planar_control_covariance
from pipeline.evaluation import RunTruth, accuracy, hide_ids
from pipeline.types import Estimate, EstimatorInput, LandmarkFrame, LandmarkObservation, OdometryStep

CONTROL_VARIANCES = np.array([1e-4, 4e-6, 2e-5])  # dx, dy, dtheta per step


def scattered_landmarks(rng: np.random.Generator, count: int, half_width: float, min_separation: float) -> np.ndarray:
    """``count`` points in a square, no two closer than ``min_separation`` (like trees in a park)."""
    points: list[np.ndarray] = []
    while len(points) < count:
        p = rng.uniform(-half_width, half_width, 2)
        if all(np.linalg.norm(p - q) >= min_separation for q in points):
            points.append(p)
    return np.array(points)


def circle_world(steps: int, seed: int = 1, landmarks: int = 60, obs_variance: float = 0.1, view_range: float = 15.0,
                 with_ids: bool = True, clutter: list[tuple[int, np.ndarray]] | None = None,
                 min_separation: float = 3.0, heading_variance: float = CONTROL_VARIANCES[2],
                 around_loop: bool = True) -> tuple[list[LandmarkFrame], np.ndarray]:
    """Frames of a robot driving loops of 300 steps (noisy controls, noisy point observations in the
    front half-plane within ``view_range``), and the true landmarks. ``clutter`` adds one spurious
    observation (robot-frame point) at the given frame indices. Landmarks are spread around the
    loop, or (``around_loop=False``) around the start, so half of each loop sees none."""
    variances = np.array([CONTROL_VARIANCES[0], CONTROL_VARIANCES[1], heading_variance])
    rng = np.random.default_rng(seed)
    u_true = np.array([0.5, 0.0, 2 * np.pi / 300])
    radius = u_true[0] / u_true[2]
    world = scattered_landmarks(rng, landmarks, 30.0, min_separation) + [0.0, radius if around_loop else 0.0]
    x = np.zeros(3)
    clutter_at = dict(clutter or [])
    frames = []
    for k in range(steps):
        if k:
            x = compose_motion(x, u_true)
            u = u_true + rng.normal(0, np.sqrt(variances))
            control = OdometryStep(k, k * 10**8, np.eye(4), planar_pose(*u),
                                   planar_control_covariance(variances[0], 0, 0, variances[1], 0, variances[2]))
        else:
            control = OdometryStep(0, 0, np.eye(4), np.eye(4), np.zeros((6, 6)))
        c, s = np.cos(x[2]), np.sin(x[2])
        d = world - x[:2]
        z = np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]))
        visible = (np.hypot(z[:, 0], z[:, 1]) < view_range) & (z[:, 0] > 0)
        observations = [LandmarkObservation(z[j] + rng.normal(0, np.sqrt(obs_variance), 2), np.eye(2) * obs_variance,
                                            landmark_id=int(j) if with_ids else None) for j in np.flatnonzero(visible)]
        if k in clutter_at:
            observations.append(LandmarkObservation(clutter_at[k], np.eye(2) * obs_variance, landmark_id=-1))
        frames.append(LandmarkFrame(k, k * 10**8, control, tuple(observations), ground_truth=x.copy()))
    return frames, world


def feed(estimator, frames: list[LandmarkFrame], hide: bool = False) -> Estimate:
    """Every frame into an estimator as the runner gives it (the ids hidden when ``hide``); its estimate."""
    for f in frames:
        estimator.step(EstimatorInput(f.index, f.stamp_ns, f.control, hide_ids(f.observations) if hide else f.observations,
                                      scanned=f.scanned))
    return estimator.result()


def scored(frames: list[LandmarkFrame], estimate: Estimate) -> dict:
    """The estimate's accuracy against the frames' truth and ids (consistency, association)."""
    truth = RunTruth()
    for f in frames:
        truth.add(f, f.control, f.observations)
    return accuracy([f.control for f in frames], estimate, truth, planar=True)[0].as_dict()
