"""One comparison of a batch's runs: ``batch.csv`` and ``batch.md`` (a row per run) and plots (ATE
per run, and each swept number against the error), rebuilt from the run folders alone."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from pipeline.outputs import write_text
from pipeline.report import lookup

# (column, where in metrics.json, format in batch.md)
_FIGURES = [
    ("frames", "frames", "{:d}"),
    ("frames_per_second", "frames_per_second", "{:.1f}"),
    ("ate_m", "accuracy.ape.rmse_m", "{:.3f}"),
    ("drift_percent", "accuracy.odometry.drift_percent", "{:.2f}"),
    ("association_precision", "accuracy.association.precision", "{:.3f}"),
    ("association_recall", "accuracy.association.recall", "{:.3f}"),
    ("landmarks", "estimator.landmarks", "{:d}"),
    ("nees_in_band", "accuracy.consistency.nees_in_95_band", "{:.1%}"),
]
COLUMNS = ["run", "log", "backend", "changed", "status", *[c for c, _, _ in _FIGURES]]


def rows(index: list[dict[str, Any]], batch: Path) -> list[dict[str, Any]]:
    """A row per run of the batch index (``runs.json``), its figures from the run's own folder."""
    table = []
    for run in index:
        folder = batch / run["name"]
        outcome = _read(folder / "batch_outcome.json") or {"status": "not run"}
        metrics = _read(folder / "metrics.json") or {}
        changed = "; ".join(f"{k}={v}" for k, v in run["changed"].items() if k != "backend")
        row: dict[str, Any] = {"run": run["name"], "log": Path(run["log"]).name, "backend": run["backend"],
                               "changed": changed, "status": outcome["status"]}
        row.update({column: lookup(metrics, key) for column, key, _ in _FIGURES})
        if outcome.get("truth_ate_m") is not None:  # the plan's reference, for a log without truth of its own
            row["ate_m"] = outcome["truth_ate_m"]
        table.append(row)
    return table


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_tables(batch: Path, table: list[dict[str, Any]]) -> list[Path]:
    """``batch.csv`` (every figure as measured) and ``batch.md`` (formatted)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in table)
    formats = {column: fmt for column, _, fmt in _FIGURES}

    def cell(column: str, value: Any) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return ""
        if column in formats:
            return formats[column].format(int(value) if formats[column] == "{:d}" else value)
        return str(value).replace("|", "\\|")

    failed = sum(1 for row in table if row["status"] != "ok")
    lines = [f"# Batch {batch.name}: {len(table)} runs, {failed} not ok", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(c, row.get(c)) for c in COLUMNS) + " |" for row in table]
    return [write_text(batch / "batch.csv", buffer.getvalue()), write_text(batch / "batch.md", "\n".join(lines) + "\n")]


def write_plots(batch: Path, table: list[dict[str, Any]], index: list[dict[str, Any]]) -> list[Path]:
    """``ate.png`` (ATE per run, grouped by log) and ``ate_vs_<key>.png`` for each numeric swept key."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scored = [row for row in table if row["ate_m"] is not None]
    if not scored:
        return []
    written = []
    fig, ax = plt.subplots(figsize=(max(6.0, 0.5 * len(scored)), 4))
    ax.bar(range(len(scored)), [row["ate_m"] for row in scored])
    ax.set_xticks(range(len(scored)), [f"{row['log']}\n{row['backend']} {row['changed']}" for row in scored],
                  rotation=90, fontsize=7)
    ax.set_ylabel("ATE RMSE, SE(3)-aligned [m]")
    ax.set_title(f"batch {batch.name}: ATE per run")
    fig.tight_layout()
    fig.savefig(batch / "ate.png", dpi=100)
    plt.close(fig)
    written.append(batch / "ate.png")
    changed = {run["name"]: run["changed"] for run in index}
    keys = {k for run in index for k, v in run["changed"].items() if isinstance(v, int | float) and not isinstance(v, bool)}
    for key in sorted(keys):
        fig, ax = plt.subplots(figsize=(6, 4))
        series: dict[str, list[tuple[float, float]]] = {}
        for row in scored:
            others = {k: v for k, v in changed[row["run"]].items() if k != key}
            label = f"{row['log']} " + " ".join(f"{k}={v}" for k, v in others.items())
            series.setdefault(label, []).append((float(changed[row["run"]][key]), row["ate_m"]))
        for label, points in sorted(series.items()):
            points.sort()
            ax.plot(*zip(*points), marker="o", label=label)
        ax.set_xlabel(key)
        ax.set_ylabel("ATE RMSE [m]")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = batch / f"ate_vs_{key.replace('.', '_')}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
