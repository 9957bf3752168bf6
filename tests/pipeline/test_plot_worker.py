"""The drawing process: figures drawn by the child, and by the run's process when the child is gone."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pipeline import plot_worker

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture()
def pool() -> Iterator[plot_worker._Child]:
    """A drawing process started for the test and dropped after it."""
    plot_worker.start()
    if plot_worker._child is None:
        pytest.skip("no child process can be started here")
    yield plot_worker._child
    plot_worker._forget_child()


def _errors(path: Path) -> plot_worker.Drawing:
    return plot_worker.Drawing("plot_errors", path, np.arange(5.0), {"estimate": np.linspace(0, 1, 5)})


def test_a_figure_is_drawn_by_the_child(pool: plot_worker._Child, tmp_path: Path) -> None:
    drawing = _errors(tmp_path / "errors.png")
    assert drawing._child is not None  # handed to the child, not drawn here
    assert drawing.path() == tmp_path / "errors.png"
    assert (tmp_path / "errors.png").read_bytes()[:8] == PNG


def test_a_killed_child_leaves_the_figure_to_the_run(pool: plot_worker._Child, tmp_path: Path) -> None:
    os.kill(pool.process.pid, signal.SIGKILL)
    pool.process.wait(10)
    assert _errors(tmp_path / "errors.png").path().read_bytes()[:8] == PNG
    assert plot_worker._child is None  # the dead child is dropped: the next run starts a new one


def test_an_error_in_drawing_reaches_the_run(pool: plot_worker._Child, tmp_path: Path) -> None:
    drawing = plot_worker.Drawing("plot_errors", tmp_path / "errors.png", np.arange(5.0), {"estimate": np.arange(4.0)})
    with pytest.raises(ValueError):
        drawing.path()


def test_a_figure_asked_for_while_the_child_draws_another_waits_its_turn(pool: plot_worker._Child, tmp_path: Path) -> None:
    first, second = _errors(tmp_path / "a.png"), _errors(tmp_path / "b.png")
    assert second.path() == tmp_path / "b.png" and first.path() == tmp_path / "a.png"  # answers read in any order
