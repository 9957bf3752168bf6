"""Each frame's points, thinned and in its base frame, kept until the final poses are known.

A run's store streams them to its run folder: every ``chunk_scans`` frames become one
zstd-compressed chunk on disk, so only the chunk being filled is held in memory and a long log's
scans do not grow the process (a 10-minute drive keeps hundreds of megabytes of points). The
maps read the chunks back one at a time; ``slamkit export`` reads the same files.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from kiss_icp.voxelization import voxel_down_sample

from pipeline.errors import BadConfigError
from pipeline.outputs import atomic_write_bytes, write_json

INDEX = "index.json"  # the chunks a finished store holds, in order


@dataclass
class KeptScan:
    index: int
    points: np.ndarray  # (N, 3) float32, base frame at the frame's reported pose
    origin: np.ndarray  # (3,) the sensor's position in the base frame (where the rays start)
    planar: bool  # a 2D laser scan: every point is an obstacle hit


@dataclass
class ScanStore:
    """Thinned frames by index (float32, one point per voxel), in memory, or with ``folder`` in chunks on
    disk beside the one being filled; iterate it for the scans in the order they were added."""

    voxel_m: float
    folder: Path | None = None
    chunk_scans: int = 100
    pending: list[KeptScan] = field(default_factory=list)
    chunks: list[str] = field(default_factory=list)  # file names under ``folder``, in order
    scan_count: int = 0
    point_count: int = 0

    def add(self, index: int, points_base: np.ndarray, origin: np.ndarray, planar: bool) -> None:
        if len(points_base) == 0:
            return
        thinned = voxel_down_sample(np.ascontiguousarray(points_base, dtype=np.float64), self.voxel_m)
        self.pending.append(KeptScan(index, thinned.astype(np.float32), np.asarray(origin, dtype=np.float64), planar))
        self.scan_count += 1
        self.point_count += len(thinned)
        if self.folder is not None and len(self.pending) >= self.chunk_scans:
            self.flush()

    def __len__(self) -> int:
        return self.scan_count

    def __iter__(self) -> Iterator[KeptScan]:
        for name in self.chunks:
            assert self.folder is not None
            yield from _read_chunk(self.folder / name)
        yield from self.pending

    def flush(self) -> None:
        """Write the scans held in memory as the next chunk (a store without a folder keeps them)."""
        if self.folder is None or not self.pending:
            return
        name = f"{len(self.chunks):06d}.npz.zst"
        self.folder.mkdir(parents=True, exist_ok=True)
        _write_chunk(self.folder / name, self.pending)
        self.chunks.append(name)
        self.pending = []

    def finish(self) -> Path | None:
        """Every scan on disk and the index of its chunks written (a run resumed from a checkpoint may
        have left later chunks of the killed run: they are removed); the index's path."""
        if self.folder is None:
            return None
        self.flush()
        self.folder.mkdir(parents=True, exist_ok=True)
        for stale in set(p.name for p in self.folder.glob("*.npz.zst")) - set(self.chunks):
            (self.folder / stale).unlink()
        return write_json(self.folder / INDEX, {"voxel_m": self.voxel_m, "chunks": self.chunks,
                                                "scans": self.scan_count, "points": self.point_count})

    @classmethod
    def read(cls, folder: Path) -> ScanStore:
        """The store a finished run left in ``folder`` (its index names the chunks)."""
        try:
            index = json.loads((folder / INDEX).read_text())
        except (OSError, ValueError) as exc:
            raise BadConfigError(f"{folder / INDEX}: the run folder's scan index is unreadable ({exc}); run the log "
                                 "again with slamkit run") from exc
        return cls(float(index["voxel_m"]), folder, chunks=list(index["chunks"]), scan_count=int(index["scans"]),
                   point_count=int(index["points"]))


def _write_chunk(path: Path, scans: list[KeptScan]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, index=np.array([s.index for s in scans]), counts=np.array([len(s.points) for s in scans]),
             points=np.concatenate([s.points for s in scans]), origins=np.stack([s.origin for s in scans]),
             planar=np.array([s.planar for s in scans]))
    atomic_write_bytes(path, zstandard.ZstdCompressor(level=3).compress(buffer.getvalue()))


def _read_chunk(path: Path) -> list[KeptScan]:
    try:
        raw = zstandard.ZstdDecompressor().decompress(path.read_bytes())
    except (OSError, zstandard.ZstdError) as exc:
        raise BadConfigError(f"{path}: a chunk of the run's scans is unreadable ({exc}); run the log again") from exc
    with np.load(io.BytesIO(raw)) as data:
        starts = np.concatenate(([0], np.cumsum(data["counts"])))
        points = data["points"]
        return [KeptScan(int(i), points[a:b], o, bool(p)) for i, a, b, o, p in
                zip(data["index"], starts[:-1], starts[1:], data["origins"], data["planar"])]
