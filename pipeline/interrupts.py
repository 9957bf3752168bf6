"""Ctrl-C and SIGTERM during a run: the first stops the run at the end of the frame in progress (so
the stages' state, and the checkpoint made of it, is whole); a second one stops the frame at once;
while the run folder is written, any is noted and the writing finishes, so no file is left half
written by an impatient user or by ``timeout``, ``docker stop`` or Slurm.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

log = logging.getLogger(__name__)
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class InterruptGuard:
    """Catches SIGINT and SIGTERM while installed (in the main thread only: Python delivers signals
    there, and a run in a worker thread keeps its caller's handling)."""

    def __init__(self) -> None:
        self.requested = False  # a stop was asked for: end at the next frame boundary
        self.writing = False  # the run folder is being written: note signals, finish the writing
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.writing:
            log.warning("%s while the run folder is written: finishing it first", name)
            self.requested = True
            return
        if self.requested:
            raise KeyboardInterrupt  # the second one: stop the frame in progress now
        self.requested = True
        log.warning("%s: stopping after this frame and writing the run folder (again to stop at once)", name)

    @contextmanager
    def installed(self) -> Iterator[InterruptGuard]:
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        self._previous = {s: signal.signal(s, self._handle) for s in _SIGNALS}
        try:
            yield self
        finally:
            for s, handler in self._previous.items():
                signal.signal(s, handler)

    @contextmanager
    def holding(self) -> Iterator[None]:
        """Signals during the block are noted, not raised: the block finishes."""
        was, self.writing = self.writing, True
        try:
            yield
        finally:
            self.writing = was
