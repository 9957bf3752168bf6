"""Per-frame cost of each extractor, as a ratio to the KISS-ICP odometry step on the same frames.

A simulated park (64 x 1024 LiDAR) and corridor (2D laser) are written to a temporary folder; each
frame is stepped through the odometry (timed: the baseline) and then through every extractor that
reads it (timed), in the same process. ORB and SIFT with depth are timed on 640 x 480 RGB-D frames
(the real ch5 frames of ../shared/data when present, else a synthetic textured plane) against the
same KISS-ICP step of the LiDAR sweep.
Run: ``.venv/bin/python benchmarks/features.py [--frames 40]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from features.visual import ImageFeatureExtractor  # noqa: E402
from pipeline.vision.keypoints import camera_info_from_k  # noqa: E402
from pipeline.vision.config import VisualConfig  # noqa: E402
from pipeline.vision.motion import relative_motion  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.feature_stage import FeatureStage  # noqa: E402
from pipeline.odometry.kiss import KissOdometry  # noqa: E402
from pipeline.odometry.laser import LaserOdometry  # noqa: E402
from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import simulate  # noqa: E402
from pipeline.sources import open_source  # noqa: E402
from pipeline.types import Image, PixelFormat, SensorFrame, SensorKind  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

CH5 = Path(__file__).resolve().parents[2] / "shared" / "data" / "rgbd-stereo" / "ch5" / "rgbd"
K_CH5 = np.array([[518.0, 0.0, 325.5], [0.0, 519.0, 253.5], [0.0, 0.0, 1.0]])


def measure(log: Path, topic: str, frames: int) -> tuple[float, dict[str, float]]:
    """Mean seconds of the odometry step and of each extractor per frame."""
    config = load_config(None, [f"source.primary_topic={topic}", "features.extractors=[poles,planes,lines,corners,minima]"])
    source = open_source(log, config.source)
    stage = FeatureStage(config.features)
    odometry = KissOdometry(config.odometry) if topic.startswith("/lidar") else LaserOdometry(config.odometry.laser)
    step_seconds, extract_seconds, count = 0.0, {}, 0
    for frame in source:
        started = time.perf_counter()
        step = odometry.step(frame)
        step_seconds += time.perf_counter() - started
        deskewed = stage.deskewed(frame, odometry, step)
        for extractor in stage.extractors:
            if frame.kind in extractor.kinds:
                started = time.perf_counter()
                extractor.extract(deskewed if extractor.reads_deskewed else frame)
                extract_seconds[extractor.name] = extract_seconds.get(extractor.name, 0.0) + time.perf_counter() - started
        count += 1
        if count == frames:
            break
    return step_seconds / count, {name: s / count for name, s in extract_seconds.items()}


def rgbd_frames() -> tuple[list[SensorFrame], str]:
    """Five 640 x 480 RGB-D frames and where they come from."""
    info = camera_info_from_k(K_CH5, 640, 480)
    if CH5.exists():
        pairs = [(cv2.imread(str(CH5 / "color" / f"{i}.png"), cv2.IMREAD_GRAYSCALE),
                  cv2.imread(str(CH5 / "depth" / f"{i}.pgm"), cv2.IMREAD_UNCHANGED)) for i in range(1, 6)]
        where = "real ch5 frames"
    else:
        rng = np.random.default_rng(0)
        pairs = [(cv2.resize(rng.uniform(0, 255, (60, 80)).astype(np.uint8), (640, 480)),
                  np.full((480, 640), 2500, np.uint16)) for _ in range(5)]
        where = "synthetic texture (../shared/data absent)"
    frames = [SensorFrame(i, i, "/camera", SensorKind.CAMERA, Image(i, "camera", PixelFormat.MONO8, grey),
                          camera_info=info, depth=Image(i, "camera", PixelFormat.DEPTH_16UC1, depth))
              for i, (grey, depth) in enumerate(pairs)]
    return frames, where


def measure_images(repeats: int = 3) -> tuple[dict[str, float], dict[str, float], str]:
    """Mean seconds per frame of each image extractor, and of one relative motion between frames."""
    frames, where = rgbd_frames()
    extract, motion = {}, {}
    for name, config in (("orb", VisualConfig()), ("sift", VisualConfig(max_features=2000))):
        extractor = ImageFeatureExtractor(name, config)
        started = time.perf_counter()
        for _ in range(repeats):
            for frame in frames:
                extractor.extract(frame)
        extract[name] = (time.perf_counter() - started) / (repeats * len(frames))
        keypoints = [extractor.keypoints(frame) for frame in frames]
        started = time.perf_counter()
        for a, b in zip(keypoints, keypoints[1:]):
            relative_motion(a, b, K_CH5)
        motion[name] = (time.perf_counter() - started) / (len(frames) - 1)
    return extract, motion, where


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
            if topic.startswith("/lidar"):
                kiss_step = step
        extract, motion, where = measure_images()
        for name in extract:
            print(f"640 x 480 RGB-D image ({where}): {name:4s} keypoints with depth {extract[name] * 1e3:7.2f} ms per frame, "
                  f"ratio {extract[name] / kiss_step:.2f} to the KISS-ICP step of the sweep ({kiss_step * 1e3:.2f} ms); "
                  f"relative motion of two frames {motion[name] * 1e3:7.2f} ms")


if __name__ == "__main__":
    with recorded("features"):
        main()
