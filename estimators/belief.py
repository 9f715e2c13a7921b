"""Probabilities under a Gaussian belief that a controller's decisions need.

:func:`prob_within_disk` is the probability that a 2-D Gaussian lies within a disk: the
controller's placement rule asks it of every part's posterior, "is part ``i`` within
``goal_tol`` of its goal with probability at least ``place_prob``?".
:func:`prob_within_disk_and_eigvals` also returns the eigenvalues of each covariance, and
:func:`sd_at_most` decides ``sqrt(λ_max) <= threshold`` with them exactly as LAPACK's
``eigvalsh`` would (the controller's "sharp belief" test), without a second decomposition.

The ray quadrature's reference is numpy (:func:`_ray_exponents_numpy`). With numba
(loaded lazily: importing this module never imports numba) its elementwise part runs in a
kernel that does the reference's arithmetic operation for operation (IEEE ``+ − × ÷ √``,
compiled without fast-math, no fused multiply-adds), so the probabilities are bit-identical
(tested); ``exp`` and the mean stay numpy's calls on arrays of the same shapes.

With numba the symmetrisation (:func:`_symmetrised_loops`), the rows' bookkeeping (the
point-mass and :data:`SURE_SD` tests, the choice of the remaining rows, :func:`sd_at_most`'s
decision; :func:`_disk_rows_loops`) and those rows' ray exponents (:func:`_ray_rows_loops`)
run in three kernels that write into the caller's arrays, the same comparisons and IEEE
operations as the numpy code;
``eigh``, the clip of the eigenvalues at 0, ``exp``, the mean over the rays and the final
clip stay numpy's calls on arrays of the same shapes (:func:`_compiled_rows`), so the results
keep their bits (tested against the numpy path). :func:`prob_within_disk_and_sharp` is the
controller's call: both results at once, on float arrays it trusts to have the documented
shapes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.jit import compiled

__all__ = [
    "prob_within_disk",
    "prob_within_disk_and_eigvals",
    "prob_within_disk_and_sharp",
    "resolution_sd",
    "sd_at_most",
]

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


def _symmetrised_loops(cov: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """``out = 0.5 * (cov + swapaxes(cov, -1, -2))`` (numba's source): the same two IEEE
    operations per entry.

    Parameters
    ----------
    cov : (n, 2, 2) ndarray
    out : (n, 2, 2) ndarray
        Written.
    """
    for k in range(cov.shape[0]):
        for i in range(2):
            for j in range(2):
                out[k, i, j] = 0.5 * (cov[k, i, j] + cov[k, j, i])


def _disk_rows_loops(
    vals: NDArray[np.float64],
    eigvals: NDArray[np.float64],
    mean: NDArray[np.float64],
    centre: NDArray[np.float64],
    radius: float,
    radius2: float,
    sure_sd: float,
    point_var: float,
    sd_below: float,
    sd_above: float,
    out: NDArray[np.float64],
    sharp: NDArray[np.bool_],
    rows: NDArray[np.int64],
) -> tuple[int, int]:
    """The rows' bookkeeping of :func:`prob_within_disk_and_eigvals` and :func:`sd_at_most`
    after ``eigh`` (numba's source), comparison for comparison and operation for operation;
    it writes into the caller's arrays (a numba-allocated array costs more to return than
    the loop).

    Parameters
    ----------
    vals : (n, 2) ndarray
        The eigenvalues clipped at 0 (``np.clip(eigvals, 0.0, None)``).
    eigvals : (n, 2) ndarray
        ``eigh``'s eigenvalues, ascending, not clipped.
    mean, centre : (n, 2) ndarray
    radius, radius2 : float
        The disk's radius and ``radius**2``.
    sure_sd, point_var : float
        :data:`SURE_SD` and :data:`POINT_MASS_VAR`.
    sd_below, sd_above : float
        :func:`sd_at_most`'s ``threshold * (1 ∓ SD_MARGIN)`` (NaN: every row undecided).
    out : (n,) ndarray
        Written where the point-mass or the :data:`SURE_SD` test decides the probability.
    sharp : (n,) bool ndarray
        Written: :func:`sd_at_most`'s decision from ``eigvals`` (False where undecided).
    rows : (2, n) int64 ndarray
        Written: ``rows[0, :k]`` the rows left to the ray quadrature, ``rows[1, :u]`` those
        whose sharp test ``eigvalsh`` decides, both ascending.

    Returns
    -------
    k, u : int
    """
    k = 0
    u = 0
    for j in range(vals.shape[0]):
        # prob_within_disk_and_eigvals: point mass, then outside, then inside (assigned last)
        o0 = mean[j, 0] - centre[j, 0]
        o1 = mean[j, 1] - centre[j, 1]
        ss = o0 * o0 + o1 * o1
        v1 = vals[j, 1]
        if v1 < point_var:
            out[j] = 1.0 if ss <= radius2 else 0.0
        else:
            floor = v1 if (v1 >= 1e-300 or v1 != v1) else 1e-300  # np.maximum(v1, 1e-300)
            margin = (np.sqrt(ss) - radius) / np.sqrt(floor)
            if margin <= -sure_sd:
                out[j] = 1.0
            elif margin >= sure_sd:
                out[j] = 0.0
            else:
                rows[0, k] = j
                k += 1
        # sd_at_most on eigh's eigenvalues
        low, high = eigvals[j, 0], eigvals[j, 1]
        sd = np.sqrt(high)
        below = sd < sd_below
        above = sd > sd_above
        if (below or above) and (np.isfinite(high) and high > 0.0 and low >= -high):
            sharp[j] = below
        else:
            sharp[j] = False
            rows[1, u] = j
            u += 1
    return k, u


def _ray_rows_loops(
    vecs: NDArray[np.float64],
    vals: NDArray[np.float64],
    mean: NDArray[np.float64],
    centre: NDArray[np.float64],
    rays: NDArray[np.float64],
    radius2: float,
    rows: NDArray[np.int64],
    exps: NDArray[np.float64],
    hit: NDArray[np.bool_],
) -> None:
    """:func:`_ray_exponents_numpy` as loops on the rows ``rows`` of the beliefs, with
    ``sqrt_vals = np.sqrt(vals[rows])`` and ``offset = mean[rows] − centre[rows]`` (numba's
    source), operation for operation: the einsum products left to right, its sums over two
    terms; squares as products; the clip at 0 as a comparison that keeps a NaN. Written
    into the caller's arrays.

    Parameters
    ----------
    vecs : (n, 2, 2) ndarray
        ``eigh``'s eigenvectors.
    vals : (n, 2) ndarray
        The eigenvalues clipped at 0.
    mean, centre : (n, 2) ndarray
    rays : (2, R) ndarray
        :data:`_RAYS`.
    radius2 : float
        ``radius**2``.
    rows : (k,) int64 ndarray
        The rows left to the quadrature.
    exps : (2, >= k, R) ndarray
        Written: ``exps[0, :k]``, ``exps[1, :k]``, the exponents ``e1``, ``e2``.
    hit : (>= k, R) bool ndarray
        Written: ``hit[:k]``, whether each ray meets the disk.
    """
    for q in range(rows.shape[0]):
        j = rows[q]
        w00 = vecs[j, 0, 0] * np.sqrt(vals[j, 0])
        w01 = vecs[j, 0, 1] * np.sqrt(vals[j, 1])
        w10 = vecs[j, 1, 0] * np.sqrt(vals[j, 0])
        w11 = vecs[j, 1, 1] * np.sqrt(vals[j, 1])
        o0 = mean[j, 0] - centre[j, 0]
        o1 = mean[j, 1] - centre[j, 1]
        cc = (o0 * o0 + o1 * o1) - radius2
        for r in range(rays.shape[1]):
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
            exps[0, q, r] = -0.5 * (s1 * s1)
            exps[1, q, r] = -0.5 * (s2 * s2)
            hit[q, r] = h


def _rows_kernel() -> Any:
    """The compiled ``(_disk_rows_loops, _ray_rows_loops, _symmetrised_loops)``, or None
    without numba (then every probability takes the numpy reference path)."""
    return compiled(_disk_rows_loops, _ray_rows_loops, _symmetrised_loops)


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
    rows = _rows_kernel()
    if rows is not None:
        out, eigvals, _, _, _ = _compiled_rows(rows, m, c, g, radius, math.nan)
        return out, eigvals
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
        e1, e2, hit = _ray_exponents_numpy(
            vecs[rest], np.sqrt(vals[rest]), _RAYS, offset[rest], radius**2
        )
        mass = np.where(hit, np.exp(e1) - np.exp(e2), 0.0)
        out[rest] = np.clip(mass.mean(axis=1), 0.0, 1.0)
    return out, eigvals


def _compiled_rows(
    kernels: Any,
    m: NDArray[np.float64],
    c: NDArray[np.float64],
    g: NDArray[np.float64],
    radius: float,
    threshold: float,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.bool_],
    NDArray[np.int64],
    NDArray[np.float64],
]:
    """:func:`prob_within_disk_and_eigvals` past its checks, with the compiled bookkeeping
    (:func:`_rows_kernel`), and :func:`sd_at_most`'s decision from ``eigh``'s eigenvalues.

    The numpy path's calls on the arrays that decide the bits stay numpy's, on arrays of the
    same shapes: ``eigh`` of the symmetrised covariances, the clip of the eigenvalues at 0
    (``np.maximum(x, 0.0)``, which is what ``np.clip(x, 0.0, None)`` calls), ``exp`` of each
    ``(k, R)`` exponent array (contiguous, as before), the mean over the rays
    (``np.add.reduce`` over them divided by their number: ``mean``'s two operations) and the
    clip to ``[0, 1]`` (``ndarray.clip``, which ``np.clip`` calls).

    Parameters
    ----------
    kernels : tuple
        :func:`_rows_kernel`.
    m : (n, 2) ndarray
        Means.
    c : (n, 2, 2) ndarray
        Covariances.
    g : (n, 2) ndarray
        Centres (a broadcast view is fine).
    radius : float
    threshold : float
        :func:`sd_at_most`'s threshold (NaN: not wanted, every row undecided).

    Returns
    -------
    out : (n,) ndarray
        The probabilities.
    eigvals : (n, 2) ndarray
        ``eigh``'s eigenvalues of the symmetrised covariances.
    sharp : (n,) bool ndarray
        ``sd <= threshold`` where the eigenvalues decide it (False elsewhere).
    undecided : (u,) int64 ndarray
        The rows whose sharp test ``eigvalsh`` must decide, ascending.
    sym : (n, 2, 2) ndarray
        The symmetrised covariances.
    """
    rows_kernel, ray_kernel, sym_kernel = kernels
    n, nr = c.shape[0], _RAYS.shape[1]
    sym = np.empty((n, 2, 2))
    sym_kernel(c, sym)
    eigvals, vecs = np.linalg.eigh(sym)
    vals = np.maximum(eigvals, 0.0)
    out = np.empty(n)
    sharp = np.empty(n, dtype=np.bool_)
    rows = np.empty((2, n), dtype=np.int64)
    radius2 = radius**2
    k, u = rows_kernel(
        vals, eigvals, m, g, radius, radius2, SURE_SD, POINT_MASS_VAR,
        threshold * (1.0 - SD_MARGIN), threshold * (1.0 + SD_MARGIN), out, sharp, rows,
    )  # fmt: skip
    if k:
        exps = np.empty((2, k, nr))
        hit = np.empty((k, nr), dtype=np.bool_)
        ray_kernel(vecs, vals, m, g, _RAYS, radius2, rows[0, :k], exps, hit)
        mass = np.where(hit, np.exp(exps[0]) - np.exp(exps[1]), 0.0)
        out[rows[0, :k]] = (np.add.reduce(mass, axis=1) / nr).clip(0.0, 1.0)
    return out, eigvals, sharp, rows[1, :u], sym


def prob_within_disk_and_sharp(
    mean: NDArray[np.float64],
    cov: NDArray[np.float64],
    centre: NDArray[np.float64],
    radius: float,
    threshold: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``prob_within_disk_and_eigvals(mean, cov, centre, radius)[0]`` and
    ``sd_at_most(cov, threshold, eigvals)`` from its eigenvalues, with the same bits: the
    controller's per-step call (one decomposition, no conversions of arrays it trusts).

    Parameters
    ----------
    mean : (n, 2) float64 ndarray
    cov : (n, 2, 2) float64 ndarray
    centre : (n, 2) float64 ndarray
        One centre per row (other shapes or dtypes take the general path).
    radius : float
        ``> 0``.
    threshold : float
        The sd threshold of :func:`sd_at_most`.

    Returns
    -------
    prob : (n,) ndarray
        :func:`prob_within_disk`.
    sharp : (n,) bool ndarray
        :func:`sd_at_most`.
    """
    rows = _rows_kernel()
    n = mean.shape[0] if isinstance(mean, np.ndarray) and mean.ndim == 2 else -1
    if (
        rows is None
        or not (isinstance(cov, np.ndarray) and isinstance(centre, np.ndarray))
        or mean.shape != (n, 2)
        or cov.shape != (n, 2, 2)
        or centre.shape != (n, 2)
        or not (mean.dtype == cov.dtype == centre.dtype == np.float64)
        or not (math.isfinite(radius) and radius > 0)
    ):
        prob, eigvals = prob_within_disk_and_eigvals(mean, cov, centre, radius)
        return prob, sd_at_most(cov, threshold, eigvals)
    out, _, sharp, undecided, sym = _compiled_rows(rows, mean, cov, centre, radius, threshold)
    if len(undecided):
        sharp[undecided] = _sd_by_eigvalsh(sym[undecided], threshold)
    return out, sharp


def _sd_by_eigvalsh(sym: NDArray[np.float64], threshold: float) -> NDArray[np.bool_]:
    """``sqrt(max(eigvalsh(sym))) <= threshold`` row by row (:func:`sd_at_most`'s rows that
    ``eigh``'s eigenvalues leave undecided).

    Parameters
    ----------
    sym : (k, 2, 2) ndarray
        Symmetrised covariances (``0.5 (C + Cᵀ)``).
    threshold : float

    Returns
    -------
    (k,) bool ndarray
    """
    return np.asarray(np.sqrt(np.max(np.linalg.eigvalsh(sym), 1)) <= threshold)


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
        out[undecided] = _sd_by_eigvalsh(0.5 * (cu + np.swapaxes(cu, 1, 2)), threshold)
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
