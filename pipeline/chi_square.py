"""Chi-square quantiles for gates and consistency bands, from ``scipy.special`` rather than
``scipy.stats``: the same function (``chi2.ppf(p, k)`` is ``chdtri(k, 1 - p)``, the inverse of its
survival function), without the half second ``scipy.stats`` takes to import at every start; and
``scipy.special`` itself (a fifth of a second) imported at the first quantile asked for, not before a
run's first frame."""

from __future__ import annotations

from functools import lru_cache


@lru_cache(maxsize=256)
def chi2_quantile(probability: float, dof: int) -> float:
    """The value a chi-square variable of ``dof`` degrees of freedom stays below with ``probability``."""
    from scipy.special import chdtri

    return float(chdtri(dof, 1.0 - probability))
