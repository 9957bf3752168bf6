"""The kept scans stream to the run folder in chunks: read back whole and in order, resumed from a
checkpoint without the killed run's later chunks, a damaged chunk named; the map gathered in batches."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadConfigError
from pipeline.mapping.cloud_map import assemble
from pipeline.mapping.scan_store import ScanStore


def _scan(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-20, 20, (500, 3))


def _contents(store: ScanStore) -> list[tuple[int, bytes]]:
    return [(s.index, s.points.tobytes()) for s in store]


def test_scans_go_to_disk_a_chunk_at_a_time_and_come_back_in_order(tmp_path: Path) -> None:
    store = ScanStore(0.5, tmp_path / "scans", chunk_scans=3)
    memory = ScanStore(0.5)
    for i in range(10):
        store.add(i, _scan(i), np.zeros(3), False)
        memory.add(i, _scan(i), np.zeros(3), False)
        assert len(store.pending) <= 2
    assert len(store.chunks) == 3 and len(list((tmp_path / "scans").glob("*.npz.zst"))) == 3
    assert _contents(store) == _contents(memory) and len(store) == 10
    store.finish()
    again = ScanStore.read(tmp_path / "scans")
    assert _contents(again) == _contents(memory) and again.point_count == memory.point_count


def test_a_store_resumed_from_its_checkpoint_forgets_the_killed_runs_later_chunks(tmp_path: Path) -> None:
    store = ScanStore(0.5, tmp_path / "scans", chunk_scans=2)
    for i in range(4):
        store.add(i, _scan(i), np.zeros(3), False)
    checkpoint = pickle.dumps(store)
    for i in range(4, 9):  # the run goes on, writes two more chunks, and is killed
        store.add(i, _scan(100 + i), np.zeros(3), False)
    resumed = pickle.loads(checkpoint)
    resumed.add(4, _scan(4), np.zeros(3), False)
    resumed.finish()
    assert [s.index for s in ScanStore.read(tmp_path / "scans")] == [0, 1, 2, 3, 4]
    assert sorted(p.name for p in (tmp_path / "scans").glob("*.npz.zst")) == ["000000.npz.zst", "000001.npz.zst",
                                                                               "000002.npz.zst"]


def test_a_damaged_chunk_is_named_with_the_fix(tmp_path: Path) -> None:
    store = ScanStore(0.5, tmp_path / "scans", chunk_scans=1)
    store.add(0, _scan(0), np.zeros(3), False)
    (tmp_path / "scans" / "000000.npz.zst").write_bytes(b"not zstd")
    with pytest.raises(BadConfigError, match="000000.npz.zst.*run the log again"):
        list(store)


def test_the_map_gathered_in_batches_is_the_map_of_one_pass() -> None:
    store = ScanStore(0.05)
    poses = {}
    for i in range(12):
        store.add(i, _scan(i), np.zeros(3), False)
        poses[i] = np.eye(4)
        poses[i][:3, 3] = (i * 3.0, 0.0, 0.0)
    whole = assemble(store, poses, 5.0)
    assert len(whole) < store.point_count / 2  # thinned: scans overlap
    batched = assemble(store, poses, 5.0, batch_points=1000)
    assert np.array_equal(np.unique(batched, axis=0), np.unique(whole, axis=0))  # the same points, in another order
    voxels = np.floor(whole / 5.0).astype(np.int64)
    assert len(np.unique(voxels, axis=0)) == len(whole)  # one point per voxel
