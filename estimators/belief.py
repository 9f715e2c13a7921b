"""Probabilities under a Gaussian belief that a controller's decisions need.

:func:`prob_within_disk` is the probability that a 2-D Gaussian lies within a disk: the
controller's placement rule asks it of every part's posterior, "is part ``i`` within
``goal_tol`` of its goal with probability at least ``place_prob``?".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["prob_within_disk", "resolution_sd"]

#: Directions of the ray integral in :func:`prob_within_disk` (periodic trapezoid rule).
N_RAYS = 256
#: A covariance whose largest eigenvalue is below this (squared units) is a point mass.
POINT_MASS_VAR = 1e-12
#: Sds of the boundary beyond which the probability is 0 or 1 to 3e-18.
SURE_SD = 9.0


def prob_within_disk(
    mean: ArrayLike, cov: ArrayLike, centre: ArrayLike, radius: float
) -> NDArray[np.float64]:
    """``P(||x − c|| ≤ radius)`` for ``x ~ N(mean, cov)``, batched over a leading axis.

    Exact up to the quadrature of one angle: in the whitened coordinates ``x = m + L w``
    (``L Lᵀ = cov``) the radial law of ``w`` along any ray is known in closed form
    (``P(|w| ≤ s) = 1 − exp(−s²/2)`` in 2-D), and the disk is a convex set, so each ray from
    the mean meets it in one interval ``[s₁, s₂]``, found from a quadratic. The integral over
    the ray's angle uses :data:`N_RAYS` directions (the periodic trapezoid rule; absolute error
    below 1e-5 when the mean lies inside the disk, below 1e-3 when it lies outside, where
    the integrand has kinks at the two tangent rays). A covariance below
    :data:`POINT_MASS_VAR` is a point mass: the result is then exactly the indicator of
    ``||mean − c|| ≤ radius`` (a truth-fed controller's rule is exact). A belief whose mean
    lies more than :data:`SURE_SD` of its largest sd outside (inside) the disk gets exactly 0
    (1): the mass it misses is below ``exp(−SURE_SD²/2)`` ≈ 3e-18.

    Parameters
    ----------
    mean : (n, 2) array_like
    cov : (n, 2, 2) array_like
        Symmetric positive semi-definite.
    centre : (n, 2) or (2,) array_like
    radius : float
        ``> 0``.

    Returns
    -------
    (n,) ndarray
        Probabilities in ``[0, 1]``.

    Examples
    --------
    >>> p = prob_within_disk([[0.0, 0.0]], [np.eye(2)], [0.0, 0.0], 1.0)
    >>> round(float(p[0]), 6), round(float(1 - np.exp(-0.5)), 6)
    (0.393469, 0.393469)
    """
    m = np.atleast_2d(np.asarray(mean, dtype=float))
    c = np.asarray(cov, dtype=float).reshape(-1, 2, 2)
    g = np.broadcast_to(np.asarray(centre, dtype=float), m.shape)
    if m.shape[-1] != 2 or c.shape[0] != m.shape[0]:
        raise ValueError(
            f"mean must be (n, 2) and cov (n, 2, 2) with the same n, got {m.shape} and "
            f"{np.shape(cov)}"
        )
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite float > 0, got {radius!r}")
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    vals, vecs = np.linalg.eigh(c)
    vals = np.clip(vals, 0.0, None)
    offset = m - g  # (n, 2)
    out = np.empty(len(m))
    point = vals[:, 1] < POINT_MASS_VAR
    out[point] = (np.sum(offset[point] ** 2, axis=1) <= radius**2).astype(float)
    # far from the boundary in sds: 0 or 1 (a part far from its goal, or settled on it)
    margin = (np.sqrt(np.sum(offset**2, axis=1)) - radius) / np.sqrt(np.maximum(vals[:, 1], 1e-300))
    outside = ~point & (margin >= SURE_SD)
    inside = ~point & (margin <= -SURE_SD)
    out[outside] = 0.0
    out[inside] = 1.0
    rest = ~(point | outside | inside)
    if np.any(rest):
        ang = (np.arange(N_RAYS) + 0.5) * (2.0 * np.pi / N_RAYS)
        u = np.stack([np.cos(ang), np.sin(ang)])  # (2, R)
        # L u for L = V sqrt(Λ): rays in whitened space mapped to x-space, (n, 2, R)
        lu = np.einsum("nij,nj,jr->nir", vecs[rest], np.sqrt(vals[rest]), u)
        a = np.sum(lu**2, axis=1)  # (n, R)
        b = np.einsum("ni,nir->nr", offset[rest], lu)
        cc = np.sum(offset[rest] ** 2, axis=1)[:, None] - radius**2
        disc = b**2 - a * cc
        hit = (disc > 0) & (a > 0)
        root = np.sqrt(np.where(hit, disc, 0.0))
        a_safe = np.where(a > 0, a, 1.0)
        s1 = np.clip((-b - root) / a_safe, 0.0, None)
        s2 = np.clip((-b + root) / a_safe, 0.0, None)
        mass = np.where(hit, np.exp(-0.5 * s1**2) - np.exp(-0.5 * s2**2), 0.0)
        out[rest] = np.clip(mass.mean(axis=1), 0.0, 1.0)
    return out


def resolution_sd(radius: float, prob: float) -> float:
    """Largest isotropic posterior sd at which a belief centred on the disk's centre reaches
    ``P(within radius) = prob``: ``radius / sqrt(2 ln(1 / (1 − prob)))``.

    A part's belief sharper than this can confirm a placement; one that is this sharp and
    still does not is evidence that the part is off its goal.
    """
    if not (0.0 < prob < 1.0):
        raise ValueError(f"prob must be in (0, 1), got {prob!r}")
    return float(radius / np.sqrt(2.0 * np.log(1.0 / (1.0 - prob))))
