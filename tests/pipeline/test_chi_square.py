"""The gates' chi-square quantiles from scipy.special are scipy.stats' own."""

from __future__ import annotations

import pytest
from scipy.stats import chi2

from pipeline.chi_square import chi2_quantile


@pytest.mark.parametrize("dof", [1, 2, 3, 6])
@pytest.mark.parametrize("probability", [0.025, 0.5, 0.975, 0.999, 0.999999])
def test_chi2_quantile_is_scipy_stats_ppf(probability: float, dof: int) -> None:
    assert chi2_quantile(probability, dof) == pytest.approx(chi2.ppf(probability, dof), rel=1e-10)
