"""The runner: stages checked before the run folder exists, the saved config is what ran."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_config
from pipeline.errors import BadConfigError
from pipeline.runner import run
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.landmark_world import LandmarkWorldConfig, simulate_landmark_world
from pipeline.simulation.simulate import simulate


@pytest.fixture(scope="module")
def park_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = SimulationConfig(world="park", duration_s=2.0, seed=3)
    cfg.lidar.beams, cfg.lidar.columns = 32, 512
    cfg.laser.enabled = False
    path = tmp_path_factory.mktemp("park") / "park.mcap"
    simulate(cfg, path)
    return path


def test_the_saved_config_is_what_ran_and_runs_the_same_again(park_log: Path, tmp_path: Path) -> None:
    first = run(park_log, load_config(None, ["mapping.enabled=false"], backend="ekf"), tmp_path / "a")
    saved = yaml.safe_load((first.folder / "config.yaml").read_text())
    # The sensor's defaults are in the file as the numbers that ran, not as "decide later".
    assert saved["backend"]["kind"] == "ekf" and saved["backend"]["association"] == "unknown"
    assert saved["backend"]["view_fov_deg"] == 360.0 and saved["backend"]["control_covariance_scale"] == 1.0
    assert saved["backend"]["view_range_m"] == pytest.approx(0.8 * saved["features"]["poles"]["max_range_m"])
    assert saved["odometry"]["voxel_size_m"] == pytest.approx(saved["odometry"]["max_range_m"] / 100)
    second = run(park_log, load_config(first.folder / "config.yaml"), tmp_path / "b")
    assert (second.folder / "config.yaml").read_text() == (first.folder / "config.yaml").read_text()
    assert second.metrics["estimator"]["landmarks"] == first.metrics["estimator"]["landmarks"]
    np.testing.assert_allclose(second.record.estimate_poses, first.record.estimate_poses, atol=1e-6)
    # The process's age at its first frame: after its own start, within what the test process has lived.
    assert 0 < first.metrics["first_frame_after_start_s"] < second.metrics["first_frame_after_start_s"]


def test_a_combination_that_cannot_run_leaves_no_run_folder(park_log: Path, tmp_path: Path) -> None:
    """A bad map file and a graph without ids on a landmark log are found before anything is written."""
    missing = tmp_path / "nowhere" / "landmarks.json"
    with pytest.raises(BadConfigError, match="backend.map"):
        run(park_log, load_config(None, [f"backend.map={missing}"], backend="ekf"), tmp_path / "runs")
    with pytest.raises(BadConfigError, match="unknown extractor"):
        run(park_log, load_config(None, ["features.extractors=[poles,pols]"], backend="ekf"), tmp_path / "runs")
    assert not (tmp_path / "runs").exists()


def _copy_without(source: Path, target: Path, topics: set[str]) -> Path:
    """``source`` rewritten without ``topics`` (and without its attachments)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as f_in, open(target, "wb") as f_out:
        writer = Writer(f_out)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(f_in).iter_messages():
            if channel.topic in topics:
                continue
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0))
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    return target


def test_truth_without_tf_is_used_with_the_identity_extrinsic(park_log: Path, tmp_path: Path,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    """A log with a ground-truth topic but no TF (common in real datasets) is still scored."""
    log = _copy_without(park_log, tmp_path / "no-tf.mcap", {"/tf", "/tf_static"})
    result = run(log, load_config(), tmp_path / "runs")
    assert (result.folder / "ground_truth.tum").exists() and result.metrics["accuracy"]["ape"]["rmse_m"] < 1.0
    assert "identity extrinsic" in caplog.text


def test_a_truncated_simulated_log_runs_every_backend_without_its_attachment(park_log: Path, tmp_path: Path,
                                                                              caplog: pytest.LogCaptureFixture) -> None:
    data = park_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])  # the attachment of true landmarks is at the end: gone
    for backend in ("ekf", "graph"):
        result = run(cut, load_config(backend=backend), tmp_path / backend)
        assert result.exit_code == 0 and result.metrics["frames"] >= 10, result.interrupted
    assert "true landmarks (attachment landmarks.json) cannot be read" in caplog.text


def test_a_fault_inside_a_stage_is_raised_after_the_folder_is_written(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """An internal error at frame 40 of a landmark log: the folder holds the 40 frames before it (trajectory,
    map, metrics saying why it stopped) and the error itself reaches the caller."""
    from backends.seif_filter import SparseInformationFilter

    log = tmp_path / "world.txt"
    simulate_landmark_world(LandmarkWorldConfig(landmarks=50, seed=1), log)
    sparsify = SparseInformationFilter.sparsify
    calls = iter(range(10**6))

    def failing(self: SparseInformationFilter) -> int:
        if next(calls) == 40:
            raise np.linalg.LinAlgError("Singular matrix")
        return sparsify(self)

    monkeypatch.setattr(SparseInformationFilter, "sparsify", failing)
    with pytest.raises(np.linalg.LinAlgError, match="Singular"):
        run(log, load_config(None, ["output.formats=[tum,landmarks]"], backend="seif"), tmp_path / "runs",
            folder=tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["frames"] == 40 and metrics["estimator"]["landmarks"] > 0
    assert metrics["interrupted"].startswith("stopped by an internal error at frame 40: LinAlgError")
    assert len(np.loadtxt(tmp_path / "run" / "trajectory.tum", ndmin=2)) == 40
