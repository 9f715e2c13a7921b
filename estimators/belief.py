"""Probabilities under a Gaussian belief that a controller's decisions need.

:func:`prob_within_disk` is the probability that a 2-D Gaussian lies within a disk: the
controller's placement rule asks it of every part's posterior, "is part ``i`` within
``goal_tol`` of its goal with probability at least ``place_prob``?".
:func:`prob_within_disk_and_eigvals` also returns the eigenvalues of each covariance, and
:func:`sd_at_most` decides ``sqrt(λ_max) <= threshold`` with them exactly as LAPACK's
``eigvalsh`` would (the controller's "sharp belief" test), without a second decomposition.

The ray quadrature's elementwise part (everything but ``exp`` and the mean over the rays)
runs in a numba kernel when numba is installed (:func:`_ray_exponents`, loaded lazily:
importing this module never imports numba). It does the numpy reference's
(:func:`_ray_exponents_numpy`) arithmetic operation for operation (IEEE ``+ − × ÷ √``,
compiled without fast-math, no fused multiply-adds), so the probabilities are bit-identical
(tested); ``exp`` and the mean stay numpy's calls on arrays of the same shapes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.jit import compiled

__all__ = ["prob_within_disk", "prob_within_disk_and_eigvals", "resolution_sd", "sd_at_most"]

#: Directions of the ray integral in :func:`prob_within_disk` (periodic trapezoid rule).
N_RAYS = 256
#: A covariance whose largest eigenvalue is below this (squared units) is a point mass.
POINT_MASS_VAR = 1e-12
#: Sds of the boundary beyond which the probability is 0 or 1 to 3e-18.
SURE_SD = 9.0
#: Relative margin within which :func:`sd_at_most` recomputes the sd with ``eigvalsh``
#: (the two decompositions agree to ~1e-15 relative on a positive semi-definite 2 × 2).
SD_MARGIN = 1e-9

_ANGLES = (np.arange(N_RAYS) + 0.5) * (2.0 * np.pi / N_RAYS)
#: The rays' unit vectors, (2, N_RAYS) (the same array each call built before).
_RAYS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)])


def _ray_exponents_numpy(
    vecs: NDArray[np.float64],
    sqrt_vals: NDArray[np.float64],
    rays: NDArray[np.float64],
    offset: NDArray[np.float64],
    radius2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The reference: for each belief ``n`` and ray ``r``, ``−s₁²/2``, ``−s₂²/2`` (the ray's
    interval ``[s₁, s₂]`` in the disk, whitened) and whether the ray meets the disk."""
    # L u for L = V sqrt(Λ): rays in whitened space mapped to x-space, (n, 2, R)
    lu = np.einsum("nij,nj,jr->nir", vecs, sqrt_vals, rays)
    a = np.sum(lu**2, axis=1)  # (n, R)
    b = np.einsum("ni,nir->nr", offset, lu)
    cc = np.sum(offset**2, axis=1)[:, None] - radius2
    disc = b**2 - a * cc
    hit = (disc > 0) & (a > 0)
    root = np.sqrt(np.where(hit, disc, 0.0))
    a_safe = np.where(a > 0, a, 1.0)
    s1 = np.clip((-b - root) / a_safe, 0.0, None)
    s2 = np.clip((-b + root) / a_safe, 0.0, None)
    return -0.5 * s1**2, -0.5 * s2**2, hit


def _ray_exponents_loops(
    vecs: NDArray[np.float64],
    sqrt_vals: NDArray[np.float64],
    rays: NDArray[np.float64],
    offset: NDArray[np.float64],
    radius2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`_ray_exponents_numpy` as loops (numba's source), operation for operation: the
    einsum products left to right, its sums over two terms; squares as products; the clip
    at 0 as ``np.maximum`` (which keeps a NaN)."""
    n, m = vecs.shape[0], rays.shape[1]
    e1 = np.empty((n, m))
    e2 = np.empty((n, m))
    hit = np.empty((n, m), dtype=np.bool_)
    for k in range(n):
        w00 = vecs[k, 0, 0] * sqrt_vals[k, 0]
        w01 = vecs[k, 0, 1] * sqrt_vals[k, 1]
        w10 = vecs[k, 1, 0] * sqrt_vals[k, 0]
        w11 = vecs[k, 1, 1] * sqrt_vals[k, 1]
        o0, o1 = offset[k, 0], offset[k, 1]
        cc = (o0 * o0 + o1 * o1) - radius2
        for r in range(m):
            lu0 = w00 * rays[0, r] + w01 * rays[1, r]
            lu1 = w10 * rays[0, r] + w11 * rays[1, r]
            a = lu0 * lu0 + lu1 * lu1
            b = o0 * lu0 + o1 * lu1
            disc = b * b - a * cc
            h = disc > 0 and a > 0
            root = np.sqrt(disc) if h else 0.0
            a_safe = a if a > 0 else 1.0
            s1 = (-b - root) / a_safe
            s2 = (-b + root) / a_safe
            s1 = s1 if (s1 >= 0.0 or s1 != s1) else 0.0
            s2 = s2 if (s2 >= 0.0 or s2 != s2) else 0.0
            e1[k, r] = -0.5 * (s1 * s1)
            e2[k, r] = -0.5 * (s2 * s2)
            hit[k, r] = h
    return e1, e2, hit


def _ray_exponents(
    vecs: NDArray[np.float64],
    sqrt_vals: NDArray[np.float64],
    rays: NDArray[np.float64],
    offset: NDArray[np.float64],
    radius2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The compiled :func:`_ray_exponents_loops` (numba), else the numpy reference."""
    kernel = _kernel()
    if kernel is None:
        return _ray_exponents_numpy(vecs, sqrt_vals, rays, offset, radius2)
    return tuple(kernel(vecs, sqrt_vals, rays, offset, radius2))


def _kernel() -> Any:
    """The compiled ray kernel, or None without numba."""
    kernels = compiled(_ray_exponents_loops)
    return None if kernels is None else kernels[0]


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
    return prob_within_disk_and_eigvals(mean, cov, centre, radius)[0]


def prob_within_disk_and_eigvals(
    mean: ArrayLike, cov: ArrayLike, centre: ArrayLike, radius: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`prob_within_disk` ``(n,)``, and the eigenvalues (ascending, not clipped at 0)
    of each symmetrised covariance from the same decomposition (``eigh``'s), ``(n, 2)``."""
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
    eigvals = vals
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
        e1, e2, hit = _ray_exponents(
            vecs[rest], np.sqrt(vals[rest]), _RAYS, offset[rest], radius**2
        )
        mass = np.where(hit, np.exp(e1) - np.exp(e2), 0.0)
        out[rest] = np.clip(mass.mean(axis=1), 0.0, 1.0)
    return out, eigvals


def sd_at_most(
    cov: ArrayLike, threshold: float, eigvals: ArrayLike | None = None
) -> NDArray[np.bool_]:
    """``sqrt(max(eigvalsh(sym(cov)))) <= threshold`` row by row, with the same result.

    ``eigvals`` are the eigenvalues (ascending) of each symmetrised covariance from another
    backward-stable decomposition (e.g. :func:`prob_within_disk_and_eigvals`'s ``eigh``).
    Where the matrix is positive semi-definite up to round-off (``λ_min >= −λ_max``, so
    ``||C||₂ = λ_max > 0``) both decompositions put ``λ_max`` within a few ``ε λ_max``
    (~1e-15 relative) of the exact value; where its sd then lies more than
    :data:`SD_MARGIN` (relative) from ``threshold`` it decides the comparison, and
    ``eigvalsh`` decides the other rows, so the result is that of the expression above.
    Without ``eigvals``, ``eigvalsh`` decides every row.

    Parameters
    ----------
    cov : (n, 2, 2) array_like
    threshold : float
    eigvals : (n, 2) array_like, optional

    Returns
    -------
    (n,) bool ndarray
    """
    c = np.asarray(cov, dtype=float)
    if eigvals is None:
        undecided = np.ones(len(c), dtype=bool)
        out = np.zeros(len(c), dtype=bool)
    else:
        lam = np.asarray(eigvals, dtype=float)
        low, high = lam[:, 0], lam[:, 1]
        with np.errstate(invalid="ignore"):
            sd = np.sqrt(high)
        out = sd < threshold * (1.0 - SD_MARGIN)
        above = sd > threshold * (1.0 + SD_MARGIN)
        psd = np.isfinite(high) & (high > 0.0) & (low >= -high)
        undecided = ~((out | above) & psd)
    if np.any(undecided):
        cu = c[undecided]
        sym = 0.5 * (cu + np.swapaxes(cu, 1, 2))
        out[undecided] = np.sqrt(np.max(np.linalg.eigvalsh(sym), 1)) <= threshold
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
