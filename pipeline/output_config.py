"""Which files a run writes (``--set output.KEY=VALUE``)."""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

OutputFormat = Literal["tum", "kitti", "csv", "ply", "pcd", "occupancy", "g2o", "mcap", "landmarks", "plots"]
FORMATS: tuple[str, ...] = get_args(OutputFormat)


class OutputConfig(BaseModel):
    """The run folder's optional files; ``record.npz`` and ``metrics.json`` are always written."""

    model_config = ConfigDict(extra="forbid")

    formats: list[OutputFormat] = Field(
        default_factory=lambda: list(get_args(OutputFormat)),
        description="Outputs a run writes (e.g. [tum, kitti] for poses only; `slamkit export` writes the others "
                    "later from record.npz). The TUM trajectories are always written: the run's evaluation reads them")
    checkpoint_every_s: float | None = Field(
        30.0, gt=0, allow_inf_nan=False,
        description="Seconds between checkpoints of the run's state (checkpoint/ in the run folder, for "
                    "`slamkit run --resume FOLDER` after a kill); at least 20 times a checkpoint's own time "
                    "apart, so they cost at most 5%; null: none by time")
    checkpoint_every_frames: int | None = Field(
        None, gt=0, description="Frames between checkpoints as well (null: by time only)")
