"""The part of a log a run takes: --start, --duration, --max-frames and --every, the samples of
thinned frames kept."""

from __future__ import annotations

import pytest

from pipeline.errors import BadConfigError
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from pipeline.sources.window import check_window, window
from pipeline.types import SensorKind
from tests.conftest import ROOT, run_cli, shared_file

SAMPLE = ROOT / "data" / "sample.mcap"


def _frames(**window_keys: object) -> list:
    config = SourceConfig(primary_topic="/lidar/points", **window_keys)
    return list(window(McapSource(SAMPLE, config), config))


def test_start_duration_and_count_choose_by_stamp() -> None:
    every = _frames()
    first = every[0].stamp_ns
    part = _frames(start_s=0.5, duration_s=0.8)
    assert [f.stamp_ns for f in part] == [f.stamp_ns for f in every if 0.5e9 <= f.stamp_ns - first < 1.3e9]
    assert [f.index for f in part] == list(range(len(part))) and len(part) == 8
    assert len(_frames(start_s=0.5, max_frames=3)) == 3
    assert _frames(start_s=100.0) == []


def test_thinned_frames_hand_their_samples_to_the_next_one_kept() -> None:
    every = _frames()
    thinned = _frames(every=3)
    assert [f.stamp_ns for f in thinned] == [f.stamp_ns for f in every[::3]]
    kept_imu = [s.stamp_ns for f in thinned for s in f.imu]
    all_imu = [s.stamp_ns for f in every[:3 * (len(thinned) - 1) + 1] for s in f.imu]
    assert kept_imu == all_imu  # every IMU sample up to the last kept frame, in order


def test_the_cli_takes_the_window_and_a_landmark_log_is_not_thinned(tmp_path) -> None:
    result = run_cli("run", str(SAMPLE), "--topic", "/scan", "--start", "0.5", "--max-frames", "6", "--every", "2",
                     "--out", str(tmp_path))
    assert result.returncode == 0 and "6 frames in" in result.stdout, result.stderr
    with pytest.raises(BadConfigError, match="landmark log"):
        check_window(SourceConfig(every=2), SensorKind.LANDMARKS)
    bad = run_cli("run", str(shared_file("victoria-park/victoria_park.txt")), "--every", "2", "--out", str(tmp_path))
    assert bad.returncode == 2 and "without --every" in bad.stderr
