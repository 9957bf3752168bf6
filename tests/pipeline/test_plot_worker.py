"""The drawing process: figures drawn by the child, and by the run's process when the child is gone."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from pipeline import plot_worker

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture()
def pool():
    """A drawing process started for the test and dropped after it."""
    plot_worker.start()
    if plot_worker._pool is None:
        pytest.skip("no child process can be started here")
    yield plot_worker._pool
    plot_worker._forget_pool()


def _errors(path: Path) -> plot_worker.Drawing:
    return plot_worker.Drawing("plot_errors", path, np.arange(5.0), {"estimate": np.linspace(0, 1, 5)})


def test_a_figure_is_drawn_by_the_child(pool, tmp_path: Path) -> None:
    drawing = _errors(tmp_path / "errors.png")
    assert drawing._future is not None  # handed to the child, not drawn here
    assert drawing.path() == tmp_path / "errors.png"
    assert (tmp_path / "errors.png").read_bytes()[:8] == PNG


def test_a_killed_child_leaves_the_figure_to_the_run(pool, tmp_path: Path) -> None:
    pool.submit(int).result()  # the child is up
    for process in list(pool._processes.values()):
        os.kill(process.pid, signal.SIGKILL)
        process.join(10)
    assert _errors(tmp_path / "errors.png").path().read_bytes()[:8] == PNG
    assert plot_worker._pool is None  # the broken pool is dropped: the next run starts a new child


def test_an_error_in_drawing_reaches_the_run(pool, tmp_path: Path) -> None:
    drawing = plot_worker.Drawing("plot_errors", tmp_path / "errors.png", np.arange(5.0), {"estimate": np.arange(4.0)})
    with pytest.raises(ValueError):
        drawing.path()
