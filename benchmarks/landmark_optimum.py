"""Landmark SLAM on Victoria Park against the batch optimum of the file's own model.

The reference is GTSAM's ``load2D`` graph of ``victoria_park.txt`` (the format's own reading of its
numbers) solved by Levenberg-Marquardt to convergence from slamkit's graph estimate. Each run is the
plain command a user types, in a subprocess; for each it prints the cost of its poses and landmarks
under the file's model, its landmarks' RMS distance from the optimum's (known ids), and for hidden
ids the number of landmarks and the association's precision and recall.
Run: ``.venv/bin/python benchmarks/landmark_optimum.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import recorded  # noqa: E402
from backends.landmark_graph import run_folder_values  # noqa: E402
from pipeline.sources.landmark_log import LandmarkLogSource  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VICTORIA = ROOT.parent / "shared" / "data" / "victoria-park" / "victoria_park.txt"
RUNS = {"graph": ["--backend", "graph"], "ekf": ["--backend", "ekf"],
        "ekf, hidden ids": ["--backend", "ekf", "--set", "backend.association=unknown"],
        "ekf, hidden ids, configs/victoria_park.yaml": ["--backend", "ekf", "--set", "backend.association=unknown",
                                                        "-c", "configs/victoria_park.yaml"],
        "fastslam": ["--backend", "fastslam"],
        "fastslam, hidden ids": ["--backend", "fastslam", "--set", "backend.association=unknown"],
        "seif": ["--backend", "seif"],
        "seif, hidden ids": ["--backend", "seif", "--set", "backend.association=unknown"],
        "ekf in submaps": ["--backend", "ekf", "--set", "backend.submaps.enabled=true"],
        "ekf in submaps, hidden ids": ["--backend", "ekf", "--set", "backend.submaps.enabled=true",
                                       "--set", "backend.association=unknown"]}  # run from ROOT


def main() -> dict[str, dict]:
    """Run and score every command; print a line each and return the figures by run name."""
    if not VICTORIA.exists():
        raise SystemExit(f"{VICTORIA} is absent: this benchmark needs ../shared/data")
    source = LandmarkLogSource(VICTORIA)
    for _ in source:
        pass
    graph, _ = gtsam.load2D(str(VICTORIA))
    work = Path(tempfile.mkdtemp(prefix="slamkit-optimum-"))
    folders, seconds = {}, {}
    for name, options in RUNS.items():
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "cli", "run", str(VICTORIA), "--out", str(work / str(len(folders))),
                               *options], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        seconds[name] = time.perf_counter() - started
        folders[name] = (work / str(len(folders)) / "latest").resolve()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    optimum = gtsam.LevenbergMarquardtOptimizer(graph, run_folder_values(folders["graph"], source.pose_ids), params).optimize()
    best = graph.error(optimum)
    print(f"the file's model (gtsam.load2D): {graph.size()} factors; its optimum, LM from the graph run: cost {best:.2f}")
    landmark_factor = next(graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), gtsam.BearingRangeFactor2D))
    sigmas = landmark_factor.noiseModel().sigmas()
    print(f"load2D reads a LANDMARK line's covariance (0.4 0 0.4 on every line) as bearing sigma {sigmas[0]:.3f} rad, "
          f"range sigma {sigmas[1]:.3f} m, as slamkit does by default (source.landmark_noise=load2d)")
    rows: dict[str, dict] = {}
    for name, folder in folders.items():
        metrics = json.loads((folder / "metrics.json").read_text())
        estimator, association = metrics["estimator"], metrics["accuracy"].get("association", {})
        rows[name] = {"seconds": seconds[name], "landmarks": estimator["landmarks"]}
        line = f"- {name}: {seconds[name]:.1f} s (the command, start-up included), {estimator['landmarks']} landmarks"
        if "unknown" not in " ".join(RUNS[name]):
            values = run_folder_values(folder, source.pose_ids)
            errors = [np.linalg.norm(np.asarray(values.atPoint2(k)) - optimum.atPoint2(k)) for k in values.keys()
                      if gtsam.Symbol(k).chr() == ord("l")]
            if name == "graph":  # a filter's poses are not smoothed: a cost of them says nothing
                line += (f"; cost under the file's model {graph.error(values):.2f} ({graph.error(values) / best - 1:+.2%}), "
                         f"under slamkit's reading of the file {estimator['final_cost']:.2f} (its optimum)")
            rows[name]["distance_m"] = float(np.sqrt(np.mean(np.square(errors))))
            line += f"; landmarks {rows[name]['distance_m']:.2f} m RMS from the optimum's"
        else:
            rows[name].update(precision=association["precision"], recall=association["recall"])
            line += f"; precision {association['precision']:.3f}, recall {association['recall']:.3f}"
        scales = estimator.get("noise_scales")
        if scales:
            line += f"; estimated noise scales {scales}"
        print(line)
    print(f"runs: slamkit run {VICTORIA.name} " + " | ".join(" ".join(o) for o in RUNS.values()))
    return rows


if __name__ == "__main__":
    with recorded("landmark-optimum"):
        main()
