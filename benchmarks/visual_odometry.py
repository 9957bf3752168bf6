"""Camera odometry's frames per second against the sensor's rate, and its accuracy, ORB beside SIFT.

Simulated logs with exact truth are written to a temporary folder: an RGB-D walk down the hallway
(640 x 480 at 30 Hz) and a KITTI-sized stereo drive through the city (1241 x 376, fx 718, 0.54 m
baseline, at 10 Hz). Their frames are decoded first; then each frame is stepped through the visual
odometry (timed), so the ratio is the odometry's own pace against the sensor's. The whole
``slamkit run`` (decoding, every output) is timed too, for ORB, the default, with no backend, with
the EKF over the points (its cost per keyframe: association and update) and with the
bundle-adjusting graph (its cost per keyframe: iSAM2's updates, the loop search).
Run: ``.venv/bin/python benchmarks/visual_odometry.py [--seconds 4]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.results import recorded  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.evaluation import aligned_ate_rmse  # noqa: E402
from pipeline.odometry.config import VisualOdometryConfig  # noqa: E402
from pipeline.odometry.visual import VisualOdometry  # noqa: E402
from pipeline.runner import run  # noqa: E402
from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import simulate  # noqa: E402
from pipeline.sources import open_source  # noqa: E402
from pipeline.sources.config import SourceConfig  # noqa: E402


def rgbd_log(folder: Path, seconds: float) -> Path:
    simulation = SimulationConfig(world="hallway", duration_s=seconds, seed=0)
    simulation.lidar.enabled = False
    simulation.rgbd.enabled, simulation.rgbd.rate_hz = True, 30.0
    simulate(simulation, folder / "rgbd.mcap")
    return folder / "rgbd.mcap"


def stereo_log(folder: Path, seconds: float) -> Path:
    simulation = SimulationConfig(world="city", duration_s=seconds, seed=0)
    simulation.lidar.enabled = False
    stereo = simulation.stereo
    stereo.enabled, stereo.rate_hz = True, 10.0
    stereo.width, stereo.height, stereo.fx, stereo.baseline_m = 1241, 376, 718.0, 0.54
    simulate(simulation, folder / "stereo.mcap")
    return folder / "stereo.mcap"


def odometry_pace(log: Path, detector: str) -> tuple[float, float, float, dict]:
    """Frames per second of the odometry alone, its SE(3)-aligned ATE, the path's length, its own figures."""
    frames = list(open_source(log, SourceConfig()))
    odometry = VisualOdometry(VisualOdometryConfig(detector=detector))  # type: ignore[arg-type]
    poses = []
    started = time.perf_counter()
    for frame in frames:
        poses.append(odometry.step(frame).T_odom_base)
    seconds = time.perf_counter() - started
    truth = np.array([f.ground_truth.T[:3, 3] for f in frames])  # type: ignore[union-attr]
    estimate = np.array([T[:3, 3] for T in poses])
    path = float(np.linalg.norm(np.diff(truth, axis=0), axis=1).sum())
    return len(frames) / seconds, aligned_ate_rmse(estimate, truth), path, odometry.metrics()["visual"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="Seconds of each simulated log")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cases = ((rgbd_log(folder, args.seconds), "RGB-D 640 x 480", 30.0),
                 (stereo_log(folder, args.seconds), "stereo 1241 x 376", 10.0))
        for log, what, rate in cases:
            for detector in ("orb", "sift"):
                fps, ate, path, figures = odometry_pace(log, detector)
                print(f"{what}, {detector:4s}: odometry {fps:5.1f} frames/s, ratio {fps / rate:.2f} to the sensor's "
                      f"{rate:.0f} Hz; ATE {ate:.3f} m over {path:.1f} m ({100 * ate / path:.2f}%), "
                      f"{figures['keyframes']} keyframes, {figures['lost_frames']} lost, "
                      f"median {figures['median_inliers']:.0f} inliers")
            for backend in ("none", "ekf", "graph"):
                result = run(log, load_config(backend=backend), folder / "runs")
                metrics = result.metrics
                fps = metrics["frames_per_second"]
                ape = metrics["accuracy"]["ape"]["rmse_m"]
                line = (f"{what}, slamkit run --backend {backend:5s} (decoding and every output): {fps:5.1f} frames/s, "
                        f"ratio {fps / rate:.2f}; APE {ape:.3f} m")
                if backend != "none":
                    estimator = metrics["estimator"]
                    per_keyframe = metrics["stage_seconds"]["estimator"] / max(estimator["keyframes"], 1)
                    points = estimator["map_points"] if backend == "graph" else estimator["landmarks"]
                    line += (f"; backend {1e3 * per_keyframe:.1f} ms per keyframe ({estimator['keyframes']} keyframes, "
                             f"{points} points)")
                    if backend == "graph":
                        line += f", final bundle adjustment {estimator['batch_seconds']:.2f} s"
                print(line)


if __name__ == "__main__":
    with recorded("visual-odometry"):
        main()
