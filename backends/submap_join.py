"""Joining local EKF maps into one: a GTSAM graph of submap frames and landmarks, solved in batch.

A submap is an EKF-SLAM run that starts at its own frame (the pose where it began, with zero
covariance) and uses only its own controls and observations, so what it ends with, the joint
Gaussian of its end pose and its landmarks in that frame, is independent of every other submap
(Tardos et al. 2002's independent local maps). Each closed submap becomes one factor over its
base, the next submap's base (its end pose) and the global landmarks it holds, with the submap's
mean as the measurement and its full covariance as the noise: no correlation inside a submap is
dropped. Solving the graph joins the maps; its size is the number of submaps and landmarks, and it
is solved only when a loop closes and at the end, never per frame.

GTSAM has no factor over a pose, a pose and any number of points seen in the first's frame, so
it is a CustomFactor here (its Jacobians written out below, checked against finite differences in
the tests).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from pipeline.geometry import wrap_angle

B, L = gtsam.symbol_shorthand.B, gtsam.symbol_shorthand.L
_PRIOR_SIGMA = 1e-6  # the first submap's frame is the map's origin
_FIRST_DAMPING, _MAX_DAMPING = 1e-5, 1e5  # Levenberg-Marquardt's damping when a step first fails, and where it gives up


@dataclass
class ClosedSubmap:
    """One finished local map: its end pose and landmarks in its own frame, their joint covariance,
    and which global landmark each of its landmarks is."""

    index: int
    mean: np.ndarray  # (3 + 2M,) end pose (x, y, theta), then the landmarks' (x, y)
    covariance: np.ndarray  # (3 + 2M, 3 + 2M)
    landmarks: list[int] = field(default_factory=list)  # the global id of each local landmark

    @property
    def end(self) -> np.ndarray:
        return self.mean[:3]

    def local_points(self) -> np.ndarray:
        return self.mean[3:].reshape(-1, 2)

    def local_covariances(self) -> np.ndarray:
        """The 2x2 marginal of each landmark in the submap's frame, (M, 2, 2)."""
        rows = 3 + 2 * np.arange((len(self.mean) - 3) // 2)
        P = self.covariance
        return np.stack((np.stack((P[rows, rows], P[rows, rows + 1]), -1),
                         np.stack((P[rows + 1, rows], P[rows + 1, rows + 1]), -1)), -2)


def submap_error(base: np.ndarray, end: np.ndarray, points: np.ndarray, submap: ClosedSubmap,
                 jacobians: list | None = None) -> np.ndarray:
    """The submap's measurement minus the prediction from global ``base``, ``end`` (poses) and
    ``points`` (M, 2), and when asked the Jacobians in GTSAM's tangent spaces (a Pose2's in its own
    frame, a Point2's in the world's)."""
    c, s = np.cos(base[2]), np.sin(base[2])
    Rt = np.array([[c, s], [-s, c]])
    local_end = Rt @ (end[:2] - base[:2])
    local_points = (points - base[:2]) @ Rt.T
    predicted_theta = end[2] - base[2]
    heading_error = np.array([float(wrap_angle(predicted_theta - submap.mean[2]))])
    error: np.ndarray = np.concatenate((local_end - submap.mean[:2], heading_error,
                                        (local_points - submap.local_points()).ravel()))
    if jacobians is not None:
        M = len(points)
        n = 3 + 2 * M
        H_base, H_end = np.zeros((n, 3)), np.zeros((n, 3))
        H_base[:2, :2] = -np.eye(2)
        H_base[:2, 2] = local_end[1], -local_end[0]
        H_base[2, 2] = -1.0
        ce, se = np.cos(predicted_theta), np.sin(predicted_theta)
        H_end[:2, :2] = [[ce, -se], [se, ce]]
        H_end[2, 2] = 1.0
        H_base[3::2, 0], H_base[4::2, 1] = -1.0, -1.0
        H_base[3::2, 2], H_base[4::2, 2] = local_points[:, 1], -local_points[:, 0]
        jacobians[0], jacobians[1] = H_base, H_end
        for i in range(M):
            H_point = np.zeros((n, 2))
            H_point[3 + 2 * i:5 + 2 * i] = Rt
            jacobians[2 + i] = H_point
    return error


def submap_factor(submap: ClosedSubmap) -> gtsam.CustomFactor:
    """The closed submap as one factor over B(k), B(k+1) and its landmarks."""
    keys = [B(submap.index), B(submap.index + 1)] + [L(g) for g in submap.landmarks]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        base, end = values.atPose2(keys[0]), values.atPose2(keys[1])
        points = np.array([values.atPoint2(k) for k in keys[2:]]).reshape(-1, 2)
        return submap_error(np.array([base.x(), base.y(), base.theta()]), np.array([end.x(), end.y(), end.theta()]),
                            points, submap, H)

    noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (submap.covariance + submap.covariance.T))
    return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), error)


@dataclass
class JoinedMap:
    """The joined map: every submap frame's global pose and every global landmark's position."""

    bases: np.ndarray  # (K + 1, 3)
    landmarks: np.ndarray  # (N, 2), by global id
    error: float
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values


def join(submaps: list[ClosedSubmap], bases: np.ndarray, landmarks: np.ndarray) -> JoinedMap:
    """Solve the graph of ``submaps`` by Levenberg-Marquardt from ``bases`` (K + 1, 3) and global
    ``landmarks`` (N, 2) as the initial estimate."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(B(0), gtsam.Pose2(*bases[0]), gtsam.noiseModel.Isotropic.Sigma(3, _PRIOR_SIGMA)))
    for submap in submaps:
        graph.add(submap_factor(submap))
    initial = gtsam.Values()
    for k, base in enumerate(bases):
        initial.insert(B(k), gtsam.Pose2(*base))
    seen = sorted({g for submap in submaps for g in submap.landmarks})
    for g in seen:
        initial.insert(L(g), gtsam.Point2(*landmarks[g]))
    dimensions = [(B(k), 3) for k in range(len(bases))] + [(L(g), 2) for g in seen]
    values = levenberg_marquardt(graph, initial, dimensions)
    solved_bases = np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(B(k)) for k in range(len(bases)))])
    solved = landmarks.copy()
    for g in seen:
        solved[g] = values.atPoint2(L(g))
    return JoinedMap(solved_bases, solved, graph.error(values), graph, values)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, dimensions: list[tuple[int, int]],
                        max_iterations: int = 50, relative_tolerance: float = 1e-5) -> gtsam.Values:
    """Levenberg-Marquardt over ``graph`` from ``values`` (each key with its tangent dimension), Gauss-Newton
    steps first, damped only where a step raises the error.

    Written out rather than GTSAM's optimizer because that one holds its Values in C++: every call of
    a CustomFactor then copies the whole Values into Python, so each linearization costs the number of
    submaps times the number of variables (a Gauss-Newton step 12 s against 1.5 s here, for 1,043
    submaps and 10,000 landmarks). Here the Values are Python's own and are passed through as they are.
    """
    error = graph.error(values)
    damping = 0.0
    for _ in range(max_iterations):
        linear = graph.linearize(values)
        while True:
            system = linear if damping == 0.0 else _damped(linear, dimensions, damping)
            candidate = values.retract(system.optimize())
            candidate_error = graph.error(candidate)
            if candidate_error <= error:
                break
            damping = _FIRST_DAMPING if damping == 0.0 else 10.0 * damping
            if damping > _MAX_DAMPING:  # no step lowers the error: at a minimum, as far as it can tell
                return values
        decrease, values, error = error - candidate_error, candidate, candidate_error
        damping = 0.0 if damping <= _FIRST_DAMPING else damping / 10.0
        if decrease <= relative_tolerance * error:
            break
    return values


def _damped(linear: gtsam.GaussianFactorGraph, dimensions: list[tuple[int, int]], damping: float) -> gtsam.GaussianFactorGraph:
    """``linear`` with Levenberg-Marquardt's damping: a prior of weight ``damping`` on every variable's step."""
    damped = linear.clone()
    unit = {d: gtsam.noiseModel.Unit.Create(d) for d in {d for _, d in dimensions}}
    for key, d in dimensions:
        damped.add(gtsam.JacobianFactor(key, np.sqrt(damping) * np.eye(d), np.zeros(d), unit[d]))
    return damped
