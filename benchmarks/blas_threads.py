"""What numpy's OpenBLAS threads do to slamkit's estimators: each backend run alone and two at once (as
``slamkit batch --jobs 2`` runs them), with ``OPENBLAS_NUM_THREADS=1`` (slamkit's default since
2026-12-22, ``cli.py``) against OpenBLAS's own default, a thread per core.

The landmark backends' products are small (the SEIF's block of the pose and 40 active landmarks is
83 x 83, an EKF correction a rank-6 update), too small for threads to pay, and threads that spin
waiting for a core another run holds cost far more. Each command runs on the same simulated landmark
world (``slamkit simulate --landmarks N``); the wall time of the whole command is printed, with the
ratio of the one-thread time to the default's.
Run: ``.venv/bin/python benchmarks/blas_threads.py [--landmarks 300] [--backends seif ekf]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.results import recorded  # noqa: E402


def cli_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "cli", *args]


def run_command(world: Path, backend: str, out: Path) -> list[str]:
    return cli_command("run", str(world), "--backend", backend, "--out", str(out), "--set", "output.formats=[tum]")


def timed_together(commands: list[list[str]], threads: str) -> float:
    """Wall time of ``commands`` started at once with ``OPENBLAS_NUM_THREADS=threads``."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": threads}
    started = time.perf_counter()
    running = [subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for c in commands]
    for process in running:
        _, stderr = process.communicate()
        if process.returncode != 0:
            raise SystemExit(f"{' '.join(process.args)} failed:\n{stderr.decode()}")
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--landmarks", type=int, default=300)
    parser.add_argument("--backends", nargs="+", default=["seif", "ekf"])
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="slamkit-blas-"))
    world = work / "world.txt"
    subprocess.run(cli_command("simulate", "--landmarks", str(args.landmarks), "--out", str(world)), cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    cores = str(os.cpu_count() or 1)
    print(f"{args.landmarks} landmarks (slamkit simulate --landmarks {args.landmarks}), {cores} cores; "
          f"OpenBLAS's default is {cores} threads")
    for backend in args.backends:
        for label, count in (("alone", 1), ("two at once", 2)):
            one = timed_together([run_command(world, backend, work / f"{backend}-1-{k}") for k in range(count)], "1")
            default = timed_together([run_command(world, backend, work / f"{backend}-{cores}-{k}") for k in range(count)],
                                     cores)
            print(f"slamkit run --backend {backend}, {label}: {one:.1f} s with 1 thread, {default:.1f} s with {cores}; "
                  f"ratio {default / one:.2f}")


if __name__ == "__main__":
    with recorded("blas-threads"):
        main()
