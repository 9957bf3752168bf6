"""A run that survives being killed: the odometry appended to ``odometry.tum`` as each frame
finishes, and a checkpoint of every stage's state at a frame boundary (``checkpoint/state.pkl``,
written atomically, with ``checkpoint/progress.json`` beside it) from which ``slamkit run --resume
FOLDER`` goes on.

The state is pickled: the stages are plain Python and numpy, and the few C++ objects they hold
(KISS-ICP's map and threshold, Open3D clouds, iSAM2) pickle through their owners' ``__getstate__``.
A checkpoint is code to be run: resume only run folders you made.
"""

from __future__ import annotations

import pickle
import shutil
import time
from datetime import datetime
from importlib.metadata import version
from pathlib import Path
from typing import IO, Any

from pipeline.errors import BadConfigError
from pipeline.geometry import quat_wxyz_from_matrix
from pipeline.outputs import TUM_HEADER, atomic_pickle, tum_line, write_json
from pipeline.types import OdometryStep

CHECKPOINT_DIR = "checkpoint"
_STATE, _PROGRESS = "state.pkl", "progress.json"
_FORMAT = 4  # 2: the LiDAR odometry holds its fusion state; 3: the kept scans are chunks on disk; 4: its first pose
_COST_SHARE = 20  # checkpoints at least this many times their own duration apart: at most 5% of a run


class CheckpointSchedule:
    """When the next checkpoint is due: every ``every_s`` seconds (stretched so that writing them
    costs at most 1/20 of the run) and every ``every_frames`` frames; None turns either off."""

    def __init__(self, every_s: float | None, every_frames: int | None) -> None:
        self.every_s, self.every_frames = every_s, every_frames
        self._last_time = time.monotonic()
        self._last_frames = 0
        self._cost_s = 0.0
        self.written = 0

    def due(self, frames_done: int) -> bool:
        if self.every_frames is not None and frames_done - self._last_frames >= self.every_frames:
            return True
        return self.every_s is not None and time.monotonic() - self._last_time >= max(self.every_s,
                                                                                        _COST_SHARE * self._cost_s)

    def done(self, frames_done: int, cost_s: float) -> None:
        self._last_time, self._last_frames, self._cost_s = time.monotonic(), frames_done, cost_s
        self.written += 1


def save_checkpoint(folder: Path, state: Any, progress: dict) -> float:
    """Pickle ``state`` into the folder's checkpoint (replacing the last one whole), then its
    progress; returns the seconds it took."""
    started = time.perf_counter()
    directory = folder / CHECKPOINT_DIR
    directory.mkdir(exist_ok=True)
    size = atomic_pickle(directory / _STATE, {"format": _FORMAT, "slamkit": version("slamkit"), "state": state})
    seconds = time.perf_counter() - started
    write_json(directory / _PROGRESS, {**progress, "checkpoint_bytes": size, "checkpoint_seconds": seconds,
                                       "written": datetime.now().isoformat(timespec="seconds")})
    return seconds


def load_checkpoint(folder: Path) -> Any:
    """The state of a folder's last checkpoint; a missing, damaged or foreign one is a clear error."""
    path = folder / CHECKPOINT_DIR / _STATE
    if not folder.is_dir():
        raise BadConfigError(f"--resume {folder}: no such run folder")
    if not path.exists():
        complete = (folder / "metrics.json").exists()
        raise BadConfigError(f"--resume {folder}: no checkpoint ({path} is absent); "
                             + ("the run there is complete" if complete else
                                "the run was stopped before its first checkpoint: run the log again"))
    try:
        with path.open("rb") as file:  # read as it is unpickled: the file can be gigabytes
            saved = pickle.load(file)
    except Exception as exc:  # a damaged file, or classes this version of slamkit no longer has
        raise BadConfigError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: {exc}); "
                             "it is damaged or was written by another slamkit: run the log again") from exc
    if not isinstance(saved, dict) or saved.get("format") != _FORMAT:
        raise BadConfigError(f"{path}: not a slamkit checkpoint of format {_FORMAT}: run the log again")
    if saved.get("slamkit") != version("slamkit"):
        raise BadConfigError(f"{path}: written by slamkit {saved.get('slamkit')}, this is {version('slamkit')}: "
                             "run the log again")
    return saved["state"]


def remove_checkpoint(folder: Path) -> None:
    """A complete run needs no checkpoint (it can hold every scan: worth its disk space back)."""
    shutil.rmtree(folder / CHECKPOINT_DIR, ignore_errors=True)


class TumAppender:
    """The odometry as TUM lines appended (line-buffered) as frames finish: after a kill the file
    holds every finished frame. The run's end replaces it whole."""

    def __init__(self, path: Path, steps: list[OdometryStep]) -> None:
        self._file: IO[str] = path.open("w", buffering=1)
        self._file.write(TUM_HEADER)
        for step in steps:
            self.append(step)

    def append(self, step: OdometryStep) -> None:
        T = step.T_odom_base
        self._file.write(tum_line(step.stamp_ns, T, quat_wxyz_from_matrix(T[None, :3, :3])[0]))

    def close(self) -> None:
        self._file.close()

