"""2D laser SLAM on the real Intel and FR079 logs: the relation metric (Kümmerle et al. 2009) of
the scan-matching odometry (``--backend none``), EKF-SLAM (``ekf``) and the pose graph (``graph``),
and each run's speed as a multiple of the log's real time.

The relations are sampled from the SLAM-corrected logs beside the raw ones (every pair of corrected
scans 1-10 m of travel apart, and every pair farther apart by travel that lies within 1 m: the
pairs that close loops), each corrected scan matched to its raw scan by its ranges and stamped
with the raw scan's ipc_timestamp, as slamkit stamps a CARMEN scan. They are written beside the
runs, so ``slamkit eval RUN/trajectory.tum --relations FILE`` gives the same figures. Last, each
trajectory and the corrected log itself are compared with pairwise ICP of consecutive corrected
scans: the corrected poses carry noise of their own, a floor under any figure against them.
Run: ``.venv/bin/python benchmarks/laser_slam.py [--logs intel fr079] [--backends none ekf graph]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.results import recorded  # noqa: E402
from pipeline.evaluation import read_trajectory  # noqa: E402
from pipeline.geometry import planar_between  # noqa: E402
from pipeline.odometry.config import LaserMatcherConfig  # noqa: E402
from pipeline.odometry.laser import LineMap, match_to_lines  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.relations import (read_relations, sample_relations, trajectory_relation_errors,  # noqa: E402
                                write_relations)
from pipeline.runner import run  # noqa: E402
from pipeline.sources.carmen import CarmenSource, corrected_reference  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "laser-2d"
LOGS = {"intel": ("intel.clf.bz2", "intel-corrected.log.gz", 1),
        "fr079": ("fr079.clf.bz2", "freiburg-079-corrected.log.gz", 3)}  # (raw, corrected, every n-th corrected scan)


def relations_for(name: str, folder: Path) -> Path:
    raw, corrected, every = LOGS[name]
    stamps, poses = corrected_reference(DATA / raw, DATA / corrected)
    relations = sample_relations(stamps, poses, every=every)
    print(f"{name}: {len(poses)} corrected scans matched to raw scans, {len(relations)} relations")
    return write_relations(folder / f"{name}.relations", relations)


def _scan_points(frame) -> np.ndarray:
    scan = frame.data
    keep = scan.valid & (scan.ranges < 40.0)
    r, a = scan.ranges[keep].astype(np.float64), scan.angles[keep]
    return np.column_stack((r * np.cos(a), r * np.sin(a)))


def pairwise_agreement(name: str, trajectories: dict[str, Path]) -> None:
    """How far each trajectory, and the corrected log itself, are from what consecutive corrected
    scans say of each other: point-to-line ICP of each scan against the one before (their ranges
    are the raw log's), started from the corrected relative pose, kept where 60% of it fits."""
    raw, corrected, _ = LOGS[name]
    stamps, reference = corrected_reference(DATA / raw, DATA / corrected)
    frames = list(CarmenSource(DATA / corrected, "logger"))
    if len(frames) != len(reference):
        print(f"{name}: {len(reference)} of {len(frames)} corrected scans matched; pairwise check skipped")
        return
    estimates = {}
    for label, path in trajectories.items():
        T = np.asarray(read_trajectory(path).poses_se3)
        times = np.round(np.asarray(read_trajectory(path).timestamps) * 1e9).astype(np.int64)
        index = np.searchsorted(times, stamps).clip(0, len(times) - 1)
        estimates[label] = np.column_stack((T[index, 0, 3], T[index, 1, 3], np.arctan2(T[index, 1, 0], T[index, 0, 0])))
    config = LaserMatcherConfig(max_correspondence_m=0.3, huber_m=0.03, max_iterations=40)
    gaps: dict[str, list[np.ndarray]] = {"corrected log": [], **{label: [] for label in estimates}}
    for a in range(len(frames) - 1):
        lines = LineMap(0.03)
        lines.add(_scan_points(frames[a]))
        match = match_to_lines(_scan_points(frames[a + 1]), lines, planar_between(reference[a], reference[a + 1]), config)
        if match.inlier_share < 0.6:
            continue
        gaps["corrected log"].append(planar_between(planar_between(reference[a], reference[a + 1]), match.pose))
        for label, poses in estimates.items():
            gaps[label].append(planar_between(planar_between(poses[a], poses[a + 1]), match.pose))
    for label, found in gaps.items():
        error = np.array(found)
        print(f"{name}: {label:13} against pairwise ICP of {len(error)} consecutive corrected scans: "
              f"{np.hypot(error[:, 0], error[:, 1]).mean():.4f} m, {np.degrees(np.abs(error[:, 2])).mean():.3f} deg mean")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    parser.add_argument("--backends", nargs="+", default=["none", "ekf", "graph"], choices=["none", "ekf", "graph"])
    parser.add_argument("--out", type=Path, default=None, help="Folder for the runs and relations (default: a temporary one)")
    args = parser.parse_args()
    if not DATA.exists():
        sys.exit(f"{DATA} is missing: this benchmark needs the shared laser logs")
    out = args.out or Path(tempfile.mkdtemp(prefix="laser-slam-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'log':6} {'backend':8} {'relations':>9} {'trans mean':>10} {'trans std':>9} {'rot mean':>8} {'rot std':>7} "
          f"{'scans/s':>8} {'x real time':>11} {'closures':>8}")
    rows, folders = [], {}
    for name in args.logs:
        relations = relations_for(name, out)
        for backend in args.backends:
            result = run(DATA / LOGS[name][0], load_config(None, [], backend=backend), out_root=out / f"{name}-{backend}")
            folders[name, backend] = result.folder / "trajectory.tum"
            metric = trajectory_relation_errors(result.folder / "trajectory.tum", read_relations(relations))
            stamps = [s.stamp_ns for s in result.steps]
            duration_s = (stamps[-1] - stamps[0]) / 1e9
            closures = result.metrics.get("estimator", {}).get("loop_closures", "")
            rows.append(f"{name:6} {backend:8} {metric['relations']:>9} {metric['translation_mean_m']:>10.4f} "
                        f"{metric['translation_std_m']:>9.4f} {metric['rotation_mean_deg']:>8.3f} "
                        f"{metric['rotation_std_deg']:>7.3f} {result.metrics['frames_per_second']:>8.1f} "
                        f"{duration_s / result.metrics['runtime_s']:>11.1f} {closures!s:>8}")
            print(rows[-1], flush=True)
    print("translational error in metres, rotational in degrees (mean and standard deviation over the relations); "
          "scans/s and x real time over the whole run, outputs excluded")
    for name in args.logs:
        pairwise_agreement(name, {backend: path for (log, backend), path in folders.items() if log == name})
    print(f"runs and relations in {out}")


if __name__ == "__main__":
    with recorded("laser-slam"):
        main()
