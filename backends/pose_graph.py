"""Pose graphs from files (g2o 2D/3D, TORO 2D), solved by GTSAM: batch Levenberg-Marquardt or
Gauss-Newton, or incrementally by iSAM2; marginal covariances; the result written as g2o.

GTSAM reads the files (``readG2o``; ``load2D`` for TORO's VERTEX2/EDGE2, whose information entries
it orders ``xx xy yy tt xt yt``). The first pose is held by a prior (the gauge), as GTSAM's own
examples do. Costs are reported in GTSAM's convention, 0.5 sum of squared whitened residuals, and in
g2o's, the chi^2 sum (twice GTSAM's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gtsam
import numpy as np

from backends.bearing import bearing_range_covariance
from pipeline.errors import BadDataError, BadLogError, EstimationError

Method = Literal["lm", "gn", "isam2"]
Kernel = Literal["none", "huber", "tukey"]
_KERNELS = {"none": gtsam.KernelFunctionType.KernelFunctionTypeNONE, "huber": gtsam.KernelFunctionType.KernelFunctionTypeHUBER,
            "tukey": gtsam.KernelFunctionType.KernelFunctionTypeTUKEY}
_PRIOR_SIGMA = 1e-6
_L = gtsam.symbol_shorthand.L  # GTSAM's reader keys landmark vertex j as l(j)


@dataclass
class PoseGraph:
    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    is3d: bool
    file_format: str  # g2o or toro
    landmark_lines: list[str] = field(default_factory=list)  # the file's landmark edges, as written there

    @property
    def landmarks(self) -> int:
        return sum(1 for key in self.initial.keys() if _is_landmark(key))


def _is_landmark(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("l")


@dataclass
class Solution:
    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int
    seconds: float


def graph_format(path: Path) -> tuple[str, bool]:
    """(format, 3D) of a pose-graph file by its first record."""
    tag = ""
    with open(path, errors="replace") as handle:
        for line in handle:
            tag = line.split()[0] if line.strip() else ""
            if tag.startswith(("VERTEX_SE3", "EDGE_SE3")):
                return "g2o", True
            if tag.startswith(("VERTEX_SE2", "EDGE_SE2")):
                return "g2o", False
            if tag in ("VERTEX2", "EDGE2"):
                return "toro", False
            if tag in ("VERTEX3", "EDGE3"):
                return "toro", True
            if tag:
                break
    first = f"first record {tag!r}" if tag else "no records: the file is empty"
    raise BadLogError(f"{path}: not a g2o or TORO pose graph ({first}); expected VERTEX_SE2, "
                      "EDGE_SE2, VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX2 or EDGE2")


def load_graph(path: str | Path, kernel: Kernel = "none") -> PoseGraph:
    """Read a pose graph and hold its first pose with a prior."""
    path = Path(path)
    if not path.is_file():
        raise BadLogError(f"{path}: no such file")
    file_format, is3d = graph_format(path)
    if file_format == "toro" and is3d:
        raise BadLogError(f"{path}: 3D TORO graphs (EDGE3) are not read; convert them to g2o EDGE_SE3:QUAT")
    try:
        if file_format == "g2o":
            graph, initial = gtsam.readG2o(str(path), is3d, _KERNELS[kernel])
        else:
            graph, initial = gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO,
                                          kernelFunctionType=_KERNELS[kernel])
    except RuntimeError as exc:  # GTSAM's reader: a malformed line, a vertex given twice, a bad information matrix
        raise BadLogError(f"{path}: GTSAM cannot read this {file_format} graph: {exc}; each vertex needs its id and pose "
                          "once, each edge two ids, a pose and its information matrix's upper triangle") from exc
    if initial.size() == 0:
        raise BadLogError(f"{path}: no vertices read")
    if file_format == "g2o" and not is3d:
        graph.push_back(_planar_landmark_factors(path, initial, kernel))
    first = min(initial.keys())
    if is3d:
        graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, _PRIOR_SIGMA)))
    else:
        graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, _PRIOR_SIGMA)))
    return PoseGraph(graph, initial, is3d, file_format, _landmark_lines(path) if file_format == "g2o" else [])


def _planar_landmark_factors(path: Path, initial: gtsam.Values, kernel: Kernel) -> gtsam.NonlinearFactorGraph:
    """g2o's planar landmark edges (``EDGE_SE2_XY pose landmark x y I11 I12 I22``), which GTSAM's
    reader passes over (it reads its own ``LANDMARK`` tag, assuming a circular covariance), as the
    bearing-range factors slamkit's graph builds from the same measurement and covariance."""
    factors = gtsam.NonlinearFactorGraph()
    with open(path, errors="replace") as handle:
        for number, line in enumerate(handle, start=1):
            if not line.startswith("EDGE_SE2_XY"):
                continue
            fields = line.split()
            try:
                pose, landmark = int(fields[1]), int(fields[2])
                x, y, i11, i12, i22 = (float(v) for v in fields[3:8])
            except (IndexError, ValueError) as exc:
                raise BadLogError(f"{path}:{number}: EDGE_SE2_XY needs two ids, x y and the information's upper "
                                  "triangle I11 I12 I22") from exc
            information = np.array([[i11, i12], [i12, i22]])
            if not (np.isfinite(information).all() and np.isfinite([x, y]).all() and np.hypot(x, y) > 0
                    and np.all(np.linalg.eigvalsh(information) > 0)):
                raise BadLogError(f"{path}:{number}: EDGE_SE2_XY needs a finite, nonzero x y and a positive "
                                  "definite information matrix")
            if not (0 <= pose < 2**56 and 0 <= landmark < 2**56) or not initial.exists(pose) or not initial.exists(
                    _L(landmark)):
                raise BadLogError(f"{path}:{number}: EDGE_SE2_XY {pose} {landmark} names a vertex the file does not "
                                  "have (VERTEX_SE2 for the pose, VERTEX_XY for the landmark)")
            bearing, distance, covariance = bearing_range_covariance(np.array([x, y]), np.linalg.inv(information))
            model = gtsam.noiseModel.Gaussian.Covariance(covariance)
            if kernel != "none":  # the widths GTSAM's reader gives the other edges
                estimator = (gtsam.noiseModel.mEstimator.Huber.Create(1.345) if kernel == "huber"
                             else gtsam.noiseModel.mEstimator.Tukey.Create(4.6851))
                model = gtsam.noiseModel.Robust.Create(estimator, model)
            factors.add(gtsam.BearingRangeFactor2D(pose, _L(landmark), gtsam.Rot2(bearing), distance, model))
    return factors


_LANDMARK_TAGS = ("EDGE_SE2_XY", "EDGE_SE3_TRACKXYZ", "PARAMS_SE3OFFSET")


def _landmark_lines(path: Path) -> list[str]:
    """The lines of a g2o file's landmark edges (and the sensor offsets they name). Solving moves
    vertices, never edges: written back as read, they give the cost GTSAM solved, where converting
    GTSAM's bearing-range factors back to x y (z) would not."""
    with open(path, errors="replace") as handle:
        return [line.strip() for line in handle if line.startswith(_LANDMARK_TAGS)]


def optimize(pose_graph: PoseGraph, method: Method = "lm", max_iterations: int = 100,
             tolerance: float | None = None) -> Solution:
    """Solve the graph; iSAM2 adds the factors in vertex order, one pose at a time."""
    graph, initial = pose_graph.graph, pose_graph.initial
    started = time.perf_counter()
    if method == "isam2":
        values, iterations = _isam2(graph, initial, pose_graph.is3d), 0
    else:
        params = gtsam.LevenbergMarquardtParams() if method == "lm" else gtsam.GaussNewtonParams()
        params.setMaxIterations(max_iterations)
        if tolerance is not None:  # GTSAM's defaults (1e-5 relative) stop a millimetre short on small graphs
            params.setRelativeErrorTol(tolerance)
            params.setAbsoluteErrorTol(tolerance)
        optimizer = (gtsam.LevenbergMarquardtOptimizer(graph, initial, params) if method == "lm"
                     else gtsam.GaussNewtonOptimizer(graph, initial, params))
        values = optimizer.optimize()
        iterations = optimizer.iterations()
    seconds = time.perf_counter() - started
    return Solution(values, graph.error(initial), graph.error(values), iterations, seconds)


def _isam2(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is3d: bool) -> gtsam.Values:
    """Incremental: each pose joins with the factors whose variables are all known by then, its
    initial value the current estimate of the previous pose composed with their odometry edge (a
    file's own initial values can be far off: Manhattan's has 1e10 times the optimum's error)."""
    between = gtsam.BetweenFactorPose3 if is3d else gtsam.BetweenFactorPose2
    isam = gtsam.ISAM2()
    keys = sorted(initial.keys())
    position = {k: i for i, k in enumerate(keys)}
    by_step: dict[int, list[int]] = {}
    for index in range(graph.size()):
        factor = graph.at(index)
        by_step.setdefault(max(position[k] for k in factor.keys()), []).append(index)
    for step, key in enumerate(keys):
        new_factors = gtsam.NonlinearFactorGraph()
        for index in by_step.get(step, []):
            new_factors.add(graph.at(index))
        if _is_landmark(key):  # a landmark: sorted after every pose, it joins with its edges
            new_values = gtsam.Values()
            new_values.insert(key, initial.atPoint3(key) if is3d else initial.atPoint2(key))
            isam.update(new_factors, new_values)
            continue
        guess = initial.atPose3(key) if is3d else initial.atPose2(key)
        if step > 0:
            previous = keys[step - 1]
            for index in by_step.get(step, []):
                factor = graph.at(index)
                if isinstance(factor, between) and list(factor.keys()) == [previous, key]:
                    estimate = isam.calculateEstimate()
                    last = estimate.atPose3(previous) if is3d else estimate.atPose2(previous)
                    guess = last.compose(factor.measured())
                    break
        new_values = gtsam.Values()
        new_values.insert(key, guess)
        try:
            isam.update(new_factors, new_values)
        except RuntimeError as exc:  # GTSAM's IndeterminateLinearSystemException
            raise EstimationError(f"iSAM2 failed adding pose {key}: {str(exc).strip().splitlines()[0]} (an edge "
                                  "with a near-singular information matrix?); batch --method lm damps such edges") from exc
    return isam.calculateEstimate()


def marginal_covariances(pose_graph: PoseGraph, values: gtsam.Values) -> dict[int, np.ndarray]:
    """The marginal covariance of every pose (3x3 or 6x6, in GTSAM's tangent order)."""
    marginals = gtsam.Marginals(pose_graph.graph, values)
    return {int(k): marginals.marginalCovariance(k) for k in values.keys() if not _is_landmark(k)}


def write_graph(path: Path, pose_graph: PoseGraph, values: gtsam.Values) -> Path:
    """The graph's edges with the solved values as g2o, every number in its shortest round-trip
    form, so re-reading it gives the solver's cost. Written here: GTSAM's writeG2o keeps six
    significant digits (up to 1% of the cost of public graphs lost) and refuses robust noise models;
    the kernel is not part of the format (``--kernel`` chooses it when the file is read)."""
    graph = pose_graph.graph
    lines = []
    for key in sorted(values.keys()):
        if _is_landmark(key):  # GTSAM reads landmark vertex j as key l(j)
            point = values.atPoint3(key) if pose_graph.is3d else values.atPoint2(key)
            lines.append(_g2o_line("VERTEX_TRACKXYZ" if pose_graph.is3d else "VERTEX_XY", [gtsam.Symbol(key).index()],
                                   list(point)))
        elif pose_graph.is3d:
            pose = values.atPose3(key)
            t, q = pose.translation(), pose.rotation().toQuaternion()
            lines.append(_g2o_line("VERTEX_SE3:QUAT", [key], [*t, q.x(), q.y(), q.z(), q.w()]))
        else:
            pose2 = values.atPose2(key)
            lines.append(_g2o_line("VERTEX_SE2", [key], [pose2.x(), pose2.y(), pose2.theta()]))
    for index in range(graph.size() - 1):  # the last factor is the gauge prior: ours, not the file's
        factor = graph.at(index)
        if not isinstance(factor, gtsam.BearingRangeFactor2D | gtsam.BearingRangeFactor3D):  # those: as read
            lines.append(_edge_line(factor, pose_graph.is3d, path))
    lines += pose_graph.landmark_lines
    temporary = path.with_name(f".{path.name}.tmp")  # complete or absent: written aside, then renamed
    temporary.write_text("\n".join(lines) + "\n")
    temporary.replace(path)
    return path


def _edge_line(factor: Any, is3d: bool, path: Path) -> str:
    """One between-factor as EDGE_SE2 or EDGE_SE3:QUAT with its information's upper triangle (g2o's
    order: translation then rotation, as GTSAM's own reader expects)."""
    model = factor.noiseModel()
    if isinstance(model, gtsam.noiseModel.Robust):
        model = model.noise()
    if not isinstance(factor, gtsam.BetweenFactorPose2 | gtsam.BetweenFactorPose3) or not hasattr(model, "R"):
        raise BadDataError(f"{path}: only between factors with Gaussian noise can be written as g2o, "
                           f"not {type(factor).__name__}")
    R = np.asarray(model.R())
    information = R.T @ R
    a, b = factor.keys()
    measured = factor.measured()
    if not is3d:
        upper = information[np.triu_indices(3)]
        return _g2o_line("EDGE_SE2", [a, b], [measured.x(), measured.y(), measured.theta(), *upper])
    order = np.array([3, 4, 5, 0, 1, 2])  # GTSAM's tangent is rotation first
    upper = information[np.ix_(order, order)][np.triu_indices(6)]
    t, q = measured.translation(), measured.rotation().toQuaternion()
    return _g2o_line("EDGE_SE3:QUAT", [a, b], [*t, q.x(), q.y(), q.z(), q.w(), *upper])


def _g2o_line(tag: str, keys: list[int], numbers: list[float]) -> str:
    return " ".join([tag, *(str(int(k)) for k in keys), *(repr(float(v)) for v in numbers)])
