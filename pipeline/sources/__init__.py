"""Log sources: read a recording and yield SensorFrames in time order.

``open_source`` picks the reader by the file: CARMEN text logs by their suffix, MCAP otherwise.
Every source has ``primary_topic``, ``kind``, ``frame_count`` (None when unknown) and iterates
SensorFrames.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.sources.carmen import CarmenSource, is_carmen
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_source import McapSource


def open_source(path: str | Path, config: SourceConfig) -> McapSource | CarmenSource:
    """The source for a log file: CARMEN (``.clf``, ``.log``, optionally compressed) or MCAP."""
    path = Path(path)
    if is_carmen(path):
        return CarmenSource(path)
    return McapSource(path, config)
