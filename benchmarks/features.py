"""Per-frame cost of each extractor, as a ratio to the KISS-ICP odometry step on the same frames.

A simulated park (64 x 1024 LiDAR) and corridor (2D laser) are written to a temporary folder; each
frame is stepped through the odometry (timed: the baseline) and then through every extractor that
reads it (timed), in the same process. Image extractors (ORB, SIFT) are not built yet.
Run: ``.venv/bin/python benchmarks/features.py [--frames 40]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import load_config  # noqa: E402
from pipeline.feature_stage import FeatureStage  # noqa: E402
from pipeline.odometry.kiss import KissOdometry  # noqa: E402
from pipeline.odometry.laser import LaserOdometry  # noqa: E402
from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import simulate  # noqa: E402
from pipeline.sources import open_source  # noqa: E402


def measure(log: Path, topic: str, frames: int) -> tuple[float, dict[str, float]]:
    """Mean seconds of the odometry step and of each extractor per frame."""
    config = load_config(None, [f"source.primary_topic={topic}"])
    source = open_source(log, config.source)
    stage = FeatureStage(config.features)
    odometry = KissOdometry(config.odometry) if topic.startswith("/lidar") else LaserOdometry(config.odometry.laser)
    step_seconds, extract_seconds, count = 0.0, {}, 0
    for frame in source:
        started = time.perf_counter()
        odometry.step(frame)
        step_seconds += time.perf_counter() - started
        deskewed = stage.deskewed(frame, odometry)
        for extractor in stage.extractors:
            if frame.kind in extractor.kinds:
                started = time.perf_counter()
                extractor.extract(deskewed)
                extract_seconds[extractor.name] = extract_seconds.get(extractor.name, 0.0) + time.perf_counter() - started
        count += 1
        if count == frames:
            break
    return step_seconds / count, {name: s / count for name, s in extract_seconds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        park, corridor = Path(tmp) / "park.mcap", Path(tmp) / "corridor.mcap"
        simulate(SimulationConfig(world="park", duration_s=args.frames / 10 + 0.2, seed=0), park)
        laser = SimulationConfig(world="corridor", duration_s=args.frames / 10 + 0.2, seed=0)
        laser.lidar.enabled, laser.laser.enabled = False, True
        simulate(laser, corridor)
        for log, topic, what in ((park, "/lidar/points", "64 x 1024 LiDAR sweep"), (corridor, "/scan", "2D laser scan")):
            step, extractors = measure(log, topic, args.frames)
            for name, seconds in extractors.items():
                print(f"{what}: {name:8s} {seconds * 1e3:7.2f} ms per frame; odometry step {step * 1e3:7.2f} ms; "
                      f"ratio {seconds / step:.2f}")


if __name__ == "__main__":
    main()
