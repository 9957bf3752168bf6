"""Every landmark backend side by side, in one table: Victoria Park against the batch optimum of the
file's model (known ids: the map's distance; ids hidden: landmarks, precision, recall) and the simulated
worlds of growing size (wall time per frame, path ATE against exact truth).

It runs ``benchmarks/landmark_optimum.py`` and ``benchmarks/landmark_scaling.py`` (their lines are
printed as they come), then the table. Run: ``.venv/bin/python benchmarks/backends.py [--sizes 100 1000 10000]
[--ekf-max 1000] [--graph-max 1000] [--plot]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import landmark_optimum, landmark_scaling  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

# backend -> its Victoria Park runs (known ids, ids hidden) by landmark_optimum's names
VICTORIA_RUNS = {"ekf": ("ekf", "ekf, hidden ids"), "graph": ("graph", None),
                 "fastslam": ("fastslam", "fastslam, hidden ids"), "seif": ("seif", "seif, hidden ids"),
                 "submaps": ("ekf in submaps", "ekf in submaps, hidden ids")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--ekf-max", type=int, default=1000)
    parser.add_argument("--graph-max", type=int, default=1000)
    parser.add_argument("--plot", action="store_true")
    args = parser.parse_args()
    park = landmark_optimum.main()
    worlds = landmark_scaling.main(["--sizes", *map(str, args.sizes), "--ekf-max", str(args.ekf_max),
                                    "--graph-max", str(args.graph_max), *(["--plot"] if args.plot else [])])
    header = ["backend", "VP known: from the optimum", "VP hidden: landmarks, precision, recall", "VP time (known, hidden)"]
    header += [f"N = {size}: ms a frame, ATE" for size in args.sizes]
    print("\n| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    for backend, (known, hidden) in VICTORIA_RUNS.items():
        row = [backend, f"{park[known]['distance_m']:.2f} m"]
        if hidden is None:
            row += ["(needs the ids)", f"{park[known]['seconds']:.1f} s"]
        else:
            h = park[hidden]
            row += [f"{h['landmarks']}, {h['precision']:.3f}, {h['recall']:.3f}",
                    f"{park[known]['seconds']:.1f} s, {h['seconds']:.1f} s"]
        for size in args.sizes:
            world = worlds.get(backend, {}).get(size)
            row.append("left out" if world is None else f"{world['ms_per_frame']:.2f} ms, {world['ate_m']:.3f} m")
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    with recorded("backends"):
        main()
