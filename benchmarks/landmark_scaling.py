"""The landmark backends on simulated worlds of growing size: time per frame and accuracy against exact truth.

For each size N a world of N landmarks is written by ``slamkit simulate --landmarks N`` (one landmark per 64 m^2,
the serpentine driven forth and back), then ``slamkit run`` runs each backend on it in a subprocess. Printed per
run: wall time per frame (and with the estimator's final solve after the frames spread over them), path RMSE (in
the start frame, and SE(3)-aligned by evo), NEES in its 95% band; and per size each backend's time as a ratio to
the EKF's in the same command. The EKF's update is quadratic in the landmarks
it holds: beyond ``--ekf-max`` it is left out (and the graph beyond ``--graph-max``, for time).
Run: ``.venv/bin/python benchmarks/landmark_scaling.py [--sizes 100 1000] [--ekf-max 1000] [--graph-max N]
[--backends ...] [--plot]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import RESULTS, recorded  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# name -> the run's estimator options; submaps are the EKF's, in local maps of 50 landmarks
BACKENDS = {"ekf": ("--backend", "ekf"), "graph": ("--backend", "graph"), "fastslam": ("--backend", "fastslam"),
            "seif": ("--backend", "seif"), "submaps": ("--backend", "ekf", "--set", "backend.submaps.enabled=true")}
PLOT = RESULTS / "landmark-scaling.png"


def cli(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "cli", *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"slamkit {' '.join(args)} failed:\n{done.stderr}")


def main(argv: list[str] | None = None) -> dict[str, dict[int, dict]]:
    """Run every backend on every size; print a line each and return the figures by backend and size."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--ekf-max", type=int, default=1000, help="Largest world the EKF is run on")
    parser.add_argument("--graph-max", type=int, default=None, help="Largest world the graph backend is run on")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    parser.add_argument("--plot", action="store_true", help=f"Draw time per frame against N, log-log, to {PLOT.name}")
    args = parser.parse_args(argv)
    per_frame: dict[str, list[tuple[int, float]]] = {}
    figures: dict[str, dict[int, dict]] = {}
    work = Path(tempfile.mkdtemp(prefix="slamkit-scaling-"))
    for size in args.sizes:
        world = work / f"world{size}.txt"
        cli("simulate", "--landmarks", str(size), "--out", str(world))
        seconds = {}
        largest = {"ekf": args.ekf_max, "graph": args.graph_max}
        for backend in args.backends:
            if largest.get(backend) is not None and size > largest[backend]:
                print(f"N = {size}: {backend} left out (beyond --{backend}-max {largest[backend]})")
                continue
            out = work / f"runs{size}-{backend}"
            cli("run", str(world), *BACKENDS[backend], "--out", str(out))
            metrics = json.loads(((out / "latest").resolve() / "metrics.json").read_text())
            accuracy = metrics["accuracy"]
            seconds[backend] = metrics["runtime_s"]
            per_frame.setdefault(backend, []).append((size, metrics["runtime_s"] / metrics["frames"]))
            finish = metrics.get("estimator_finish_s", 0.0)
            figures.setdefault(backend, {})[size] = {"ms_per_frame": 1e3 * metrics["runtime_s"] / metrics["frames"],
                                                     "finish_s": finish, "ate_m": accuracy["ape"]["rmse_m"],
                                                     "rmse_m": accuracy["estimate"]["rmse_m"]}
            print(f"N = {size}, {backend}: {metrics['frames']} frames in {metrics['runtime_s']:.1f} s "
                  f"({1e3 * metrics['runtime_s'] / metrics['frames']:.2f} ms a frame; "
                  f"{1e3 * (metrics['runtime_s'] + finish) / metrics['frames']:.2f} with the final solve of {finish:.1f} s), "
                  f"{metrics['estimator']['landmarks']} landmarks, path RMSE {accuracy['estimate']['rmse_m']:.3f} m "
                  f"(odometry {accuracy['estimate']['odometry_rmse_m']:.2f} m), "
                  f"ATE SE(3)-aligned {accuracy['ape']['rmse_m']:.3f} m, "
                  f"NEES in band {accuracy['consistency']['nees_in_95_band']:.1%}")
        if "ekf" in seconds:
            print(f"N = {size}: time as a ratio to the EKF's: "
                  + ", ".join(f"{b} {seconds[b] / seconds['ekf']:.2f}" for b in seconds if b != "ekf"))
    print("commands: slamkit simulate --landmarks N --out world.txt; slamkit run world.txt "
          + " | ".join(" ".join(options) for options in BACKENDS.values()))
    if args.plot:
        plot(per_frame)
    return figures


def plot(per_frame: dict[str, list[tuple[int, float]]]) -> None:
    """Time per frame against the world's landmarks, one line per backend, both axes logarithmic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 4))
    for backend, points in per_frame.items():
        sizes, seconds = zip(*points)
        axes.loglog(sizes, [1e3 * s for s in seconds], marker="o", label=backend)
    axes.set_xlabel("landmarks in the world (N)")
    axes.set_ylabel("wall time per frame [ms]")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(PLOT, dpi=120)
    print(f"plot: {PLOT.relative_to(ROOT)}")


if __name__ == "__main__":
    with recorded("landmark-scaling"):
        main()
