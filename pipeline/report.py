"""The run's short report: its figures as a table, then its plots (Markdown, ``report.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.outputs import write_text

# The one schema of a run's figures: (key in metrics.json, label, format), in the order report.md and
# the CLI's table show them; missing keys are left out. Accuracy figures are evaluation's: "from the
# start" means both trajectories expressed from their first matched pose (odometry starts where the
# robot stood), "in the start frame" the estimate against truth in the frame of the first true pose.
FIGURES = [
    ("frames", "frames", "{:d}"),
    ("odometry.distance_m", "distance travelled (odometry) [m]", "{:.1f}"),
    ("runtime_s", "runtime [s]", "{:.2f}"),
    ("frames_per_second", "frames per second", "{:.1f}"),
    ("estimator_finish_s", "estimator's final solve, after the frames [s]", "{:.2f}"),
    ("accuracy.odometry.final_error_m", "odometry: final position error, from the start [m]", "{:.3f}"),
    ("accuracy.odometry.drift_percent", "odometry: final position error / distance [%]", "{:.2f}"),
    ("accuracy.odometry.kitti_drift_percent", "odometry: KITTI drift (100-800 m segments) [%]", "{:.2f}"),
    ("odometry.robustness.lost_frames", "odometry: frames judged lost (not recovered)", "{:d}"),
    ("odometry.robustness.recovered_frames", "odometry: lost frames recovered by global registration", "{:d}"),
    ("odometry.robustness.searched_frames", "odometry: predictions replaced by the heading search", "{:d}"),
    ("odometry.continuous_time_frames", "odometry: sweeps deskewed by their fitted begin and end poses", "{:d}"),
    ("odometry.robustness.degenerate_frames", "odometry: frames with an unconstrained direction", "{:d}"),
    ("estimator.landmarks", "map: landmarks", "{:d}"),
    ("estimator.confirmed_landmarks", "map: confirmed landmarks", "{:d}"),
    ("estimator.loop_closures", "graph: loop closures", "{:d}"),
    ("estimator.final_cost", "graph: final cost (GTSAM's 0.5 sum of squared whitened residuals)", "{:.2f}"),
    ("accuracy.association.precision", "association precision (against the log's ids)", "{:.3f}"),
    ("accuracy.association.recall", "association recall (against the log's ids)", "{:.3f}"),
    ("accuracy.estimate.rmse_m", "estimate: position RMSE in the start frame [m]", "{:.3f}"),
    ("accuracy.estimate.odometry_rmse_m", "odometry only: position RMSE in the start frame [m]", "{:.3f}"),
    ("accuracy.estimate.ratio_to_odometry", "estimate RMSE / odometry-only RMSE", "{:.3f}"),
    ("accuracy.map.mapped_true_landmarks", "map: true landmarks mapped (simulated log)", "{:d}"),
    ("accuracy.map.duplicates", "map: duplicate landmarks", "{:d}"),
    ("accuracy.map.landmark_rms_m", "map: landmark RMS error [m]", "{:.3f}"),
    ("accuracy.consistency.nees_mean", "estimator: NEES mean (dof 3)", "{:.2f}"),
    ("accuracy.consistency.nees_in_95_band", "estimator: poses with NEES in the 95% band", "{:.1%}"),
    ("accuracy.consistency.nis_mean", "estimator: NIS mean", "{:.2f}"),
    ("accuracy.consistency.nis_dof", "estimator: NIS degrees of freedom", "{:d}"),
    ("estimator.odometry_bias_rad_per_m", "estimator: odometry heading bias [rad/m]", "{:.5f}"),
    ("estimator.odometry_turn_scale", "estimator: odometry turn scale error", "{:.4f}"),
    ("accuracy.ape.rmse_m", "estimate: ATE RMSE, SE(3)-aligned (evo) [m]", "{:.3f}"),
    ("map_points_kept", "points kept for the maps", "{:d}"),
]


def lookup(metrics: dict[str, Any], dotted: str) -> Any:
    """The value at a dotted key of nested metrics (``accuracy.ape.rmse_m``), or None."""
    value: Any = metrics
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def metric_rows(metrics: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, formatted value) for every figure the run has."""
    rows = []
    for key, label, fmt in FIGURES:
        value = lookup(metrics, key)
        if value is not None:
            rows.append((label, fmt.format(int(value) if fmt == "{:d}" else value)))
    return rows


def write_report(folder: Path, metrics: dict[str, Any]) -> Path:
    """``report.md``: the log, the figures, the plots found in the folder."""
    lines = [f"# slamkit run: {Path(str(metrics.get('log', ''))).name}", "",
             f"Log `{metrics.get('log')}`, primary topic `{metrics.get('primary_topic')}`, "
             f"backend `{metrics.get('backend')}`.", ""]
    if metrics.get("interrupted"):
        lines += [f"**Incomplete:** {metrics['interrupted']}; the outputs hold the {metrics.get('frames', 0)} frames "
                  "processed.", ""]
    lines += ["| figure | value |", "|---|---:|"] + [f"| {label} | {value} |" for label, value in metric_rows(metrics)] + [""]
    for image, caption in (("trajectory.png", "Trajectory and map"), ("errors.png", "Position error over time")):
        if (folder / image).is_file():
            lines += [f"## {caption}", "", f"![{caption}]({image})", ""]
    return write_text(folder / "report.md", "\n".join(lines))
