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
