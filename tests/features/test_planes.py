"""Planes of 3D clouds: a synthetic street corner (ground and two walls) and a simulated city sweep."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from features.planes import PlaneConfig, PlaneExtractor, fit_plane, segment_planes
from pipeline.config import load_config
from pipeline.feature_survey import survey
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate
from pipeline.types import PointCloud, SensorFrame, SensorKind


def street_corner(noise: float, seed: int) -> np.ndarray:
    """Ground z = 0 and walls x = 8 and y = -5, with clutter, as a base-frame cloud."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack((rng.uniform(-20, 20, 6000), rng.uniform(-20, 20, 6000), np.zeros(6000)))
    wall_x = np.column_stack((np.full(3000, 8.0), rng.uniform(-5, 15, 3000), rng.uniform(0, 6, 3000)))
    wall_y = np.column_stack((rng.uniform(-10, 8, 3000), np.full(3000, -5.0), rng.uniform(0, 6, 3000)))
    clutter = rng.uniform([-15, -4, 0], [7, 15, 3], (500, 3))
    points = np.vstack((ground, wall_x, wall_y))
    return np.vstack((points + rng.normal(0, noise, points.shape), clutter))


def test_ground_and_walls_are_found_with_their_offsets() -> None:
    planes = segment_planes(street_corner(0.02, 0), PlaneConfig(point_sigma_m=0.02))
    found = {tuple(np.round(np.abs(p.normal)).astype(int)): p for p in planes[:3]}
    assert set(found) == {(0, 0, 1), (1, 0, 0), (0, 1, 0)}
    assert abs(found[(0, 0, 1)].offset) < 0.02
    assert abs(found[(1, 0, 0)].offset - 8.0) < 0.02 and abs(found[(0, 1, 0)].offset - 5.0) < 0.02


def test_plane_covariance_is_the_spread_of_the_fits() -> None:
    rng = np.random.default_rng(3)
    base = np.column_stack((np.full(400, 6.0), rng.uniform(-4, 4, 400), rng.uniform(0, 3, 400)))
    reference = fit_plane(base, 0.05)
    errors = []
    for _ in range(400):
        fitted = fit_plane(base + np.column_stack((rng.normal(0, 0.05, 400), np.zeros((400, 2)))), 0.05)
        normal = fitted.normal * np.sign(fitted.normal @ reference.normal)
        delta = np.array([reference.tangents[0] @ normal, reference.tangents[1] @ normal, fitted.offset - reference.offset])
        errors.append(delta)
    errors = np.array(errors)
    normalized = np.einsum("ni,ij,nj->n", errors, np.linalg.inv(reference.covariance), errors)
    assert 0.8 < normalized.mean() / 3 < 1.2  # chi-square with 3 degrees of freedom: mean 3


def test_walls_are_observed_as_their_trace() -> None:
    frame = SensorFrame(0, 0, "/lidar", SensorKind.LIDAR, PointCloud(0, "base", street_corner(0.02, 1)))
    observations = PlaneExtractor(PlaneConfig(point_sigma_m=0.02)).extract(frame)
    feet = sorted(np.round(o.z, 1).tolist() for o in observations)
    assert feet == [[0.0, -5.0], [8.0, 0.0]]


def test_planes_of_a_simulated_city(tmp_path: Path) -> None:
    log = tmp_path / "city.mcap"
    simulate(SimulationConfig(world="city", duration_s=1.0, seed=0), log)
    config = load_config(None, ["features.extractors=[planes]", "source.primary_topic=/lidar/points"])
    result = survey(log, config)
    assert result["frames"] == 10
    assert result["extractors"]["planes"]["per_frame_min"] >= 1  # facades along the street
