"""What Victoria Park's innovations say about its stated noise: the EKF's NIS of each re-sighting (known
ids), grouped by the frames since that tree was last seen, for the control scales given.

A filter whose stated noise is right sees a mean NIS of 2 (a point's dof) whatever the gap; white
control noise stated too small makes every gap's NIS large alike, and errors correlated over time
(a heading that drifts one way) make it grow with the gap: what an adaptive control scale fed by
the gated pairings of short gaps cannot see (docs/backends.md, "The noise a log states").
Run: ``.venv/bin/python benchmarks/landmark_noise_signals.py [--control-scales 1 7]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from backends.config import EkfConfig  # noqa: E402
from backends.ekf_backend import EkfSlamBackend  # noqa: E402
from benchmarks.results import recorded  # noqa: E402
from pipeline.sources.landmark_log import LandmarkLogSource  # noqa: E402
from pipeline.types import EstimatorInput  # noqa: E402

VICTORIA_PARK = ROOT.parent / "shared" / "data" / "victoria-park" / "victoria_park.txt"
GAPS = [(1, 2), (2, 5), (5, 20), (20, 100), (100, 1000), (1000, 10**6)]


def nis_by_gap(frames: list, control_scale: float) -> list[tuple[int, float]]:
    """(frames since the landmark was last corrected, NIS) of every re-sighting, known ids."""
    backend = EkfSlamBackend(EkfConfig(association="known", control_covariance_scale=control_scale), True)
    for f in frames:
        backend.step(EstimatorInput(f.index, f.stamp_ns, f.control, f.observations, scanned=f.scanned))
    last: dict[int, int] = {}
    corrections = iter(backend.nis)
    samples = []
    for index, key, _ in backend.associations:  # a landmark's first association adds it; the others correct it
        if key in last:
            samples.append((index - last[key], next(corrections)))
        last[key] = index
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--control-scales", type=float, nargs="+", default=[1.0, 7.0])
    args = parser.parse_args()
    if not VICTORIA_PARK.exists():
        raise SystemExit(f"{VICTORIA_PARK} is absent: this benchmark needs ../shared/data")
    frames = list(LandmarkLogSource(VICTORIA_PARK))
    for scale in args.control_scales:
        samples = np.array(nis_by_gap(frames, scale))
        print(f"control covariance x {scale:g} (known ids, load2D's reading): mean NIS of a re-sighting by frames since "
              f"the tree was last seen (dof 2)")
        for low, high in GAPS:
            chosen = samples[(samples[:, 0] >= low) & (samples[:, 0] < high), 1]
            print(f"  {low}-{high - 1}: {len(chosen)} re-sightings, mean {chosen.mean():.2f}, median {np.median(chosen):.2f}")


if __name__ == "__main__":
    with recorded("landmark-noise-signals"):
        main()
