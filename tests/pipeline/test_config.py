"""The config root: defaults, YAML, overrides, and errors that name the bad key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline.config import SlamkitConfig, config_as_yaml, load_config
from pipeline.errors import BadConfigError


def test_defaults_and_overrides() -> None:
    cfg = load_config(None, ["source.primary_topic=/points", "source.sync_window_s=0.2", "source.skip_corrupt=true"])
    assert cfg.source.primary_topic == "/points"
    assert cfg.source.sync_window_s == 0.2 and cfg.source.skip_corrupt is True


def test_yaml_file_then_overrides(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("source:\n  base_frame: body\n  tf_cache_s: 5\n")
    cfg = load_config(path, ["source.tf_cache_s=7"])
    assert cfg.source.base_frame == "body" and cfg.source.tf_cache_s == 7


def test_unknown_key_names_key_and_valid_keys(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("source:\n  primary_topik: /points\n")
    with pytest.raises(BadConfigError, match=r"cfg.yaml: unknown key 'source.primary_topik' \(valid keys here: primary_topic"):
        load_config(path)
    with pytest.raises(BadConfigError, match=r"unknown key 'odometry.voxel_size' \(valid keys here: profile, min_range_m"):
        load_config(None, ["odometry.voxel_size=1"])
    valid = r"\(valid keys here: source, odometry, features, backend, mapping, output\)"
    with pytest.raises(BadConfigError, match=r"unknown key 'mapper' " + valid):
        load_config(None, ["mapper.resolution=1"])


def test_bad_values_and_bad_files(tmp_path: Path) -> None:
    with pytest.raises(BadConfigError, match=r"'source.tf_cache_s': Input should be greater than 0"):
        load_config(None, ["source.tf_cache_s=-1"])
    with pytest.raises(BadConfigError, match="expected key=value"):
        load_config(None, ["source.tf_cache_s"])
    with pytest.raises(BadConfigError, match="config file not found"):
        load_config(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("source: [unclosed\n")
    with pytest.raises(BadConfigError, match="not valid YAML"):
        load_config(broken)


def test_printed_defaults_load_back_as_the_defaults() -> None:
    text = config_as_yaml(SlamkitConfig())
    assert "# Topic of the primary sensor" in text
    assert SlamkitConfig.model_validate(yaml.safe_load(text)) == SlamkitConfig()


def test_output_formats_are_checked() -> None:
    assert load_config(None, ["output.formats=[tum, kitti]"]).output.formats == ["tum", "kitti"]
    with pytest.raises(BadConfigError, match=r"'output.formats.1': Input should be 'tum', 'kitti'"):
        load_config(None, ["output.formats=[tum, ply2]"])


@pytest.mark.parametrize("overrides,message", [
    (["odometry.min_range_m=200"], "must be below max_range_m"),
    (["odometry.max_range_m=inf"], "'odometry.max_range_m': Input should be a finite number"),
    (["odometry.laser.max_range_m=.nan"], "'odometry.laser.max_range_m': Input should be a finite number"),
])
def test_ranges_that_leave_no_point_are_config_errors(overrides: list[str], message: str) -> None:
    with pytest.raises(BadConfigError, match=message):
        load_config(None, overrides)
