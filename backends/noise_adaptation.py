"""How far a log's stated noise is off, estimated online from the filter's own innovations.

Innovation-based covariance matching (Mehra 1970; Mohamed and Schwarz 1999), with the observation
noise split along and across each observation's ray, because a range-bearing sensor's two errors are
misstated apart:

- the observation noise: E[nu nu^T] - H P- H^T = R, summed over an exponential window and compared
  with the stated R in the ray's frame, one scale along and one across (the post-fit residuals'
  form, E[rho rho^T] + H P+ H^T, was tried: it runs to zero, as the gain follows the shrinking R);
- the control noise: with R matched, a mean NIS above its dof says the prediction is too confident,
  so each frame moves the control scale by (mean NIS / dof)^rate.

Innovations only say what they see: a pairing beyond the gate (a revisit after drift) becomes a
new landmark and never enters the window, and sightings whose errors are correlated from frame to
frame look less noisy than they are. So with the ids known the EKF reports the scales and applies
them only when asked (``backend.adaptive.mode``); with the ids hidden the default bank
(``backends.noise_bank``) applies the observation scales and lets the observations' evidence choose
the control scale, which these innovations cannot see (the measurements are in docs/backends.md).
Written here because no library estimates a filter's noise online.
"""

from __future__ import annotations

import numpy as np

from backends.config import AdaptiveNoiseConfig

_DOF = 2  # a point observation
_MIN_RANGE_M = 1e-6  # an observation at the sensor has no ray; its noise is scaled as a whole


def _ray_frame(z: np.ndarray) -> np.ndarray:
    """The rotation whose rows are the unit vectors along and across the ray to ``z``."""
    r = float(np.hypot(z[0], z[1]))
    if r < _MIN_RANGE_M:
        return np.eye(2)
    c, s = z[0] / r, z[1] / r
    return np.array([[c, s], [-s, c]])


class NoiseAdaptation:
    """The control scale and the observation's two scales, estimated from what the filter sees;
    applied to the noise the filter uses only when ``applied`` (the control's only when ``adapt_control``
    as well), else estimated and reported."""

    def __init__(self, config: AdaptiveNoiseConfig, applied: bool, adapt_control: bool = True) -> None:
        self.config = config
        self.applied = applied
        self.adapt_control = adapt_control
        self.control = 1.0
        self.along = 1.0
        self.across = 1.0
        self._decay = 1.0 - 1.0 / config.window
        self._matched = np.zeros(2)  # windowed sums of the innovation's (along, across) variance beyond H P H^T
        self._stated = np.zeros(2)  # ... and of the stated R's (along, across) variances
        self._nis = 0.0  # windowed sum of the NIS, each capped
        self._weight = 0.0  # windowed count
        self._cap = float(config.nis_cap)
        self.samples = 0

    def control_covariance(self, Q: np.ndarray) -> np.ndarray:
        """The control covariance the filter should use."""
        return Q * self.control if self.applied and self.adapt_control else Q

    def _axis_scales(self) -> np.ndarray:
        return np.sqrt(np.array([self.along, self.across])) if self.applied else np.ones(2)

    def observation_covariance(self, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The observation covariance the filter should use for ``z`` stated as ``R``: its ray
        components scaled (a congruence, so it stays positive definite)."""
        if not self.applied or (self.along == 1.0 and self.across == 1.0):
            return R
        U = _ray_frame(z)
        D = np.diag(self._axis_scales())
        T = U.T @ D @ U
        return T @ R @ T.T

    def record(self, z: np.ndarray, nu: np.ndarray, S: np.ndarray, R_used: np.ndarray) -> None:
        """One correction: innovation ``nu`` with covariance ``S``, observation noise ``R_used``."""
        S_inv = np.linalg.inv(S)
        HPH = S - R_used
        matched = np.outer(nu, nu) - HPH
        U = _ray_frame(z)
        scales = self._axis_scales()
        stated = np.diag(U @ R_used @ U.T) / (scales * scales)
        self._matched = self._decay * self._matched + np.diag(U @ matched @ U.T)
        self._stated = self._decay * self._stated + stated
        self._nis = self._decay * self._nis + min(float(nu @ S_inv @ nu), self._cap)
        self._weight = self._decay * self._weight + 1.0
        self.samples += 1

    def end_frame(self) -> None:
        """After a frame's corrections: the scales the window now says."""
        if self.samples < self.config.min_samples:
            return
        low, high = self.config.observation_scale_bounds
        self.along, self.across = np.clip(np.maximum(self._matched, 0) / self._stated, low, high).tolist()
        if self.applied and self.adapt_control:
            ratio = max(self._nis / self._weight, 1e-3) / _DOF
            low, high = self.config.control_scale_bounds
            self.control = float(np.clip(self.control * ratio**self.config.control_rate, low, high))

    def metrics(self) -> dict:
        """The estimated scales (of variances), whether they were applied, and the window's mean NIS."""
        return {"applied": self.applied, "control_applied": self.applied and self.adapt_control,
                "control": round(self.control, 4), "observation_along": round(self.along, 4),
                "observation_across": round(self.across, 4), "samples": self.samples,
                "window_mean_nis": round(self._nis / self._weight, 4) if self._weight else None}
