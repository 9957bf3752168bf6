"""Each benchmark's output kept where the docs link it: ``docs/results/<name>.md``.

``recorded(name)`` passes the script's printed lines through to the terminal and, when the script
ends, writes them with the command that printed them, the date and the machine, so the figures
the docs show are the scripts' own, never typed by hand.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import sys
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


class _Tee(io.TextIOBase):
    """Writes to the terminal and keeps a copy."""

    def __init__(self, stream: io.TextIOBase) -> None:
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


@contextlib.contextmanager
def recorded(name: str) -> Iterator[None]:
    """Run the block with its output kept; write ``docs/results/<name>.md`` (with the script's options
    in the name: ``robustness-accuracy.md``) when it ends normally."""
    tee = _Tee(sys.stdout)  # type: ignore[arg-type]
    with contextlib.redirect_stdout(tee):
        yield
    command = " ".join([".venv/bin/python", os.path.relpath(sys.argv[0], RESULTS.parents[1]), *sys.argv[1:]])
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    options = "".join(ch if ch.isalnum() else "-" for ch in "-".join(sys.argv[1:])).strip("-")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}{'-' + options if options else ''}.md").write_text(f"# {name}\n\nWritten by `{command}` on {when} "
        f"({machine}).\n\n"
                                         f"```\n{tee.copy.getvalue().rstrip()}\n```\n")
