"""Wall time of one 12-run batch (three simulated 3 s city drives x two voxel sizes x backends none
and ekf) with ``--jobs 1``, ``--jobs 2`` and a local Ray of two CPUs, as ratios to ``--jobs 1``
measured in the same process; and Ray's own start-up (``ray.init`` and ``ray.shutdown``).

Run: ``.venv/bin/python benchmarks/batch.py``.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import recorded  # noqa: E402
from pipeline.batch.runner import run_batch  # noqa: E402
from pipeline.simulation.config import SimulationConfig  # noqa: E402
from pipeline.simulation.simulate import simulate  # noqa: E402

PLAN = """logs: [log*.mcap]
backends: [none, ekf]
grid: {odometry.voxel_size_m: [0.5, 1.0]}
set: {mapping.enabled: false}
"""


def main() -> None:
    import ray

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for seed in range(3):
            cfg = SimulationConfig(world="city", duration_s=3.0, seed=seed)
            cfg.lidar.beams, cfg.lidar.columns = 32, 1024
            cfg.laser.enabled = False
            simulate(cfg, folder / f"log{seed}.mcap")
        (folder / "plan.yaml").write_text(PLAN)
        seconds: dict[str, float] = {}
        for label, jobs, on_ray in (("--jobs 1", 1, False), ("--jobs 2", 2, False), ("--ray (2 CPUs)", 2, True)):
            started = time.perf_counter()
            result = run_batch(folder / "plan.yaml", folder / label.replace(" ", "_"), jobs=jobs, ray=on_ray)
            seconds[label] = time.perf_counter() - started
            assert len(result.outcomes) == 12 and not result.failed, [o.status for o in result.failed]
        started = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        ray.shutdown()
        startup = time.perf_counter() - started
    print("12 runs (3 city drives of 3 s, 32 x 1024, 30 sweeps each; voxel 0.5 and 1.0 m; backends none and ekf):")
    base = seconds["--jobs 1"]
    for label, value in seconds.items():
        print(f"  slamkit batch {label:15s} {value:6.1f} s   ratio to --jobs 1: {value / base:.2f}")
    print(f"  Ray's start-up and shutdown on this machine: {startup:.1f} s (part of the --ray row)")


if __name__ == "__main__":
    with recorded("batch"):
        main()
