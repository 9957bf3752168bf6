"""PointCloud2 of every field layout survives a write to MCAP and a read through the source."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.ros2.pointcloud2 import infer_time_unit
from pipeline.ros2.writer import Ros2LogWriter
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource
from pipeline.types import PointCloud
from tests.conftest import T0

N = 512


def read_single_cloud(tmp_path: Path, points: np.ndarray, stamp_ns: int = T0, **layout: object) -> PointCloud:
    path = tmp_path / "cloud.mcap"
    with Ros2LogWriter(path) as w:
        w.write_pointcloud("/points", points, stamp_ns, "lidar", **layout)
    frames = list(McapSource(path, SourceConfig()))
    assert len(frames) == 1
    return frames[0].data


def layout(fields: list[tuple[str, str]], itemsize: int | None = None) -> np.dtype:
    """A structured dtype; with ``itemsize`` the points carry trailing padding."""
    base = np.dtype(fields)
    if itemsize is None:
        return base
    return np.dtype({"names": base.names, "formats": [base.fields[n][0] for n in base.names],
                     "offsets": [base.fields[n][1] for n in base.names], "itemsize": itemsize})


def xyz_of(points: np.ndarray) -> np.ndarray:
    return np.column_stack([points[a].astype(np.float64) for a in "xyz"])


def filled(dtype: np.dtype, n: int = N, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = np.zeros(n, dtype=dtype)
    for axis in "xyz":
        points[axis] = rng.uniform(-50, 50, n)
    return points


@pytest.mark.parametrize("float_type", ["<f4", "<f8"])
def test_xyz_float32_and_float64(tmp_path: Path, float_type: str) -> None:
    points = filled(layout([("x", float_type), ("y", float_type), ("z", float_type)]))
    cloud = read_single_cloud(tmp_path, points)
    np.testing.assert_array_equal(cloud.points_xyz, xyz_of(points))
    assert cloud.points_xyz.dtype == np.float64
    assert cloud.times is None and cloud.intensity is None and cloud.ring is None


def test_padding_inside_points_and_unknown_fields_are_skipped(tmp_path: Path) -> None:
    dtype = np.dtype({"names": ["x", "y", "z", "reflectivity", "ring", "ambient"],
                      "formats": ["<f4", "<f4", "<f4", "<u2", "<u1", "<u2"],
                      "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 48})
    points = filled(dtype)
    points["reflectivity"] = np.arange(N)
    points["ring"] = np.arange(N) % 64
    cloud = read_single_cloud(tmp_path, points)
    np.testing.assert_array_equal(cloud.points_xyz, xyz_of(points))
    np.testing.assert_array_equal(cloud.intensity, np.arange(N, dtype=np.float32))
    np.testing.assert_array_equal(cloud.ring, np.arange(N) % 64)


def test_organized_cloud_with_row_padding(tmp_path: Path) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")], itemsize=20))
    cloud = read_single_cloud(tmp_path, points, height=16, row_padding=12)
    np.testing.assert_array_equal(cloud.points_xyz, xyz_of(points))


def test_big_endian(tmp_path: Path) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")]))
    points["t"] = np.linspace(0, 99_000_000, N)
    cloud = read_single_cloud(tmp_path, points, big_endian=True)
    np.testing.assert_array_equal(cloud.points_xyz, xyz_of(points))
    assert cloud.times is not None
    np.testing.assert_allclose(cloud.times, points["t"] * 1e-9, atol=1e-12)


@pytest.mark.parametrize(
    ("name", "dtype", "raw_span", "scale"),
    [
        ("t", "<u4", 100_000_000, 1e-9),  # Ouster: uint32 nanosecond offsets
        ("offset_time", "<u4", 100_000_000, 1e-9),  # Livox: uint32 nanosecond offsets
        ("time", "<f4", 0.1, 1.0),  # Velodyne: float32 seconds from the scan start
        ("time_offset", "<u4", 100_000, 1e-6),  # microsecond offsets
        ("timestamp", "<f8", 0.1, 1.0),  # Hesai/Robosense: absolute float64 seconds (offset added below)
    ],
)
def test_time_field_names_and_units(tmp_path: Path, name: str, dtype: str, raw_span: float, scale: float) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (name, dtype)]))
    offsets = np.linspace(0, raw_span, N)
    absolute_base = 1_700_000_000.0 if name == "timestamp" else 0.0
    points[name] = absolute_base + offsets
    cloud = read_single_cloud(tmp_path, points)
    assert cloud.times is not None
    expected = (points[name].astype(np.float64) - points[name].min()) * scale
    np.testing.assert_allclose(cloud.times, expected, atol=1e-6)
    assert cloud.times.max() == pytest.approx(0.1, rel=1e-3)
    if name == "timestamp":
        assert abs(cloud.start_ns - 1_700_000_000 * 10**9) < 1_000  # absolute start kept to the microsecond
    else:
        assert cloud.start_ns == T0


def test_absolute_uint64_nanosecond_times(tmp_path: Path) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<u8")]))
    points["timestamp"] = T0 + np.linspace(0, 100_000_000, N).astype(np.uint64)
    cloud = read_single_cloud(tmp_path, points)
    assert cloud.start_ns == T0
    np.testing.assert_allclose(cloud.times, np.linspace(0, 0.1, N), atol=2e-9)


def test_negative_time_offsets_are_measured_from_the_first_point(tmp_path: Path) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("time", "<f4")]))
    points["time"] = np.linspace(-0.1, 0.0, N)  # some Velodyne drivers stamp the end of the sweep
    cloud = read_single_cloud(tmp_path, points)
    assert cloud.times.min() == 0.0 and cloud.times.max() == pytest.approx(0.1, rel=1e-5)
    assert abs(cloud.start_ns - (T0 - 100_000_000)) < 100  # float32 seconds: within 100 ns


def test_constant_time_field_is_not_used(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")]))
    cloud = read_single_cloud(tmp_path, points)
    assert cloud.times is None
    assert "constant or of no plausible unit" in caplog.text


def test_nan_and_inf_points_are_dropped_and_counted(tmp_path: Path) -> None:
    points = filled(layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]))
    points["intensity"] = np.arange(N)
    points["x"][::7] = np.nan
    points["z"][3::11] = np.inf
    bad = np.zeros(N, bool)
    bad[::7] = True
    bad[3::11] = True
    cloud = read_single_cloud(tmp_path, points)
    assert cloud.dropped_invalid == bad.sum()
    np.testing.assert_array_equal(cloud.points_xyz, xyz_of(points[~bad]))
    np.testing.assert_array_equal(cloud.intensity, np.arange(N)[~bad])


def test_infer_time_unit_prefers_nanoseconds_for_integers_and_seconds_for_floats() -> None:
    assert infer_time_unit("t", np.array([0, 50_000_000], np.uint32), is_integer=True).scale_to_s == 1e-9
    assert infer_time_unit("t", np.array([0, 50_000], np.uint32), is_integer=True).scale_to_s == 1e-6
    assert infer_time_unit("time", np.array([0.0, 0.05]), is_integer=False).scale_to_s == 1.0
    assert infer_time_unit("time", np.array([0.0, 0.0]), is_integer=False) is None
    assert infer_time_unit("time", np.array([0.0, 1e12]), is_integer=False) is None


def test_encoding_is_deterministic_with_padding_bytes() -> None:
    from pipeline.ros2.pointcloud2 import encode_pointcloud2

    dtype = layout([("x", "<f4"), ("y", "<f4"), ("z", "<f4")], itemsize=32)
    points = filled(dtype)
    first = encode_pointcloud2(points, T0, "lidar")["data"]
    second = encode_pointcloud2(points.copy(), T0, "lidar")["data"]
    assert first == second and len(first) == N * 32
    assert np.frombuffer(first, np.uint8).reshape(N, 32)[:, 12:].max() == 0
