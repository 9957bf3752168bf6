"""Start-up of the command line: ``slamkit --help``, ``slamkit run --help`` and a run of the embedded
sample's first frame against a bare Python start in the same run (issue 26's targets: ``slamkit --help``
under 0.3 s, ``slamkit run`` at its first frame within 0.6 s). The one-frame run (poses only, into a
temporary folder) also writes its run folder and scores its frame against the truth, so it bounds the
time to the first frame from above; its ``first_frame_after_start_s`` (the process's age when the
frame joined the record, from /proc) is printed too.

Each command is started ``--repeats`` times as a fresh process, interleaved with the baseline; the
median wall time of each is printed with the ratio to Python's own start-up.
Run: ``.venv/bin/python benchmarks/startup.py [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.results import recorded  # noqa: E402

SLAMKIT = str(Path(sys.executable).with_name("slamkit"))
RUNS = tempfile.mkdtemp(prefix="slamkit-startup-")
COMMANDS = {"python -c pass (baseline)": [sys.executable, "-c", "pass"],
            "slamkit --help": [SLAMKIT, "--help"],
            "slamkit run --help": [SLAMKIT, "run", "--help"],
            "slamkit run, one frame": [SLAMKIT, "run", str(ROOT / "data" / "sample.mcap"), "--topic", "/lidar/points",
                                       "--max-frames", "1", "--out",
                                       RUNS, "--set", "mapping.enabled=false", "--set", "output.formats=[tum]"]}


def wall_seconds(command: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    first_frames: list[float] = []
    try:
        for _ in range(args.repeats):
            for name, command in COMMANDS.items():
                times[name].append(wall_seconds(command))
            first_frames.append(json.loads((Path(RUNS) / "latest" / "metrics.json").read_text())["first_frame_after_start_s"])
    finally:
        shutil.rmtree(RUNS, ignore_errors=True)
    baseline = statistics.median(times["python -c pass (baseline)"])
    for name, seconds in times.items():
        median = statistics.median(seconds)
        print(f"{name:28s} median {median:.3f} s over {args.repeats} starts (min {min(seconds):.3f}), "
              f"{median / baseline:.1f}x Python's start-up")
    print(f"{'  its first frame':28s} median {statistics.median(first_frames):.3f} s after the process started "
          f"(min {min(first_frames):.3f})")


if __name__ == "__main__":
    with recorded("startup"):
        main()
