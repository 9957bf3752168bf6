"""How well the Victoria Park file's landmark ids can be matched at all: ids that look like one tree.

Solves the file with its ids (GTSAM batch LM, as the tests' reference) and lists the pairs of ids
whose trees come out closer than ``--near`` metres, with how often each was seen, over which frames,
and in how many frames both were seen. A pair never seen together, that close (the observations'
standard deviation is 0.63 m per axis), is one trunk, or two no extractor or gate can tell apart:
an association that makes it one landmark scores the less frequent id's sightings as wrong. The
precision that leaves, with every other sighting right, is the most any such association reaches.
Run: ``.venv/bin/python benchmarks/victoria_park_labels.py [--near 1.0]``.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from itertools import combinations
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backends.landmark_graph import solve_landmark_log  # noqa: E402
from pipeline.sources.landmark_log import LandmarkLogSource  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

VICTORIA = Path(__file__).resolve().parents[2] / "shared" / "data" / "victoria-park" / "victoria_park.txt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=VICTORIA)
    parser.add_argument("--near", type=float, default=1.0, help="ids closer than this (m) are listed")
    args = parser.parse_args()
    frames = list(LandmarkLogSource(args.log))
    landmarks = solve_landmark_log(frames).landmarks
    sightings: dict[int, list[int]] = {}
    together: Counter = Counter()
    for frame in frames:
        ids = sorted({o.landmark_id for o in frame.observations})
        for i in ids:
            sightings.setdefault(i, []).append(frame.index)
        together.update(combinations(ids, 2))
    total = sum(len(s) for s in sightings.values())
    lost = 0
    print(f"{len(sightings)} ids, {total} sightings; pairs of ids closer than {args.near} m in the batch solution:")
    for a, b in combinations(sorted(landmarks), 2):
        distance = float(np.linalg.norm(np.asarray(landmarks[a]) - np.asarray(landmarks[b])))
        if distance >= args.near:
            continue
        both = together[(a, b)]
        if both == 0:
            lost += min(len(sightings[a]), len(sightings[b]))
        print(f"  {a}/{b}: {distance:.2f} m apart, seen together in {both} frames; {a} seen {len(sightings[a])} times "
              f"(frames {sightings[a][0]}-{sightings[a][-1]}), {b} {len(sightings[b])} times "
              f"(frames {sightings[b][0]}-{sightings[b][-1]})")
    print(f"pairs never seen together make {lost} sightings wrong when each is one landmark: "
          f"precision at most {1 - lost / total:.3f} against the ids")


if __name__ == "__main__":
    with recorded("victoria_park_labels"):
        main()
