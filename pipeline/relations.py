"""The relation metric of Kümmerle et al. 2009 ("On measuring the accuracy of SLAM algorithms"):
an estimate is scored by how well it reproduces known relative poses between pairs of its scans.

A ``.relations`` file holds one relation per line, ``t1 t2 x y z roll pitch yaw``: the pose of the
robot at time t2 in its frame at time t1 (metres, radians; planar logs leave z, roll, pitch 0). For
each relation the estimate's own relative pose between the poses stamped t1 and t2 is compared
with it: the error is the relative pose of one in the other, its translation's length and its angle.
Written here: evo scores whole trajectories (APE, RPE over consecutive steps), not given pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import BadDataError
from pipeline.evaluation import nearest_stamps, read_trajectory
from pipeline.geometry import planar_between


@dataclass(frozen=True)
class Relations:
    """Pairs of stamps (ns) and the planar pose (x, y, yaw) of the second in the first's frame."""

    stamps_ns: np.ndarray  # (M, 2) int64
    poses: np.ndarray  # (M, 3)

    def __len__(self) -> int:
        return len(self.poses)


def read_relations(path: str | Path) -> Relations:
    """A ``.relations`` file; a line that is not eight numbers is an error naming it."""
    path = Path(path)
    if not path.exists():
        raise BadDataError(f"{path}: no such relations file")
    stamps, poses = [], []
    with open(path) as f:
        for number, line in enumerate(f, start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = line.split()
            try:
                values = [float(v) for v in fields]
            except ValueError:
                values = []
            if len(values) != 8 or not np.all(np.isfinite(values)):
                raise BadDataError(f"{path}, line {number}: a relation is eight numbers 't1 t2 x y z roll pitch yaw'; "
                                   f"got {line.strip()[:80]!r}")
            stamps.append((_nanoseconds(fields[0]), _nanoseconds(fields[1])))
            poses.append((values[2], values[3], values[7]))
    if not poses:
        raise BadDataError(f"{path}: holds no relations")
    return Relations(np.array(stamps, dtype=np.int64), np.array(poses))


def _nanoseconds(text: str) -> int:
    """Seconds written in decimal, as integer nanoseconds without float rounding."""
    whole, _, fraction = text.partition(".")
    nanoseconds = int((fraction + "000000000")[:9]) if fraction else 0
    return int(whole) * 1_000_000_000 + nanoseconds * (-1 if text.startswith("-") else 1)


def write_relations(path: str | Path, relations: Relations) -> Path:
    """``relations`` as a ``.relations`` file (stamps in seconds to the nanosecond)."""
    path = Path(path)
    with open(path, "w") as f:
        for (t1, t2), (x, y, yaw) in zip(relations.stamps_ns, relations.poses):
            f.write(f"{_seconds(t1)} {_seconds(t2)} {x:.9f} {y:.9f} 0 0 0 {yaw:.9f}\n")
    return path


def _seconds(stamp_ns: int) -> str:
    whole, fraction = divmod(int(stamp_ns), 1_000_000_000)
    return f"{whole}.{fraction:09d}"


def sample_relations(stamps_ns: np.ndarray, poses: np.ndarray, min_travel_m: float = 1.0, max_travel_m: float = 10.0,
                     loop_radius_m: float = 1.0, every: int = 1) -> Relations:
    """Relations taken from a reference trajectory: every pair of poses (of every ``every``-th)
    between ``min_travel_m`` and ``max_travel_m`` of travel apart, and every pair farther apart by
    travel that lies within ``loop_radius_m`` of each other (the pairs that close loops)."""
    chosen = np.arange(0, len(poses), max(every, 1))
    travel = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))))[chosen]
    i, j = np.triu_indices(len(chosen), k=1)
    apart = travel[j] - travel[i]
    near = np.linalg.norm(poses[chosen[i], :2] - poses[chosen[j], :2], axis=1) <= loop_radius_m
    keep = ((apart >= min_travel_m) & (apart <= max_travel_m)) | ((apart > max_travel_m) & near)
    first, second = chosen[i[keep]], chosen[j[keep]]
    return Relations(np.column_stack((stamps_ns[first], stamps_ns[second])), planar_between(poses[first], poses[second]))


def relation_errors(stamps_ns: np.ndarray, poses: np.ndarray, relations: Relations, max_difference_s: float = 0.001
                    ) -> dict[str, float | int]:
    """The relation metric of an estimate (stamps in ns, planar poses (N, 3)): the mean and standard
    deviation of the translational (m) and rotational (degrees) errors and of their squares, over
    the relations both of whose stamps the estimate has (within ``max_difference_s``)."""
    order = np.argsort(stamps_ns)
    stamps_ns, poses = stamps_ns[order], poses[order]
    index = np.stack([nearest_stamps(stamps_ns, relations.stamps_ns[:, k]) for k in (0, 1)], axis=1)
    gap = np.abs(stamps_ns[index] - relations.stamps_ns).max(axis=1)
    matched = gap <= max_difference_s * 1e9
    if not matched.any():
        raise BadDataError(f"none of the {len(relations)} relations' stamps is within {max_difference_s} s of a pose of "
                           "the estimate; check both use the same clock (CARMEN logs: source.carmen_stamp)")
    estimated = planar_between(poses[index[matched, 0]], poses[index[matched, 1]])
    error = planar_between(relations.poses[matched], estimated)
    translation = np.linalg.norm(error[:, :2], axis=1)
    rotation = np.degrees(np.abs(error[:, 2]))
    return {"relations": int(matched.sum()), "unmatched": int((~matched).sum()),
            "translation_mean_m": float(translation.mean()), "translation_std_m": float(translation.std()),
            "translation_max_m": float(translation.max()),
            "translation_squared_mean_m2": float((translation**2).mean()),
            "translation_squared_std_m2": float((translation**2).std()),
            "rotation_mean_deg": float(rotation.mean()), "rotation_std_deg": float(rotation.std()),
            "rotation_max_deg": float(rotation.max()),
            "rotation_squared_mean_deg2": float((rotation**2).mean()),
            "rotation_squared_std_deg2": float((rotation**2).std())}


def trajectory_relation_errors(path: str | Path, relations: Relations, file_format: str = "auto",
                               max_difference_s: float = 0.001) -> dict[str, float | int]:
    """The relation metric of a trajectory file (TUM, or an MCAP topic ``log.mcap:/topic``)."""
    trajectory = read_trajectory(Path(path), file_format)
    if not hasattr(trajectory, "timestamps"):
        raise BadDataError(f"{path}: the relation metric pairs poses by time; give a timed (TUM) trajectory")
    if trajectory.num_poses < 2:
        raise BadDataError(f"{path}: {trajectory.num_poses} poses; the relation metric needs at least two")
    T = np.asarray(trajectory.poses_se3)
    planar = np.column_stack((T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])))
    stamps = np.round(np.asarray(trajectory.timestamps) * 1e9).astype(np.int64)
    return relation_errors(stamps, planar, relations, max_difference_s)
