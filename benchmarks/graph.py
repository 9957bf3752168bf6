"""Pose-graph solving: slamkit's build + solve of intel.g2o against bare GTSAM LM on the same file
(the ratio; target at most 1.2), iSAM2's time per added pose, and iSAM2's time per frame of the
graph backend on Victoria Park.

Both sides read the file, add the same gauge prior and run Levenberg-Marquardt with the same
parameters in this process, alternately, five times each; the medians are compared.
Run: ``.venv/bin/python benchmarks/graph.py [--graph ../shared/data/posegraphs/intel.g2o]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import gtsam

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backends.config import GraphConfig  # noqa: E402
from backends.graph_backend import GraphSlamBackend  # noqa: E402
from backends.pose_graph import load_graph, optimize  # noqa: E402
from pipeline.sources.landmark_log import LandmarkLogSource  # noqa: E402
from pipeline.types import EstimatorInput  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "posegraphs" / "intel.g2o"
VICTORIA = Path(__file__).resolve().parents[2] / "shared" / "data" / "victoria-park" / "victoria_park.txt"


def bare(path: Path) -> float:
    started = time.perf_counter()
    graph, initial = gtsam.readG2o(str(path), False)
    first = min(initial.keys())
    graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return time.perf_counter() - started


def ours(path: Path) -> float:
    started = time.perf_counter()
    optimize(load_graph(path))
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--graph", type=Path, default=DEFAULT)
    args = parser.parse_args()
    if not args.graph.is_file():
        print(f"skipped: {args.graph} is absent")
        return
    times_ours, times_bare = [], []
    for _ in range(5):
        times_ours.append(ours(args.graph))
        times_bare.append(bare(args.graph))
    a, b = statistics.median(times_ours), statistics.median(times_bare)
    print(f"{args.graph.name}: slamkit {a * 1e3:.1f} ms, bare GTSAM {b * 1e3:.1f} ms, ratio {a / b:.2f} (target at most 1.2)")
    graph = load_graph(args.graph)
    solution = optimize(graph, "isam2")
    poses = graph.initial.size()
    print(f"iSAM2: {solution.seconds:.2f} s for {poses} poses, {solution.seconds / poses * 1e3:.2f} ms per pose "
          f"(final cost {solution.final_error:.4f})")
    if VICTORIA.is_file():
        backend = GraphSlamBackend(GraphConfig(), known_correspondence=True)
        started = time.perf_counter()
        for f in LandmarkLogSource(VICTORIA):
            backend.step(EstimatorInput(f.index, f.stamp_ns, f.control, f.observations, scanned=f.scanned))
        incremental = time.perf_counter() - started
        m = backend.metrics()
        print(f"Victoria Park, graph backend: iSAM2 {m['isam2_ms_per_step_mean']:.2f} ms per frame (max "
              f"{m['isam2_ms_per_step_max']:.0f} ms), {incremental:.1f} s for 6969 frames; batch polish "
              f"{m['batch_seconds']:.2f} s; cost {m['incremental_cost']:.2f} -> {m['final_cost']:.2f}")


if __name__ == "__main__":
    with recorded("graph"):
        main()
