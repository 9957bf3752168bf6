"""Writing pose graphs in g2o's text format: the run's poses as vertices, odometry (and landmark
observations) as edges with their information matrices.

Planar graphs use VERTEX_SE2 / EDGE_SE2 (dx dy dtheta, information upper triangle I11 I12 I13 I22
I23 I33) and VERTEX_XY / EDGE_SE2_XY for landmarks; 3D graphs use VERTEX_SE3:QUAT / EDGE_SE3:QUAT,
whose information is over (x, y, z, qx, qy, qz): a rotation-vector covariance is mapped through
q_vec ~ r / 2, and VERTEX_TRACKXYZ / EDGE_SE3_TRACKXYZ (through the identity PARAMS_SE3OFFSET 0)
for landmarks.
"""

from __future__ import annotations

from pathlib import Path
from collections.abc import Sequence
from typing import IO

import numpy as np

from pipeline.geometry import planar_from_pose, quat_wxyz_from_matrix
from pipeline.outputs import atomic_write
from pipeline.types import LandmarkObservation, OdometryStep

_PLANAR = np.array([0, 1, 5])
_MIN_VARIANCE = 1e-12  # a control known exactly still needs a finite information
# A pole observed by a planar extractor is a point at the base's height, known only roughly there:
# the standard deviation the LiDAR graph gives it (backends.config, loop.landmark_height_sigma_m).
FOOT_HEIGHT_SIGMA_M = 0.5


def _information(covariance: np.ndarray) -> np.ndarray:
    """The information matrix of a covariance (k, k), or of each of a stack of them (N, k, k)."""
    cov = 0.5 * (covariance + np.swapaxes(covariance, -1, -2))
    return np.linalg.inv(cov + _MIN_VARIANCE * np.eye(cov.shape[-1]))


def _upper(matrix: np.ndarray) -> str:
    return _numbers(matrix[np.triu_indices(len(matrix))])


def _upper_rows(covariances: np.ndarray) -> list[str]:
    """``_upper`` of the information of each covariance (N, k, k), inverted in one call: a graph's
    thousands of edges otherwise spend more time in numpy's per-call overhead than in writing."""
    return [_numbers(values) for values in _upper_values(covariances)]


def _numbers(values: Sequence[float] | np.ndarray) -> str:
    """Numbers in their shortest round-trip form: re-read, the graph is the one written."""
    return " ".join(map(repr, np.asarray(values, dtype=float).reshape(-1).tolist()))


def _upper_values(covariances: np.ndarray) -> np.ndarray:
    """The upper triangle of each covariance's information (N, k, k) -> (N, k (k + 1) / 2)."""
    rows, columns = np.triu_indices(covariances.shape[-1])
    return _information(covariances)[:, rows, columns] if len(covariances) else np.zeros((0, len(rows)))


def _lines(tag: str, ids: Sequence[tuple[int, ...]], values: np.ndarray) -> str:
    """One line per row: the tag, the row's ids and its numbers (shortest round-trip form), formatted
    by one %-string from plain lists (a landmark log's 20,000 edges otherwise take a third of a second)."""
    if len(ids) == 0:
        return ""
    row = " ".join([tag, *["%d"] * len(ids[0]), *["%r"] * values.shape[1]]) + "\n"
    return "".join(row % (*i, *v) for i, v in zip(ids, values.tolist()))


def write_planar_graph(path: Path, poses: np.ndarray, steps: list[OdometryStep],
                       observations: list[tuple[int, int, LandmarkObservation]] | None = None,
                       landmarks: dict[int, np.ndarray] | None = None,
                       loop_closures: Sequence[tuple[int, int, np.ndarray, np.ndarray]] = ()) -> Path:
    """Poses (F, 3) as VERTEX_SE2 0..F-1, step k > 0 as EDGE_SE2 k-1 -> k, (frame, landmark, obs)
    as EDGE_SE2_XY to VERTEX_XY F + landmark, and loop closures (old, new, T_old_new, 6x6
    covariance) as EDGE_SE2 old -> new."""
    base = len(poses)

    landmarks = landmarks or {}
    edges = steps[1:len(poses)]
    planar = np.array([s.covariance for s in edges]).reshape(-1, 6, 6)[:, _PLANAR][:, :, _PLANAR]
    deltas = planar_from_pose(np.array([s.T_delta for s in edges]).reshape(-1, 4, 4))
    seen = observations or []
    measured = np.array([o.z for _, _, o in seen]).reshape(-1, 2)
    noise = np.array([o.R for _, _, o in seen]).reshape(-1, 2, 2)
    mapped = sorted(landmarks.items())

    def write(f: IO[str]) -> None:
        f.write(_lines("VERTEX_SE2", [(i,) for i in range(len(poses))], np.asarray(poses, dtype=float).reshape(-1, 3)))
        f.write(_lines("VERTEX_XY", [(base + j,) for j, _ in mapped], np.array([m for _, m in mapped], float).reshape(-1, 2)))
        f.write(_lines("EDGE_SE2", [(k - 1, k) for k in range(1, len(edges) + 1)],
                       np.column_stack((deltas, _upper_values(planar)))))
        f.write(_lines("EDGE_SE2_XY", [(frame, base + landmark) for frame, landmark, _ in seen],
                       np.column_stack((measured, _upper_values(noise)))))
        for old, new, T, covariance in loop_closures:
            info = _information(covariance[np.ix_(_PLANAR, _PLANAR)])
            f.write(f"EDGE_SE2 {old} {new} {_numbers(planar_from_pose(T))} {_upper(info)}\n")

    return atomic_write(path, write)


def write_se3_graph(path: Path, poses: np.ndarray, steps: list[OdometryStep],
                    loop_closures: Sequence[tuple[int, int, np.ndarray, np.ndarray]] = (),
                    observations: list[tuple[int, int, LandmarkObservation]] | None = None,
                    landmarks: dict[int, np.ndarray] | None = None) -> Path:
    """Poses (F, 4, 4) as VERTEX_SE3:QUAT, consecutive steps and loop closures (old, new, T_old_new,
    6x6 covariance) as EDGE_SE3:QUAT, and landmarks ((x, y) by id) as VERTEX_TRACKXYZ F + id with
    their observations as EDGE_SE3_TRACKXYZ (which GTSAM reads as bearing-range factors)."""
    quats = quat_wxyz_from_matrix(poses[:, :3, :3])
    to_quaternion = np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    base = len(poses)
    seen = [o for o in observations or [] if o[0] < base and o[1] in (landmarks or {})]

    def write(f: IO[str]) -> None:
        for i, (T, (w, x, y, z)) in enumerate(zip(poses, quats)):
            f.write(f"VERTEX_SE3:QUAT {i} {_numbers((*T[:3, 3], x, y, z, w))}\n")
        edges = [(k - 1, k, step.T_delta, step.covariance) for k, step in enumerate(steps[1:len(poses)], start=1)]
        edges += list(loop_closures)
        covariances = np.array([to_quaternion @ c @ to_quaternion.T for _, _, _, c in edges]).reshape(-1, 6, 6)
        turns = quat_wxyz_from_matrix(np.array([D[:3, :3] for _, _, D, _ in edges]).reshape(-1, 3, 3))
        for (a, b, D, _), (w, x, y, z), upper in zip(edges, turns, _upper_rows(covariances)):
            f.write(f"EDGE_SE3:QUAT {a} {b} {_numbers((*D[:3, 3], x, y, z, w))} {upper}\n")
        if not seen:
            return
        f.write("PARAMS_SE3OFFSET 0 0 0 0 0 0 0 1\n")  # the observations are in the base frame itself
        for j, height in sorted(_foot_heights(poses, seen).items()):
            x, y = (landmarks or {})[j][:2]
            f.write(f"VERTEX_TRACKXYZ {base + j} {_numbers((x, y, height))}\n")
        for frame, landmark, obs in seen:
            covariance = np.zeros((3, 3))
            covariance[:2, :2] = obs.R
            covariance[2, 2] = FOOT_HEIGHT_SIGMA_M ** 2
            f.write(f"EDGE_SE3_TRACKXYZ {frame} {base + landmark} 0 {_numbers((*obs.z, 0.0))} "
                    f"{_upper(_information(covariance))}\n")

    return atomic_write(path, write)


def _foot_heights(poses: np.ndarray, observations: list[tuple[int, int, LandmarkObservation]]) -> dict[int, float]:
    """Each landmark's height: the mean of its observations' feet (at the base's height) in the map."""
    heights: dict[int, list[float]] = {}
    for frame, landmark, obs in observations:
        T = poses[frame]
        heights.setdefault(landmark, []).append(float(T[2, :2] @ obs.z + T[2, 3]))
    return {j: float(np.mean(h)) for j, h in heights.items()}
