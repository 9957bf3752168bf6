"""Pole and trunk detection: the circle fit, and precision/recall/R on a simulated park."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from features.poles import PoleConfig, PoleExtractor, fit_circle, fit_circles
from pipeline.config import SlamkitConfig
from pipeline.feature_stage import along_vertical
from pipeline.feature_survey import survey
from pipeline.simulation.config import SimulationConfig
from pipeline.simulation.simulate import simulate


@pytest.mark.parametrize("along_rays", [True, False])
def test_circle_fit_recovers_a_partial_arc_with_an_honest_covariance(along_rays: bool) -> None:
    """A LiDAR's noise is in range, along each ray from the sensor at the origin (the fit's model by
    default); with ``along_rays=False`` the fit takes it normal to the surface, as here drawn."""
    rng = np.random.default_rng(0)
    centre, radius, sigma = np.array([12.0, 3.0]), 0.3, 0.01
    errors = []
    for _ in range(300):
        angles = np.linspace(np.pi - 1.2, np.pi + 1.2, 25) + np.arctan2(3.0, 12.0)  # the side facing the sensor
        on_arc = centre + radius * np.column_stack((np.cos(angles), np.sin(angles)))
        directions = on_arc / np.linalg.norm(on_arc, axis=1)[:, None] if along_rays else on_arc - centre
        xy = on_arc + rng.normal(0, sigma, (25, 1)) * directions / np.linalg.norm(directions, axis=1)[:, None]
        c, r, cov, rms = fit_circle(xy, sigma, along_rays=along_rays)
        errors.append(np.linalg.solve(np.linalg.cholesky(cov[:2, :2]), c - centre))
        assert abs(r - radius) < 0.05 and rms < 3 * sigma
    assert np.all(np.abs(np.mean(errors, axis=0)) < 0.2)  # no bias beyond the mean's own spread (1/sqrt(300))
    assert 0.7 < np.var(errors) < 1.4  # unit variance: the covariance is the fit's real spread


def test_range_noise_at_the_arcs_edges_leaves_the_ray_fit_unbiased() -> None:
    """Three columns on a far trunk: range noise at the arc's grazing edges makes the geometric fit's
    radius short and its centre near; the fit along the rays has neither bias."""
    rng = np.random.default_rng(1)
    centre, radius, sigma = np.array([25.0, 0.0]), 0.25, 0.02
    azimuths = (np.arange(-1, 2) + 0.3) * 2 * np.pi / 1024  # 1024 columns a turn: 15 cm apart at 25 m
    rays = np.column_stack((np.cos(azimuths), np.sin(azimuths)))
    b = rays @ centre
    hits = b - np.sqrt(b**2 - centre @ centre + radius**2)  # where each ray meets the trunk
    offsets = {True: [], False: []}
    for _ in range(300):
        xy = np.repeat(rays, 12, axis=0) * (np.repeat(hits, 12) + rng.normal(0, sigma, 36))[:, None]  # 12 rings
        for along_rays in (True, False):
            c, _, _, _ = fit_circle(xy, sigma, (0.25, 0.15), along_rays=along_rays)
            offsets[along_rays].append(c[0] - centre[0])
    assert abs(np.mean(offsets[True])) < 0.005, np.mean(offsets[True])
    assert np.mean(offsets[False]) < -0.01, np.mean(offsets[False])


def test_a_degenerate_cluster_does_not_disturb_the_others_fitted_with_it() -> None:
    """Clusters are fitted together; one whose points are a single column (singular normal equations,
    solved by the pseudo-inverse) leaves its neighbour's fit as it is alone."""
    rng = np.random.default_rng(4)
    angles = np.linspace(np.pi - 1.0, np.pi + 1.0, 20)
    arc = np.array([10.0, 0.0]) + 0.3 * np.column_stack((np.cos(angles), np.sin(angles))) + rng.normal(0, 0.01, (20, 2))
    column = np.tile([5.0, 4.0], (12, 1))
    alone = fit_circle(arc, 0.01, (0.25, 0.15))
    centres, radii, covariances, rms = fit_circles(np.vstack((column, arc)), np.r_[np.zeros(12, int), np.ones(20, int)], 2,
                                                   0.01, (0.25, 0.15))
    np.testing.assert_allclose(centres[1], alone[0], atol=1e-9)
    np.testing.assert_allclose(covariances[1], alone[2], rtol=1e-6)
    assert np.all(np.isfinite(centres)) and np.all(np.isfinite(covariances)) and abs(radii[1] - 0.3) < 0.05


def test_a_wall_and_a_single_column_are_not_trunks() -> None:
    rng = np.random.default_rng(1)
    wall = np.column_stack((np.full(400, 8.0) + rng.normal(0, 0.01, 400), rng.uniform(-3, 3, 400), rng.uniform(0, 2.5, 400)))
    column = np.column_stack((np.full(30, 15.0), np.full(30, 2.0), np.linspace(0.6, 2.3, 30)))
    ground = np.column_stack((rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.normal(0, 0.01, 3000)))
    extractor = PoleExtractor(PoleConfig())
    assert extractor.extract_points(np.vstack((wall, column, ground))) == []


def test_trunk_of_points_is_found_with_its_radius() -> None:
    rng = np.random.default_rng(2)
    angles = rng.uniform(np.pi / 2, 3 * np.pi / 2, 300)  # the near half of a trunk at (10, 0)
    trunk = np.column_stack((10 + 0.25 * np.cos(angles), 0.25 * np.sin(angles), rng.uniform(0, 3, 300)))
    ground = np.column_stack((rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.normal(0, 0.01, 3000)))
    [obs] = PoleExtractor(PoleConfig()).extract_points(np.vstack((trunk, ground)))
    np.testing.assert_allclose(obs.z, [10.0, 0.0], atol=0.03)
    assert abs(obs.signature - 0.25) < 0.03 and obs.R[0, 0] < 0.01


def test_a_trunk_read_along_the_odometrys_vertical_stands_on_its_foot_however_the_base_leans() -> None:
    """The base leans 3 degrees (pitch); the trunk is vertical in the odometry frame. Read along the
    base's own vertical its centre is off by the band's height times the lean; slid along the
    odometry's it is at its foot."""
    rng = np.random.default_rng(3)
    angles = rng.uniform(np.pi / 2, 3 * np.pi / 2, 300)
    trunk = np.column_stack((10 + 0.25 * np.cos(angles), 0.25 * np.sin(angles), rng.uniform(0, 3, 300)))
    ground = np.column_stack((rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.normal(0, 0.01, 3000)))
    lean = np.radians(3.0)
    R_odom_base = np.array([[np.cos(lean), 0, np.sin(lean)], [0, 1, 0], [-np.sin(lean), 0, np.cos(lean)]])
    in_base = np.vstack((trunk, ground)) @ R_odom_base  # the odometry frame's points seen from the leaning base
    foot_in_base = np.array([10.0, 0.0, 0.0]) @ R_odom_base
    extractor = PoleExtractor(PoleConfig())
    [leaning] = extractor.extract_points(in_base)
    [upright] = extractor.extract_points(along_vertical(in_base, R_odom_base[2]))
    assert np.linalg.norm(leaning.z - foot_in_base[:2]) > 0.05  # about 1.45 m x 3 degrees
    np.testing.assert_allclose(upright.z, foot_in_base[:2], atol=0.03)


def test_the_band_grid_grows_by_a_cell_as_a_dilation_does() -> None:
    from scipy import ndimage

    from features.poles import _grown_by_a_cell

    rng = np.random.default_rng(5)
    for shape in ((1, 1), (1, 7), (5, 5), (37, 211), (600, 600)):
        image = rng.random(shape) < 0.02
        image[0, 0] = image[-1, -1] = True  # the borders
        assert np.array_equal(_grown_by_a_cell(image), ndimage.binary_dilation(image, structure=np.ones((3, 3)))), shape


def pole_score(tmp_path: Path, world: str, duration_s: float) -> dict:
    """The pole extractor's score over a simulated log (seed 0), deskewed as in a run."""
    log = tmp_path / f"{world}.mcap"
    simulate(SimulationConfig(world=world, duration_s=duration_s, seed=0), log)
    config = SlamkitConfig()
    config.source.primary_topic = "/lidar/points"
    return survey(log, config, score=True)["extractors"]["poles"]["score"]


@pytest.mark.timeout(300)
def test_simulated_park_precision_recall_and_honest_covariance(tmp_path: Path) -> None:
    """Through the odometry's deskew, as in a run: trunks within 0.3 m up to 30 m, no bias along or
    across the line of sight, and R covering the error (``slamkit features park.mcap --score``).
    Measured at the sweep's last point, with cells one empty cell apart clustered together:
    precision 1.000, recall 0.997 (0.941 when a far trunk's columns fell into two clusters), bias
    +0.6 / +0.1 cm, variance 0.70 / 0.36 (docs/features.md): beyond 20 m two or three columns on a
    trunk leave its radius, and so its centre along the ray, to the prior, which R says; across the
    ray the 2 cm floor of R (the deskew, the mesh's facets) is now most of it."""
    score = pole_score(tmp_path, "park", 20.0)
    assert score["precision"] >= 0.95 and score["recall"] >= 0.97, score
    assert all(abs(b) < 0.01 for b in score["error_mean_along_across_m"]), score
    assert all(0.3 < v < 1.2 for v in score["normalized_error_variance"]), score


@pytest.mark.timeout(300)
def test_facades_of_a_simulated_city_are_not_poles_and_its_poles_have_an_honest_r(tmp_path: Path) -> None:
    """Beyond ~16 m a facade's columns fall into separate grid cells; the isolation test keeps them
    from passing for rows of poles (precision was 0.23 without it). The poles are seen at the sweep's
    last point, where the odometry reports the pose (moved to the stamp by the gyroscope and the
    wheels, as until 2026-12-25, the variance was 1.06 / 0.89; by the registered step, three times R).
    Measured: precision 0.967, recall 0.995 (0.976 and 0.951 before cells one empty cell apart were
    clustered together), bias +2.1 / +0.0 cm (a far pole's two columns leave its radius to the trunks'
    prior, 0.25 m against 0.08-0.15), variance 0.98 / 0.67."""
    score = pole_score(tmp_path, "city", 10.0)
    assert score["precision"] >= 0.95 and score["recall"] >= 0.97, score
    assert all(abs(b) < 0.025 for b in score["error_mean_along_across_m"]), score
    assert all(0.6 < v < 1.2 for v in score["normalized_error_variance"]), score
