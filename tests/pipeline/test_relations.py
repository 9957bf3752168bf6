"""The relation metric (Kümmerle et al. 2009): files, the error of known perturbations, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadDataError
from pipeline.geometry import planar_between
from pipeline.motion_models import compose_motion
from pipeline.relations import Relations, read_relations, relation_errors, sample_relations, write_relations
from tests.conftest import run_cli


def square_walk(n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (ns, from an epoch like the Intel log's) and poses of a walk round a 10 m square."""
    t = np.linspace(0.0, 4.0, n, endpoint=False)
    side, along = np.floor(t).astype(int), t % 1.0
    corners = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 0.0]])
    xy = corners[side] + (corners[side + 1] - corners[side]) * along[:, None]
    poses = np.column_stack((xy, side * np.pi / 2))
    return 976052857_337530000 + np.arange(n, dtype=np.int64) * 200_000_000, poses


def test_relations_round_trip_to_the_nanosecond(tmp_path: Path) -> None:
    stamps, poses = square_walk()
    relations = sample_relations(stamps, poses)
    assert len(relations) > 1000
    again = read_relations(write_relations(tmp_path / "walk.relations", relations))
    np.testing.assert_array_equal(again.stamps_ns, relations.stamps_ns)
    np.testing.assert_allclose(again.poses, relations.poses, atol=1e-9)
    travelled = np.abs(np.diff(relations.stamps_ns, axis=1)[:, 0]) / 200_000_000 * 0.2  # 0.2 m per pose on the walk
    closing = np.hypot(relations.poses[:, 0], relations.poses[:, 1]) <= 1.0
    assert np.all(((travelled >= 1.0 - 1e-9) & (travelled <= 10.0 + 1e-9)) | closing)
    assert np.any(closing & (travelled > 30))  # pairs across the loop's closure are there too


def test_error_is_invariant_to_the_frame_and_sees_a_displaced_pose() -> None:
    stamps, poses = square_walk()
    relations = sample_relations(stamps, poses)
    moved = np.array([compose_motion(np.array([3.0, -2.0, 0.7]), p) for p in poses])  # the same path elsewhere
    errors = relation_errors(stamps, moved, relations)
    assert errors["relations"] == len(relations) and errors["unmatched"] == 0
    assert errors["translation_mean_m"] < 1e-9 and errors["rotation_mean_deg"] < 1e-9
    displaced = poses.copy()
    displaced[50, :2] += [0.1, 0.0]  # one pose 10 cm off
    errors = relation_errors(stamps, displaced, relations)
    involved = np.any(relations.stamps_ns == stamps[50], axis=1)
    assert errors["translation_max_m"] == pytest.approx(0.1)
    assert errors["translation_mean_m"] == pytest.approx(0.1 * involved.mean())
    assert errors["translation_squared_mean_m2"] == pytest.approx(0.01 * involved.mean())


def test_relations_without_poses_are_counted_or_an_error(tmp_path: Path) -> None:
    stamps, poses = square_walk()
    relations = sample_relations(stamps, poses)
    errors = relation_errors(stamps[:100], poses[:100], relations)
    assert errors["unmatched"] > 0 and errors["relations"] + errors["unmatched"] == len(relations)
    with pytest.raises(BadDataError, match="same clock"):
        relation_errors(stamps + 10**9 * 3600, poses, relations)
    bad = tmp_path / "bad.relations"
    bad.write_text("1.0 2.0 0 0 0 0 0 0\n1.0 2.0 0.5 zero 0 0 0 0\n")
    with pytest.raises(BadDataError, match="bad.relations, line 2"):
        read_relations(bad)


def test_eval_relations_on_the_command_line(tmp_path: Path) -> None:
    stamps, poses = square_walk()
    estimate = poses.copy()
    estimate[:, 2] += np.linspace(0.0, 0.05, len(poses))  # a slow heading drift
    lines = [f"{s // 10**9}.{s % 10**9:09d} {x} {y} 0 0 0 {np.sin(t / 2)} {np.cos(t / 2)}"
             for s, (x, y, t) in zip(stamps, estimate)]
    (tmp_path / "est.tum").write_text("\n".join(lines) + "\n")
    write_relations(tmp_path / "walk.relations", sample_relations(stamps, poses))
    table = run_cli("eval", str(tmp_path / "est.tum"), "--relations", str(tmp_path / "walk.relations"))
    assert table.returncode == 0, table.stderr
    assert "translational (m)" in table.stdout and "rotational (deg)" in table.stdout
    figures = json.loads(run_cli("eval", str(tmp_path / "est.tum"), "--relations", str(tmp_path / "walk.relations"),
                                 "--json").stdout)
    expected = relation_errors(stamps, estimate, read_relations(tmp_path / "walk.relations"))
    assert figures["rotation_mean_deg"] == pytest.approx(expected["rotation_mean_deg"], rel=1e-6)
    assert figures["rotation_mean_deg"] > 0.01
    missing = run_cli("eval", str(tmp_path / "est.tum"))
    assert missing.returncode == 2 and "--relations" in missing.stderr and "Traceback" not in missing.stderr


def test_relations_type_is_what_the_file_holds() -> None:
    rel = Relations(np.array([[1, 2]], dtype=np.int64), np.array([[1.0, 0.0, 0.1]]))
    assert len(rel) == 1 and planar_between(rel.poses[0], rel.poses[0]) == pytest.approx(np.zeros(3))
