"""2D scan features on a synthetic room: lines with honest covariance, corners, a pole as a local
minimum; the Intel lab log; corners of the simulated corridor scored against its truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from features.scan2d import (CornerConfig, CornerExtractor, LineConfig, LineExtractor, MinimaConfig, MinimaExtractor,
                             fit_line)
from pipeline.types import LaserScan, SensorFrame, SensorKind

ROOM = (-4.0, 6.0, -3.0, 5.0)  # x_min, x_max, y_min, y_max: the robot is off-centre, not on a symmetry axis
POLE, POLE_RADIUS = np.array([2.0, 1.0]), 0.15


def ray_cast(angles: np.ndarray) -> np.ndarray:
    """Ranges from the origin to the room's walls or the pole."""
    d = np.column_stack((np.cos(angles), np.sin(angles)))
    x0, x1, y0, y1 = ROOM
    with np.errstate(divide="ignore"):
        t = np.stack([np.where(d[:, 0] > 0, x1 / d[:, 0], x0 / d[:, 0]), np.where(d[:, 1] > 0, y1 / d[:, 1], y0 / d[:, 1])])
    ranges = np.min(np.where(t > 0, t, np.inf), axis=0)
    b = d @ POLE
    disc = b ** 2 - (POLE @ POLE - POLE_RADIUS ** 2)
    hit = (disc > 0) & (b > 0)
    ranges[hit] = np.minimum(ranges[hit], b[hit] - np.sqrt(disc[hit]))
    return ranges


def room_frame(noise: float, seed: int) -> SensorFrame:
    angles = np.radians(np.arange(-180.0, 180.0, 0.25))
    ranges = ray_cast(angles) + np.random.default_rng(seed).normal(0, noise, len(angles))
    scan = LaserScan(0, "laser", float(angles[0]), float(np.radians(0.25)), 0.1, 30.0, ranges)
    return SensorFrame(0, 0, "/scan", SensorKind.SCAN, scan)


def test_line_fit_covariance_is_its_spread() -> None:
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(400):
        x = np.linspace(-1, 2, 40)
        points = np.column_stack((x, 3.0 + rng.normal(0, 0.01, 40)))  # y = 3: alpha = pi/2, rho = 3
        alpha, rho, cov = fit_line(points)
        errors.append(np.linalg.solve(np.linalg.cholesky(cov), [alpha - np.pi / 2, rho - 3.0]))
    assert 0.8 < np.var(errors) < 1.25


def test_room_walls_corners_and_pole() -> None:
    frame = room_frame(0.01, 1)
    segments = LineExtractor(LineConfig()).segments(frame)
    walls = [s for s in segments if np.linalg.norm(s.end - s.start) > 3]
    rhos = sorted({round(s.rho, 1) for s in walls})
    assert rhos == [3.0, 4.0, 5.0, 6.0] and len(walls) <= 5  # the four walls (the one behind is cut by the scan's seam)
    corners = CornerExtractor(CornerConfig()).extract(frame)
    truth = np.array([[ROOM[0], ROOM[2]], [ROOM[0], ROOM[3]], [ROOM[1], ROOM[2]], [ROOM[1], ROOM[3]]])
    assert len(corners) == 4
    for c in corners:
        error = np.linalg.norm(truth - c.z, axis=1).min()
        assert error < 0.05 and error < 5 * np.sqrt(np.trace(c.R))
    [pole] = [o for o in MinimaExtractor(MinimaConfig()).extract(frame) if np.linalg.norm(o.z - POLE) < 0.5]
    assert np.linalg.norm(pole.z - POLE) < 0.1 and abs(pole.signature - POLE_RADIUS) < 0.08


def test_intel_lab_every_scan_gets_lines_and_corners() -> None:
    """The figures in the README: 13,631 scans, 4.6 lines, 0.4 corners and 1.8 minima per scan."""
    from pipeline.config import load_config
    from pipeline.feature_survey import survey
    from tests.conftest import shared_file

    result = survey(shared_file("laser-2d/intel.clf.bz2"), load_config())
    lines, corners = result["extractors"]["lines"], result["extractors"]["corners"]
    assert result["frames"] == 13631 and len(lines["per_frame"]) == len(corners["per_frame"]) == 13631
    assert lines["per_frame_mean"] > 3 and corners["total"] > 3000


def test_a_slice_of_a_3d_room_reads_as_a_2d_scan() -> None:
    from features.scan2d import SliceConfig, SliceExtractor
    from pipeline.types import PointCloud

    angles = np.radians(np.arange(-180.0, 180.0, 0.2))
    ranges = ray_cast(angles)
    rows = [np.column_stack((ranges * np.cos(angles), ranges * np.sin(angles), np.full(len(angles), z)))
            for z in np.linspace(0.2, 2.0, 10)]
    cloud = PointCloud(0, "base", np.concatenate(rows))
    found = SliceExtractor(SliceConfig()).extract(SensorFrame(0, 0, "/points", SensorKind.LIDAR, cloud))
    corners = np.array([[ROOM[0], ROOM[2]], [ROOM[0], ROOM[3]], [ROOM[1], ROOM[2]], [ROOM[1], ROOM[3]]])
    distances = [np.linalg.norm(corners - o.z, axis=1) for o in found]
    hits = {int(d.argmin()) for d in distances if d.min() < 0.1}
    assert hits == {0, 1, 2, 3}
    assert any(np.linalg.norm(o.z - POLE) < 0.15 for o in found)  # the pole, as a local minimum


def test_simulated_corridor_corners_precision_recall_and_honest_covariance(tmp_path: Path) -> None:
    """Through the laser odometry's deskew, as in a run; the corners the scan shows with two legs of
    at least 0.6 m count for recall (``slamkit features corridor.mcap --score``)."""
    from pipeline.config import load_config
    from pipeline.feature_survey import survey
    from pipeline.simulation.config import SimulationConfig
    from pipeline.simulation.simulate import simulate

    log = tmp_path / "corridor.mcap"
    simulation = SimulationConfig(world="corridor", duration_s=60.0, seed=0)
    simulation.lidar.enabled, simulation.laser.enabled, simulation.imu.enabled = False, True, False
    simulate(simulation, log)
    score = survey(log, load_config(None, ["features.extractors=[corners]"]), score=True)["extractors"]["corners"]["score"]
    assert score["precision"] >= 0.95 and score["recall"] >= 0.90 and score["visible_landmarks"] > 150, score
    assert all(0.75 < v < 1.25 for v in score["normalized_error_variance"]), score
