"""Start-up of the command line: ``slamkit --help`` and ``slamkit run --help`` against a bare Python
start in the same run (issue 26's target: ``slamkit --help`` under 0.3 s).

Each command is started ``--repeats`` times as a fresh process, interleaved with the baseline; the
median wall time of each is printed with the ratio to Python's own start-up.
Run: ``.venv/bin/python benchmarks/startup.py [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import recorded  # noqa: E402

SLAMKIT = str(Path(sys.executable).with_name("slamkit"))
COMMANDS = {"python -c pass (baseline)": [sys.executable, "-c", "pass"],
            "slamkit --help": [SLAMKIT, "--help"],
            "slamkit run --help": [SLAMKIT, "run", "--help"]}


def wall_seconds(command: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.repeats):
        for name, command in COMMANDS.items():
            times[name].append(wall_seconds(command))
    baseline = statistics.median(times["python -c pass (baseline)"])
    for name, seconds in times.items():
        median = statistics.median(seconds)
        print(f"{name:28s} median {median:.3f} s over {args.repeats} starts (min {min(seconds):.3f}), "
              f"{median / baseline:.1f}x Python's start-up")


if __name__ == "__main__":
    with recorded("startup"):
        main()
