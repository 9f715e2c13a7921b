"""Filter consistency: the normalised estimation error squared (NEES) and its χ² intervals.

For an estimate ``N(x̂_k, P_k)`` of a truth ``x_k`` in ``n`` dimensions the NEES is
``ε_k = (x̂_k − x_k)ᵀ P_k⁻¹ (x̂_k − x_k)``. When the filter is consistent (its errors are
zero-mean Gaussian with the covariance it reports) ``ε_k ~ χ²_n``; averaged over ``N``
independent runs at one step, ``N ε̄_k ~ χ²_{nN}`` (Bar-Shalom, Li & Kirubarajan 2001, §5.4).
An estimator that reports covariances 4× too small scores ``ε ≈ 4n``, one 4× too large
``ε ≈ n/4``: the mean alone tells overconfidence from underconfidence, the share of steps
inside the two-sided interval tells a consistent filter from one that is right only on
average.

Records carry the NEES divided by ``n`` (ideal 1) and the share of steps whose ``ε_k`` lies
inside the two-sided 95 % interval of ``χ²_n`` (ideal 0.95); see
:func:`nees_metrics`. The χ² quantiles are computed here (the core install has no scipy):
:func:`chi2_cdf` by the regularised incomplete gamma function (series below ``a + 1``,
Lentz's continued fraction above), :func:`chi2_ppf` by bisection on it; both are tested
against ``scipy.stats.chi2``.

Beside it, the shape of a particle posterior: :func:`excess_kurtosis` (the seed's claim that
the posterior is heavy-tailed, docs/MODEL.md §8).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "chi2_cdf",
    "chi2_interval",
    "chi2_ppf",
    "excess_kurtosis",
    "nees",
    "nees_metrics",
]

FloatArray = NDArray[np.float64]

#: Two-sided coverage of the per-step interval.
COVERAGE = 0.95
_EPS = 1e-15
_MAX_TERMS = 10_000


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma ``P(a, x)`` (``a > 0``, ``x >= 0``)."""
    if x <= 0.0:
        return 0.0
    log_pre = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        # series: P = x^a e^-x / Γ(a+1) Σ_k x^k / ((a+1)…(a+k))
        term = total = 1.0 / a
        ap = a
        for _ in range(_MAX_TERMS):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * _EPS:
                break
        return min(1.0, total * math.exp(log_pre))
    # continued fraction for Q = 1 − P (modified Lentz)
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return max(0.0, 1.0 - math.exp(log_pre) * h)


def chi2_cdf(x: float, dof: float) -> float:
    """``P(X <= x)`` for ``X ~ χ²_dof``."""
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof!r}")
    return _gamma_p(0.5 * dof, 0.5 * max(float(x), 0.0))


def chi2_ppf(q: float, dof: float) -> float:
    """The ``q``-quantile of ``χ²_dof`` (bisection on :func:`chi2_cdf` to 1e-12 relative)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must be in (0, 1), got {q!r}")
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof!r}")
    lo, hi = 0.0, max(1.0, float(dof))
    while chi2_cdf(hi, dof) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def chi2_interval(dof: int, runs: int = 1, coverage: float = COVERAGE) -> tuple[float, float]:
    """Two-sided ``coverage`` interval of the NEES divided by ``dof``, averaged over ``runs``
    independent runs: ``[χ²_{dof·runs}(α/2), χ²_{dof·runs}(1 − α/2)] / (dof·runs)``."""
    if int(dof) != dof or dof < 1 or int(runs) != runs or runs < 1:
        raise ValueError(f"dof and runs must be ints >= 1, got dof={dof!r}, runs={runs!r}")
    m = int(dof) * int(runs)
    alpha = 1.0 - coverage
    return chi2_ppf(0.5 * alpha, m) / m, chi2_ppf(1.0 - 0.5 * alpha, m) / m


def nees(err: ArrayLike, cov: ArrayLike) -> FloatArray:
    """``eᵀ P⁻¹ e`` over leading axes.

    Parameters
    ----------
    err : (..., n) array_like
        Estimate minus truth (angles already wrapped).
    cov : (..., n, n) array_like
        The estimator's covariances; each must be positive definite (a singular one raises
        ``numpy.linalg.LinAlgError``).

    Returns
    -------
    (...) ndarray
    """
    e = np.asarray(err, dtype=float)
    c = np.asarray(cov, dtype=float)
    if c.shape != (*e.shape, e.shape[-1]):
        raise ValueError(f"cov must have shape {(*e.shape, e.shape[-1])}, got {c.shape}")
    sol = np.linalg.solve(c, e[..., None])[..., 0]
    return np.asarray(np.einsum("...i,...i->...", e, sol))


def nees_metrics(
    err: ArrayLike, cov: ArrayLike, mask: ArrayLike | None = None, *, coverage: float = COVERAGE
) -> dict[str, Any]:
    """NEES summary of one run: its mean divided by ``n`` and the share of terms inside the
    per-term ``coverage`` interval of ``χ²_n``.

    Parameters
    ----------
    err : (K, n) or (K, m, n) array_like
        Errors per step (and per object, e.g. the parts: each ``(step, part)`` is one term).
    cov : (K, n, n) or (K, m, n, n) array_like
    mask : (K,) array_like of bool, optional
        Steps to score (default all).

    Returns
    -------
    dict
        ``{"nees": mean ε / n, "inside": share inside, "terms": number of terms}``; an empty
        selection gives ``None`` values.
    """
    e = np.asarray(err, dtype=float)
    c = np.asarray(cov, dtype=float)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != e.shape[:1]:
            raise ValueError(f"mask must have shape {e.shape[:1]}, got {m.shape}")
        e, c = e[m], c[m]
    n = e.shape[-1]
    eps = nees(e, c).reshape(-1)
    if eps.size == 0:
        return {"nees": None, "inside": None, "terms": 0}
    lo = chi2_ppf(0.5 * (1.0 - coverage), n)
    hi = chi2_ppf(1.0 - 0.5 * (1.0 - coverage), n)
    return {
        "nees": float(np.mean(eps) / n),
        "inside": float(np.mean((eps >= lo) & (eps <= hi))),
        "terms": int(eps.size),
    }


def excess_kurtosis(particles: NDArray[np.float64], weights: NDArray[np.float64]) -> float:
    """Weighted excess kurtosis ``Σw(x−μ)⁴/σ⁴ − 3`` of the position, averaged over x and y."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    out = []
    for a in range(2):
        x = np.asarray(particles)[:, a]
        mu = float(w @ x)
        var = float(w @ (x - mu) ** 2)
        if var <= 0:
            continue
        out.append(float(w @ (x - mu) ** 4) / var**2 - 3.0)
    return float(np.mean(out)) if out else float("nan")
