"""The run's short report: its figures as a table, then its plots (Markdown, ``report.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.outputs import write_text

# (metric key, label, format) in the order the report shows them; missing keys are left out.
_ROWS = [
    ("frames", "frames", "{:d}"),
    ("distance_m", "distance travelled (odometry) [m]", "{:.1f}"),
    ("runtime_s", "runtime [s]", "{:.2f}"),
    ("frames_per_second", "frames per second", "{:.1f}"),
    ("final_error_m", "odometry: final error against ground truth [m]", "{:.3f}"),
    ("drift_percent", "odometry: final error / distance [%]", "{:.2f}"),
    ("kitti_drift_percent", "odometry: KITTI drift (100-800 m segments) [%]", "{:.2f}"),
    ("robustness.lost_frames", "odometry: frames judged lost (not recovered)", "{:d}"),
    ("robustness.recovered_frames", "odometry: lost frames recovered by global registration", "{:d}"),
    ("robustness.searched_frames", "odometry: predictions replaced by the heading search", "{:d}"),
    ("continuous_time_frames", "odometry: sweeps deskewed by their fitted begin and end poses", "{:d}"),
    ("robustness.degenerate_frames", "odometry: frames with an unconstrained direction", "{:d}"),
    ("estimator.landmarks", "map: landmarks", "{:d}"),
    ("estimator.confirmed_landmarks", "map: confirmed landmarks", "{:d}"),
    ("estimator.loop_closures", "graph: loop closures", "{:d}"),
    ("estimator.association_precision", "association precision (against the log's ids)", "{:.3f}"),
    ("estimator.association_recall", "association recall (against the log's ids)", "{:.3f}"),
    ("estimator.position_rmse_m", "estimator: position RMSE against ground truth [m]", "{:.3f}"),
    ("estimator.odometry_position_rmse_m", "odometry only: position RMSE against ground truth [m]", "{:.3f}"),
    ("estimator.error_ratio_to_odometry", "estimator error / odometry-only error", "{:.3f}"),
    ("estimator.mapped_true_landmarks", "map: true landmarks mapped (simulated log)", "{:d}"),
    ("estimator.duplicates", "map: duplicate landmarks", "{:d}"),
    ("estimator.landmark_rms_m", "map: landmark RMS error [m]", "{:.3f}"),
    ("estimator.nees_mean", "estimator: NEES mean (dof 3)", "{:.2f}"),
    ("estimator.nees_in_95_band", "estimator: frames with NEES in the 95% band", "{:.1%}"),
    ("estimator.nis_mean", "estimator: NIS mean", "{:.2f}"),
    ("estimator.nis_dof", "estimator: NIS degrees of freedom", "{:d}"),
    ("estimator.odometry_bias_rad_per_m", "estimator: odometry heading bias [rad/m]", "{:.5f}"),
    ("estimator.odometry_turn_scale", "estimator: odometry turn scale error", "{:.4f}"),
    ("evaluation.ape_rmse_m", "estimate: ATE RMSE (SE(3)-aligned, evo) [m]", "{:.3f}"),
    ("map_points_kept", "points kept for the maps", "{:d}"),
]


def _lookup(metrics: dict[str, Any], dotted: str) -> Any:
    value: Any = metrics
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def metric_rows(metrics: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, formatted value) for every figure the run has."""
    rows = []
    for key, label, fmt in _ROWS:
        value = _lookup(metrics, key)
        if value is not None:
            rows.append((label, fmt.format(int(value) if fmt == "{:d}" else value)))
    return rows


def write_report(folder: Path, metrics: dict[str, Any]) -> Path:
    """``report.md``: the log, the figures, the plots found in the folder."""
    lines = [f"# slamkit run: {Path(str(metrics.get('log', ''))).name}", "",
             f"Log `{metrics.get('log')}`, primary topic `{metrics.get('primary_topic')}`, backend `{metrics.get('backend')}`.", ""]
    if metrics.get("interrupted"):
        lines += [f"**Incomplete:** {metrics['interrupted']}; the outputs hold the {metrics.get('frames', 0)} frames processed.", ""]
    lines += ["| figure | value |", "|---|---:|"] + [f"| {label} | {value} |" for label, value in metric_rows(metrics)] + [""]
    for image, caption in (("trajectory.png", "Trajectory and map"), ("errors.png", "Position error over time")):
        if (folder / image).is_file():
            lines += [f"## {caption}", "", f"![{caption}]({image})", ""]
    return write_text(folder / "report.md", "\n".join(lines))
