"""The landmark backends on simulated worlds of growing size: time per frame and accuracy against exact truth.

For each size N a world of N landmarks is written by ``slamkit simulate --landmarks N`` (one landmark per 64 m^2,
the serpentine driven forth and back), then ``slamkit run`` runs each backend on it in a subprocess. Printed per
run: wall time per frame, path RMSE, NEES in its 95% band; and per size each backend's time as a ratio to the EKF's
in the same command. The EKF's update is quadratic in the landmarks it holds: beyond ``--ekf-max`` it is left out.
Run: ``.venv/bin/python benchmarks/landmark_scaling.py [--sizes 100 1000] [--ekf-max 1000]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import recorded  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BACKENDS = ("ekf", "graph", "fastslam", "seif")


def cli(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "cli", *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"slamkit {' '.join(args)} failed:\n{done.stderr}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--ekf-max", type=int, default=1000, help="Largest world the EKF is run on")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="slamkit-scaling-"))
    for size in args.sizes:
        world = work / f"world{size}.txt"
        cli("simulate", "--landmarks", str(size), "--out", str(world))
        seconds = {}
        for backend in BACKENDS:
            if backend == "ekf" and size > args.ekf_max:
                print(f"N = {size}: ekf left out (beyond --ekf-max {args.ekf_max})")
                continue
            out = work / f"runs{size}-{backend}"
            cli("run", str(world), "--backend", backend, "--out", str(out))
            metrics = json.loads(((out / "latest").resolve() / "metrics.json").read_text())
            accuracy = metrics["accuracy"]
            seconds[backend] = metrics["runtime_s"]
            print(f"N = {size}, {backend}: {metrics['frames']} frames in {metrics['runtime_s']:.1f} s "
                  f"({1e3 * metrics['runtime_s'] / metrics['frames']:.2f} ms a frame), "
                  f"{metrics['estimator']['landmarks']} landmarks, path RMSE {accuracy['estimate']['rmse_m']:.3f} m "
                  f"(odometry {accuracy['estimate']['odometry_rmse_m']:.2f} m), "
                  f"NEES in band {accuracy['consistency']['nees_in_95_band']:.1%}")
        if "ekf" in seconds:
            print(f"N = {size}: time as a ratio to the EKF's: "
                  + ", ".join(f"{b} {seconds[b] / seconds['ekf']:.2f}" for b in seconds if b != "ekf"))
    print("commands: slamkit simulate --landmarks N --out world.txt; slamkit run world.txt --backend "
          + "|".join(BACKENDS))


if __name__ == "__main__":
    with recorded("landmark-scaling"):
        main()
