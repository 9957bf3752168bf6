"""EKF-SLAM speed: the Victoria Park run, and one correction at N landmarks against the textbook form.

The baseline is the same correction written as the textbooks write it, in the same process: the
full 2 x (2N+3) Jacobian H, K = P H^T (H P H^T + R)^-1 with full products, and the Joseph form
(I - KH) P (I - KH)^T + K R K^T with n x n matrices, O(n^3). slamkit's update reads the pose and
landmark columns only (O(n^2)). Targets: Victoria Park (read + filter) at most 2 s.
Run: ``.venv/bin/python benchmarks/ekf.py [--sizes 100 1000 5000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backends import point_landmark  # noqa: E402
from backends.config import EkfConfig  # noqa: E402
from backends.ekf_backend import EkfSlamBackend  # noqa: E402
from backends.ekf_slam import EkfSlam  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.evaluation import hide_ids  # noqa: E402
from pipeline.sources.landmark_log import LandmarkLogSource  # noqa: E402
from pipeline.types import EstimatorInput  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

VICTORIA = Path(__file__).resolve().parents[2] / "shared" / "data" / "victoria-park" / "victoria_park.txt"
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "victoria_park.yaml"


def victoria_park_seconds(path: Path, association: str) -> tuple[float, dict]:
    """Read + filter wall time; hidden ids use configs/victoria_park.yaml, as a user would."""
    config = EkfConfig() if association == "known" else load_config(CONFIG).backend
    started = time.perf_counter()
    backend = EkfSlamBackend(config, known_correspondence=association == "known")
    for f in LandmarkLogSource(path):
        backend.step(EstimatorInput(f.index, f.stamp_ns, f.control, f.observations if association == "known"
                                    else hide_ids(f.observations), scanned=f.scanned))
    return time.perf_counter() - started, backend.metrics()


def filter_with(landmarks: int, seed: int = 0) -> EkfSlam:
    """A filter holding ``landmarks`` landmarks with a full, positive definite covariance."""
    rng = np.random.default_rng(seed)
    ekf = EkfSlam(pose_covariance=np.diag([0.1, 0.1, 0.01]))
    n = 3 + 2 * landmarks
    ekf._x = np.concatenate((np.zeros(3), rng.uniform(-50, 50, 2 * landmarks)))
    ekf._first = ekf._x.copy()
    A = rng.normal(size=(n, 8)) * 0.05
    ekf._set(ekf._x, np.eye(n) * 0.2 + A @ A.T, ekf._first)
    ekf.n_landmarks = landmarks
    return ekf


def dense_update(x: np.ndarray, P: np.ndarray, j: int, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The textbook correction with full matrices."""
    n = len(x)
    k = 3 + 2 * j
    h, H_x, H_m = point_landmark.predict(x[:3], x[k:k + 2])
    H = np.zeros((2, n))
    H[:, :3], H[:, k:k + 2] = H_x, H_m
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    A = np.eye(n) - K @ H
    return x + K @ (z - h), A @ P @ A.T + K @ R @ K.T


def time_per_update(landmarks: int, repeats: int, dense: bool) -> float:
    ekf = filter_with(landmarks)
    R = np.eye(2) * 0.1
    z = point_landmark.predict(ekf.pose, ekf.x[3:5])[0] + 0.05
    started = time.perf_counter()
    for r in range(repeats):
        j = r % landmarks
        if dense:
            dense_update(ekf.x, ekf.P, j, z, R)
        else:
            ekf.update(j, z, R)
    return (time.perf_counter() - started) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 5000])
    parser.add_argument("--repeat", type=int, default=3, help="Victoria Park runs of each kind; the fastest counts")
    args = parser.parse_args()
    if VICTORIA.is_file():
        best: dict[str, float] = {}
        landmarks: dict[str, int] = {}
        for _ in range(args.repeat):  # interleaved, best of each: the machines are shared and noisy
            for association in ("known", "unknown"):
                seconds, metrics = victoria_park_seconds(VICTORIA, association)
                best[association] = min(best.get(association, np.inf), seconds)
                landmarks[association] = metrics["landmarks"]
        for association, seconds in best.items():
            print(f"Victoria Park, {association} correspondence: {seconds:.2f} s for 6969 frames "
                  f"({landmarks[association]} landmarks), fastest of {args.repeat}; target at most 2 s: "
                  f"{'met' if seconds <= 2 else 'missed'}")
    else:
        print(f"Victoria Park skipped: {VICTORIA} is absent")
    print(f"{'N':>6} {'slamkit (ms)':>13} {'textbook dense (ms)':>20} {'speed-up':>9}")
    for size in args.sizes:
        ours = time_per_update(size, max(3, 2000 // size), dense=False)
        dense = time_per_update(size, 1 if size >= 2000 else max(2, 200 // size), dense=True)
        print(f"{size:>6} {ours * 1e3:>13.3f} {dense * 1e3:>20.1f} {dense / ours:>8.0f}x")


if __name__ == "__main__":
    with recorded("ekf"):
        main()
