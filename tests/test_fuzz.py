"""A subset of the fuzzing script: mutated logs, graphs and configs through the command line end
with documented exit codes only (no internal error, no hang)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT


def test_three_hundred_fuzzed_inputs_end_with_documented_exits(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "benchmarks/fuzz.py", "--cases", "300", "--seed", "1", "--work",
                             str(tmp_path), "--no-record"], cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "300 cases" in result.stdout and "0 undocumented exits" in result.stdout
