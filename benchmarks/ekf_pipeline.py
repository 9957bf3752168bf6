"""What the landmark estimator costs a LiDAR run: ``slamkit run --backend ekf`` (pole extraction and
EKF-SLAM) against ``--backend none`` on the same simulated park drive (``make demo``'s log), every
output written by both (issue 26's target: a ratio of at least 0.85); and, with ``../shared``, the
share of ``slamkit run victoria_park.txt --backend ekf``'s wall time its outputs take (target: 15%).

Each command runs ``--repeat`` times, interleaved, and its fastest run counts (the machines are
shared and noisy); the whole command is timed, start-up and outputs included.
Run: ``.venv/bin/python benchmarks/ekf_pipeline.py [--duration 10] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.results import recorded  # noqa: E402

VICTORIA_PARK = ROOT.parent / "shared" / "data" / "victoria-park" / "victoria_park.txt"


def timed_run(slamkit: str, arguments: list[str], runs: Path) -> tuple[float, dict]:
    """The whole command's wall time and the run folder's metrics."""
    started = time.perf_counter()
    subprocess.run([slamkit, "run", *arguments, "--out", str(runs)], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - started, json.loads((runs / "latest" / "metrics.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=3, help="runs of each command; the fastest counts")
    args = parser.parse_args()
    slamkit = str(Path(sys.executable).with_name("slamkit"))
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "park.mcap"
        subprocess.run([slamkit, "simulate", "--world", "park", "--duration", str(args.duration), "--seed", "0",
                        "--sensors", "lidar,imu,odometry", "--out", str(log)], check=True, stdout=subprocess.DEVNULL)
        best: dict[str, float] = {"none": float("inf"), "ekf": float("inf")}
        outputs: dict[str, float] = {}
        for _ in range(args.repeat):
            for backend in best:
                elapsed, metrics = timed_run(slamkit, [str(log), "--backend", backend], Path(tmp) / backend)
                if elapsed < best[backend]:
                    best[backend] = elapsed
                    outputs[backend], frames = metrics["output_seconds"], metrics["frames"]
        park = (best["none"], best["ekf"])
        shares = [timed_run(slamkit, [str(VICTORIA_PARK), "--backend", "ekf"], Path(tmp) / "vp")
                  for _ in range(args.repeat if VICTORIA_PARK.is_file() else 0)]
    print(f"simulated park, {args.duration:.0f} s ({frames} sweeps), fastest of {args.repeat} runs each, every output")
    for backend, elapsed in best.items():
        print(f"slamkit run --backend {backend:4s}: {frames / elapsed:5.2f} frames/s ({elapsed:.1f} s, outputs "
              f"{outputs[backend]:.1f} s)")
    print(f"ratio ekf / none: {park[0] / park[1]:.2f}")
    if not shares:
        print(f"Victoria Park: not measured ({VICTORIA_PARK} is absent)")
        return
    elapsed, metrics = min(shares, key=lambda run: run[0])
    print(f"slamkit run victoria_park.txt --backend ekf, fastest of {len(shares)}: {elapsed:.2f} s, outputs "
          f"{metrics['output_seconds']:.2f} s ({100 * metrics['output_seconds'] / elapsed:.1f}% of the command; target 15%)")

if __name__ == "__main__":
    with recorded("ekf-pipeline"):
        main()
