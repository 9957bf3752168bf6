"""PointCloud2 ingest throughput: slamkit's source against plain MCAP iteration, in the same run.

Writes a 64-beam log (``--scans`` sweeps of 64 x 2048 points, Ouster-like 32-byte points with a
uint32 nanosecond time field, zstd chunks) into a temporary folder, then reads it:

- baseline: ``mcap.reader.make_reader(...).iter_messages()``, no decoding at all;
- slamkit: ``McapSource`` SensorFrames with xyz (float64), per-point time, intensity, ring;
- peer: kiss-icp's own ``McapDataloader`` (xyz + time), if it runs.

Each reader runs ``--repeat`` times, interleaved; the best time of each is reported, and the
ratio slamkit / baseline in MB/s of message bytes (target: at least 0.9).
Run: ``.venv/bin/python benchmarks/ingest.py``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader  # noqa: E402

from pipeline.ros2.writer import Ros2LogWriter  # noqa: E402
from pipeline.sources.config import SourceConfig  # noqa: E402
from pipeline.sources.mcap_source import McapSource  # noqa: E402
from benchmarks.results import recorded  # noqa: E402

BEAMS, COLUMNS = 64, 2048
T0 = 1_700_000_000_000_000_000
OUSTER_LIKE = np.dtype({
    "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
    "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
    "itemsize": 48,
})


def sweep(k: int, rng: np.random.Generator) -> np.ndarray:
    """One organized 64 x 2048 sweep of a street-like scene (walls at 8 m and 12 m, a floor)."""
    az = np.linspace(0, 2 * np.pi, COLUMNS, endpoint=False)
    el = np.deg2rad(np.linspace(-22.5, 22.5, BEAMS))
    el_g, az_g = np.meshgrid(el, az, indexing="ij")
    wall = np.where(np.sin(az_g) > 0, 8.0, 12.0) / np.maximum(np.abs(np.sin(az_g)), 0.05)
    floor = np.where(el_g < 0, 1.8 / np.maximum(np.sin(-el_g), 1e-3), np.inf)
    r = np.minimum(np.minimum(wall, floor), 120.0) + rng.normal(0, 0.02, el_g.shape)
    points = np.zeros(BEAMS * COLUMNS, dtype=OUSTER_LIKE)
    points["x"] = (r * np.cos(el_g) * np.cos(az_g)).ravel()
    points["y"] = (r * np.cos(el_g) * np.sin(az_g)).ravel()
    points["z"] = (r * np.sin(el_g)).ravel()
    points["intensity"] = rng.uniform(0, 1000, points.size)
    points["t"] = np.tile(np.linspace(0, 99_951_171, COLUMNS).astype(np.uint32), BEAMS)
    points["ring"] = np.repeat(np.arange(BEAMS), COLUMNS)
    points["range"] = (r * 1000).astype(np.uint32).ravel()
    return points


def write_log(path: Path, scans: int) -> None:
    rng = np.random.default_rng(0)
    with Ros2LogWriter(path, chunk_size=8 * 1024 * 1024) as w:
        for k in range(scans):
            stamp = T0 + k * 100_000_000
            w.write_pointcloud("/os_cloud_node/points", sweep(k, rng), stamp, "os_sensor", height=BEAMS)


def plain_iteration(path: Path) -> int:
    total = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages():
            total += len(message.data)
    return total


def slamkit_source(path: Path) -> int:
    total = 0
    for frame in McapSource(path, SourceConfig()):
        assert frame.data.times is not None
        total += len(frame.data) * OUSTER_LIKE.itemsize
    return total


def kiss_icp_loader(path: Path) -> int:
    from kiss_icp.datasets.mcap import McapDataloader

    loader = McapDataloader(str(path), topic="/os_cloud_node/points")
    total = 0
    for i in range(len(loader)):
        points, _times = loader[i]
        total += len(points) * OUSTER_LIKE.itemsize
    return total


def best_time(fn: Callable[[Path], int], path: Path) -> tuple[float, int]:
    start = time.perf_counter()
    nbytes = fn(path)
    return time.perf_counter() - start, nbytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ouster64.mcap"
        start = time.perf_counter()
        write_log(path, args.scans)
        print(f"log: {args.scans} sweeps of {BEAMS * COLUMNS} points ({OUSTER_LIKE.itemsize} B each), "
              f"{path.stat().st_size / 1e6:.0f} MB zstd, written in {time.perf_counter() - start:.1f} s")
        readers: dict[str, Callable[[Path], int]] = {
            "mcap iter_messages (no decoding)": plain_iteration,
            "slamkit McapSource (xyz + time)": slamkit_source,
            "kiss-icp McapDataloader": kiss_icp_loader,
        }
        best: dict[str, float] = {}
        sizes: dict[str, int] = {}
        failed: dict[str, str] = {}
        for _ in range(args.repeat):
            for name, fn in readers.items():
                if name in failed:
                    continue
                try:
                    elapsed, nbytes = best_time(fn, path)
                except Exception as exc:  # the peer may not run; say why instead of stopping
                    failed[name] = f"{type(exc).__name__}: {exc}"
                    continue
                best[name] = min(best.get(name, float("inf")), elapsed)
                sizes[name] = nbytes
        baseline = "mcap iter_messages (no decoding)"
        message_bytes = sizes[baseline]
        for name in readers:
            if name in failed:
                print(f"{name:36s} failed: {failed[name]}")
                continue
            rate = message_bytes / best[name] / 1e6
            print(f"{name:36s} {best[name]:7.3f} s  {rate:8.1f} MB/s  ratio to baseline {best[baseline] / best[name]:.3f}")


if __name__ == "__main__":
    with recorded("ingest"):
        main()
