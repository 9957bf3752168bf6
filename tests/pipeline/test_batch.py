"""``slamkit batch``: a plan expanded into named runs, run in a local pool and on Ray with one
table, resumed after a kill with only the missing runs."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.batch.execute import completed
from pipeline.batch.plan import BatchPlan, expand, read_plan
from pipeline.batch.runner import report, run_batch
from pipeline.errors import BadConfigError
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from tests.conftest import ROOT

PLAN = """logs: [log*.mcap]
backends: [none, ekf]
grid: {odometry.voxel_size_m: [0.5, 1.0]}
set: {mapping.enabled: false}
"""


@pytest.fixture(scope="module")
def plan_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 1.5 s city drives (16 x 360 LiDAR, IMU, wheels) and the issue's smallest plan over them."""
    folder = tmp_path_factory.mktemp("batch")
    for seed in range(3):
        cfg = SimulationConfig(world="city", duration_s=1.5, seed=seed)
        cfg.lidar.beams, cfg.lidar.columns = 16, 360
        cfg.laser.enabled = False
        simulate(cfg, folder / f"log{seed}.mcap")
    (folder / "plan.yaml").write_text(PLAN)
    return folder


def test_a_plan_expands_into_named_runs(tmp_path: Path) -> None:
    for name in ("a.mcap", "b.mcap", "c.mcap"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "plan.yaml").write_text(PLAN.replace("log*.mcap", "'*.mcap'"))
    specs = expand(read_plan(tmp_path / "plan.yaml"), tmp_path)
    assert len(specs) == 12 and len({s.name for s in specs}) == 12
    # The name is the log and the config's hash: the same settings name alike on every log.
    by_settings = {}
    for spec in specs:
        by_settings.setdefault((spec.backend, spec.changed["odometry.voxel_size_m"]), set()).add(spec.name.split("-")[1])
    assert all(len(hashes) == 1 for hashes in by_settings.values()) and len(by_settings) == 4
    assert specs[0].config().mapping.enabled is False


def test_a_bad_plan_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "a.mcap").write_bytes(b"")
    with pytest.raises(BadConfigError, match="unknown key 'odometry.voxel'"):
        expand(BatchPlan(logs=["a.mcap"], grid={"odometry.voxel": [1]}), tmp_path)
    with pytest.raises(BadConfigError, match="matches no file"):
        expand(BatchPlan(logs=["missing/*.mcap"]), tmp_path)
    (tmp_path / "plan.yaml").write_text("logs: [a.mcap]\nbackend: [ekf]\n")
    with pytest.raises(BadConfigError, match="unknown key 'backend'"):
        read_plan(tmp_path / "plan.yaml")


def _table(batch: Path) -> list[dict]:
    return list(csv.DictReader((batch / "batch.csv").open()))


@pytest.mark.timeout(300)
def test_local_pool_and_ray_give_one_table(plan_folder: Path, tmp_path: Path) -> None:
    local = run_batch(plan_folder / "plan.yaml", tmp_path / "local", jobs=2)
    assert len(local.outcomes) == 12 and not local.failed
    rows = _table(tmp_path / "local")
    assert len(rows) == 12 and {r["status"] for r in rows} == {"ok"}
    assert {r["backend"] for r in rows} == {"none", "ekf"} and all(float(r["ate_m"]) < 1.0 for r in rows)
    assert all(int(r["landmarks"]) > 0 for r in rows if r["backend"] == "ekf")
    assert (tmp_path / "local" / "batch.md").is_file() and (tmp_path / "local" / "ate_vs_odometry_voxel_size_m.png").is_file()
    again = run_batch(plan_folder / "plan.yaml", tmp_path / "local", jobs=2)
    assert len(again.skipped) == 12 and again.outcomes == []
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_batch(plan_folder / "plan.yaml", tmp_path / "ray", jobs=2, ray=True)
    finally:
        ray.shutdown()
    assert len(on_ray.outcomes) == 12 and not on_ray.failed
    for a, b in zip(rows, _table(tmp_path / "ray")):
        assert (a["run"], a["status"], a["frames"], a["landmarks"]) == (b["run"], b["status"], b["frames"], b["landmarks"])
        assert float(a["ate_m"]) == pytest.approx(float(b["ate_m"]), abs=1e-3)
    (tmp_path / "ray" / "batch.csv").unlink()
    assert len(report(tmp_path / "ray")) == 12 and (tmp_path / "ray" / "batch.csv").is_file()


def test_a_run_killed_before_its_outcome_is_written_is_not_complete(tmp_path: Path) -> None:
    """The runner writes metrics.json, then the batch its outcome: a kill between the two leaves a run
    that a resumed batch must run again, or its table row says "not run" (seen once under load)."""
    (tmp_path / "metrics.json").write_text('{"interrupted": null}')
    assert not completed(tmp_path)
    (tmp_path / "batch_outcome.json").write_text('{"status": "ok"}')
    assert completed(tmp_path)
    (tmp_path / "metrics.json").write_text('{"interrupted": "interrupted by the user"}')
    assert not completed(tmp_path)


@pytest.mark.timeout(300)
def test_a_killed_batch_reruns_only_the_missing_runs(plan_folder: Path, tmp_path: Path) -> None:
    batch = tmp_path / "killed"
    command = [str(Path(sys.executable).parent / "slamkit"), "batch", str(plan_folder / "plan.yaml"), "--out", str(batch)]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and sum(completed(p) for p in batch.glob("log*")) < 3:
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)  # the batch and its worker, mid-run
    process.wait()
    done_before = sum(completed(p) for p in batch.glob("log*"))
    assert 3 <= done_before < 12
    resumed = run_batch(plan_folder / "plan.yaml", batch, jobs=2)
    assert len(resumed.skipped) == done_before and len(resumed.outcomes) == 12 - done_before
    assert {r["status"] for r in _table(batch)} == {"ok"}
