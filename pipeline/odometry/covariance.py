"""Each LiDAR step's covariance: the registration's point-to-plane information, scaled by the
residual variance, widened along directions no surface constrains and for frames judged lost, and
expressed for the base (the adjoint of the extrinsics)."""

from __future__ import annotations

import numpy as np

from pipeline.geometry import adjoint, local_surfaces
from pipeline.odometry.health import Degeneracy
from pipeline.odometry.neighbours import NeighbourTree

_INFORMATION_SAMPLE = 1000  # points whose neighbourhoods give the covariance's surface normals
_INFORMATION_QUERIES = 500  # of those, points the covariance sums over (scaled to all of them)


def point_to_plane_information(points: np.ndarray) -> np.ndarray:
    """The 6x6 information (per unit residual variance) of aligning ``points`` to surfaces, with
    normals from each point's neighbours: rank-deficient along directions no surface constrains.
    Summed over an evenly strided subsample and scaled to the full count, to stay cheap: the normals
    come from the neighbours among up to 2,000 points, the sum from about 500 of them (summing over all
    of them cost twice as much and moved the simulated park's NEES by nothing measurable)."""
    sample = points[:: max(1, len(points) // _INFORMATION_SAMPLE)]
    queries = sample[:: max(1, len(sample) // _INFORMATION_QUERIES)]
    _, neighbours = NeighbourTree(sample).query(queries, k=min(8, len(sample)))
    normals = local_surfaces(sample[neighbours])[1]
    J = np.hstack((normals, np.cross(queries, normals)))  # d(n . (R p + t)) / d(t, rotation)
    return len(points) / len(queries) * (J.T @ J)


def base_covariance(cov_sensor: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """A right-perturbation covariance of the sensor pose expressed for the base pose (adjoint)."""
    A = adjoint(T_base_sensor)
    cov = A @ cov_sensor @ A.T
    return 0.5 * (cov + cov.T)


class StepCovariance:
    """The covariance model of a step: residual standard deviations for a plain and for a
    gyroscope-deskewed sweep, and the spread given to an unconstrained or lost step."""

    def __init__(self, sigma_m: float, gyro_sigma_m: float, degenerate_sigma_m: float) -> None:
        self.sigma_m, self.gyro_sigma_m, self.degenerate_sigma_m = sigma_m, gyro_sigma_m, degenerate_sigma_m

    def information(self, source: np.ndarray, gyro_deskewed: bool) -> np.ndarray:
        """The registered points' information, per the residual variance of their kind of sweep."""
        sigma = self.gyro_sigma_m if gyro_deskewed else self.sigma_m
        return point_to_plane_information(source) / sigma**2

    def of_step(self, information: np.ndarray, degeneracy: Degeneracy, lost: bool, T_base_sensor: np.ndarray) -> np.ndarray:
        """The step's 6x6 covariance, x y z roll pitch yaw of the base."""
        covariance = np.linalg.pinv(information + 1e-9 * np.eye(6))  # sensor frame, translation then rotation
        spread = self.degenerate_sigma_m
        if degeneracy.any:
            covariance = degeneracy.inflate(covariance, spread)
        if lost:  # a lost frame's step is a guess: the backends should lean on anything else
            covariance = covariance + np.diag([spread**2] * 3 + [(spread / 10.0) ** 2] * 3)
        return base_covariance(covariance, T_base_sensor)
