"""Bag ingest throughput: slamkit's source on a ROS 1 bag and a ROS 2 .db3 against rosbags' own raw
iteration of the same file, in the same run.

The log is ``benchmarks/ingest.py``'s (``--scans`` sweeps of 64 x 2048 Ouster-like points), written
as a ROS 1 bag (Noetic types) and a ROS 2 bag by rosbags' writers (the test suite's converter):

- baseline: ``rosbags.highlevel.AnyReader(...).messages()``, the raw bytes, no deserializing;
- slamkit: ``McapSource`` SensorFrames with xyz (float64), per-point time, intensity, ring.

Each reader runs ``--repeat`` times, interleaved; the best time of each is reported, and the ratio
baseline time / slamkit time (target: at least 0.9).
Run: ``.venv/bin/python benchmarks/bag_ingest.py``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.ingest import OUSTER_LIKE, slamkit_source, write_log  # noqa: E402
from benchmarks.results import recorded  # noqa: E402
from tests.pipeline.test_bags import sample_as_bag  # noqa: E402


def rosbags_raw(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    total = 0
    with AnyReader([path]) as reader:
        for _connection, _stamp, raw in reader.messages():
            total += len(raw)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        mcap = Path(tmp) / "ouster64.mcap"
        write_log(mcap, args.scans)
        bags = {"ROS 1 bag": sample_as_bag(Path(tmp) / "ouster64.bag", 1, source=mcap),
                "ROS 2 .db3": next(sample_as_bag(Path(tmp) / "ouster64", 2, source=mcap).glob("*.db3"))}
        print(f"log: {args.scans} sweeps of 64 x 2048 points ({OUSTER_LIKE.itemsize} B each), as "
              + ", ".join(f"{name} ({path.stat().st_size / 1e6:.0f} MB)" for name, path in bags.items()))
        best: dict[tuple[str, str], float] = {}
        for _ in range(args.repeat):
            for name, path in bags.items():
                for reader, fn in (("rosbags raw", rosbags_raw), ("slamkit", slamkit_source)):
                    start = time.perf_counter()
                    fn(path)
                    best[name, reader] = min(best.get((name, reader), float("inf")), time.perf_counter() - start)
        for name in bags:
            raw, ours = best[name, "rosbags raw"], best[name, "slamkit"]
            print(f"{name:12s} rosbags raw iteration {raw:6.3f} s, slamkit SensorFrames {ours:6.3f} s: "
                  f"ratio {raw / ours:.3f}")


if __name__ == "__main__":
    with recorded("bag-ingest"):
        main()
