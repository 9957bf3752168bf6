"""The run's figures drawn by one child process beside the run: matplotlib is imported there while
the frames go through, and each figure is drawn there while this process writes the maps.

Importing matplotlib and drawing took 1.0 s of the 1.7 s of outputs on a 100-sweep drive, and the
second core is idle for much of KISS-ICP's registration. A figure the child cannot draw (it could not
start, or it died) is drawn here instead; an error in drawing is raised here as it would have been.

The child is ``python -m pipeline.plot_worker`` fed pickled calls on its stdin, not a multiprocessing
pool: a pool's spawned child runs the parent's main script again, which a user's unguarded script
calling ``pipeline.runner.run`` would do in full (and a forked one inherits the locks of the log
reader's and KISS-ICP's threads).
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO, Any

log = logging.getLogger(__name__)
_ROOT = Path(__file__).resolve().parents[1]  # where the child finds the pipeline package


class _Child:
    """The drawing process and the answers it has sent, by the number of the call they answer."""

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (str(_ROOT), os.environ.get("PYTHONPATH")))))
        self.process = subprocess.Popen([sys.executable, "-m", "pipeline.plot_worker"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, env=env)
        self.sent = 0
        self.answered: dict[int, tuple[str, Any]] = {}

    def submit(self, call: tuple[str, tuple, dict[str, Any]]) -> int:
        """Send one call; its number. OSError when the child is gone."""
        assert self.process.stdin is not None
        pickle.dump(call, self.process.stdin)
        self.process.stdin.flush()
        self.sent += 1
        return self.sent - 1

    def answer(self, number: int) -> tuple[str, Any]:
        """The child's answer to call ``number`` (the answers come in order). EOFError when it died."""
        assert self.process.stdout is not None
        while number not in self.answered:
            self.answered[len(self.answered)] = pickle.load(self.process.stdout)
        return self.answered[number]


_child: _Child | None = None  # one per process: a batch's or a test session's runs share it


def start() -> None:
    """Start the drawing process (once per process), and matplotlib's import in it, without waiting."""
    global _child
    if _child is not None and _child.process.poll() is None:
        return
    try:
        _child = _Child()
    except OSError as exc:  # no processes to spare (a sandbox, a limit): the figures are drawn here
        log.debug("figures drawn in this process: %s", exc)
        _child = None


def _draw(name: str, args: tuple, kwargs: dict[str, Any]) -> Path:
    """``pipeline.plots.<name>(*args, **kwargs)``: by name, so the parent never imports matplotlib."""
    from pipeline import plots

    return getattr(plots, name)(*args, **kwargs)


class Drawing:
    """One figure being drawn: by the child when it is running, else here when its path is asked for."""

    def __init__(self, name: str, *args: Any, **kwargs: Any) -> None:
        self._call = (name, args, kwargs)
        self._child, self._number = _child, -1
        if self._child is not None:
            try:
                self._number = self._child.submit(self._call)
            except OSError:  # the child died earlier
                _forget_child()
                self._child = None

    def path(self) -> Path:
        """The figure's path, once it is written."""
        if self._child is not None:
            try:
                status, value = self._child.answer(self._number)
            except (EOFError, OSError, pickle.UnpicklingError):  # killed or out of memory while drawing
                log.warning("the drawing process died; drawing %s in the run's process", self._call[1][0])
                _forget_child()
            else:
                if status == "error":
                    raise value
                return value
        return _draw(*self._call)


def _forget_child() -> None:
    """Drop a dead child: the next run starts a new one."""
    global _child
    if _child is not None:
        _child.process.kill()
        _child.process.wait()
    _child = None


def _serve(calls: IO[bytes], answers: IO[bytes]) -> None:
    """In the child: draw each call as it comes, answer with its path or its error, until stdin closes."""
    while True:
        try:
            name, args, kwargs = pickle.load(calls)
        except EOFError:
            return
        try:
            answer: tuple[str, Any] = ("ok", _draw(name, args, kwargs))
        except Exception as exc:  # noqa: BLE001 - the parent raises it where the figure is asked for
            answer = ("error", exc)
        pickle.dump(answer, answers)
        answers.flush()


if __name__ == "__main__":
    # Interrupts are the parent's to handle: it ends the run at a frame and writes its folder, figures included.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything printed while drawing goes to stderr, not into the answers
    import pipeline.plots  # noqa: F401 - matplotlib imported before the first figure is asked for

    _serve(sys.stdin.buffer, answers)
