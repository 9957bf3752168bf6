"""The run's figures drawn by one child process beside the run: matplotlib is imported there while
the frames go through, and each figure is drawn there while this process writes the maps.

Importing matplotlib and drawing took 1.0 s of the 1.7 s of outputs on a 100-sweep drive, and the
second core is idle for much of KISS-ICP's registration. A figure the child cannot draw (it could not
start, or it died) is drawn here instead; an error in drawing is raised here as it would have been.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
_pool: ProcessPoolExecutor | None = None  # one per process: a batch's or a test session's runs share it


def start() -> None:
    """Start the drawing process (once per process), and matplotlib's import in it, without waiting."""
    global _pool
    if _pool is not None:
        return
    try:
        # spawn, not fork: a fork copies the locks that this process's threads (the log reader's,
        # KISS-ICP's) hold at that instant into a child that has none of the threads to release them.
        _pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_prepare)
        _pool.submit(int)  # starts the child now, so its imports overlap the run's frames
    except OSError as exc:  # no processes to spare (a sandbox, a limit): the figures are drawn here
        log.debug("figures drawn in this process: %s", exc)
        _pool = None


def _prepare() -> None:
    """In the child: interrupts are the parent's to handle (it ends the run at a frame and writes its
    folder, figures included); matplotlib imported before the first figure is asked for."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import pipeline.plots  # noqa: F401


def _draw(name: str, args: tuple, kwargs: dict[str, Any]) -> Path:
    """``pipeline.plots.<name>(*args, **kwargs)``: by name, so the parent never imports matplotlib."""
    from pipeline import plots

    return getattr(plots, name)(*args, **kwargs)


class Drawing:
    """One figure being drawn: by the child when it is running, else here when its path is asked for."""

    def __init__(self, name: str, *args: Any, **kwargs: Any) -> None:
        self._call = (name, args, kwargs)
        self._future: Future | None = None
        if _pool is not None:
            try:
                self._future = _pool.submit(_draw, name, args, kwargs)
            except (BrokenProcessPool, RuntimeError):  # the child died earlier, or the pool was shut down
                _forget_pool()

    def path(self) -> Path:
        """The figure's path, once it is written."""
        if self._future is not None:
            try:
                return self._future.result()
            except BrokenProcessPool:  # killed or out of memory while drawing: drawn here instead
                log.warning("the drawing process died; drawing %s in the run's process", self._call[1][0])
                _forget_pool()
        return _draw(*self._call)


def _forget_pool() -> None:
    """Drop a broken pool: the next run starts a new child."""
    global _pool
    if _pool is not None:
        _pool.shutdown(wait=False, cancel_futures=True)
    _pool = None
