"""Resampling schemes (docs/MODEL.md §5.4; Douc, Cappé, Moulines 2005), all O(N), batched.

Every scheme is split into a *draw* (the random numbers one filter needs, a fixed-size block
from its own generator) and a vectorised *kernel* that turns normalised weights and those
numbers into offspring counts, then indices. The kernels use only element-wise operations
and reductions along the particle axis, so a row of a ``(B, N)`` batch gives bit for bit
the same indices as the same row resampled alone.

RNG contract (bit for bit)
--------------------------
``resample(weights, rng, scheme)`` with ``weights`` of shape ``(N,)`` or ``(B, N)``:

* ``rng`` a sequence of ``B`` generators: row ``b`` draws only from ``rng[b]``, exactly the
  block the 1-D call ``resample(weights[b], rng[b])`` would draw; results equal row by row.
* ``rng`` one generator: the rows draw their blocks in row order from it (one ``(B, k)``
  block), which equals calling the 1-D function row by row with that same generator.

Draws per call and row: systematic 1 uniform; stratified ``N`` uniforms; residual ``N``
uniforms (its residual part is stratified over the ``R = N − Σ⌊N w⌋`` remaining slots);
multinomial ``N + 1`` standard exponentials (sorted uniforms by normalised exponential
spacings, O(N), no sort).

Indices come out sorted (particle ``i`` repeated ``n_i`` times): after resampling the
particles are exchangeable, so order carries no information.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "RESAMPLERS",
    "Resampler",
    "counts_to_indices",
    "get_resampler",
    "multinomial",
    "resample",
    "residual",
    "stratified",
    "systematic",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
RngLike = np.random.Generator | Sequence[np.random.Generator]


def _normalised_cumsum(w: FloatArray) -> FloatArray:
    c = np.cumsum(w, axis=-1)
    c /= c[..., -1:]
    return c


def _systematic_counts(w: FloatArray, u: FloatArray) -> IntArray:
    # U_j = (u + j)/N; #{j : U_j < W_i} = ceil(N W_i − u) clipped to [0, N]
    n = w.shape[-1]
    cw = _normalised_cumsum(w)
    c = np.clip(np.ceil(cw * n - u), 0, n).astype(np.int64)
    c[..., -1] = n
    return np.diff(c, axis=-1, prepend=0)


def _stratified_cum(cw: FloatArray, u: FloatArray, m: NDArray[np.integer] | int) -> IntArray:
    # U_j = (j + u_j)/m for j < m; #{j : U_j < W_i} = k + [u_k < m W_i − k], k = ⌊m W_i⌋
    mm = np.asarray(m, dtype=np.int64)
    if mm.ndim:
        mm = mm[..., None]
    x = cw * mm
    k = np.clip(np.floor(x).astype(np.int64), 0, mm - 1)
    extra = np.take_along_axis(u, k, axis=-1) < (x - k)
    return k + extra


def _stratified_counts(w: FloatArray, u: FloatArray) -> IntArray:
    n = w.shape[-1]
    c = _stratified_cum(_normalised_cumsum(w), u, n)
    c[..., -1] = n
    return np.diff(c, axis=-1, prepend=0)


def _residual_counts(w: FloatArray, u: FloatArray) -> IntArray:
    n = w.shape[-1]
    wn = w / np.sum(w, axis=-1, keepdims=True)
    nw = n * wn
    det = np.floor(nw).astype(np.int64)
    rem = n - np.sum(det, axis=-1)  # (...,) slots left, 0 <= rem < n (up to round-off)
    res = nw - det
    total = np.sum(res, axis=-1, keepdims=True)
    safe = np.where(total > 0, total, 1.0)
    cres = np.cumsum(res, axis=-1) / safe
    cres[..., -1] = 1.0
    c = _stratified_cum(cres, u, np.maximum(rem, 1))
    c = np.where((rem > 0)[..., None], c, 0)
    c[..., -1] = rem
    return det + np.diff(c, axis=-1, prepend=0)


def _multinomial_counts(w: FloatArray, e: FloatArray) -> IntArray:
    n = w.shape[-1]
    s = np.cumsum(e, axis=-1)
    sorted_u = s[..., :n] / s[..., n : n + 1]  # order statistics of N uniforms
    cw = _normalised_cumsum(w)
    if w.ndim == 1:
        c = np.searchsorted(sorted_u, cw, side="left").astype(np.int64)
    else:
        flat_u = sorted_u.reshape(-1, n)
        flat_w = cw.reshape(-1, n)
        c = np.empty(flat_w.shape, dtype=np.int64)
        for b in range(flat_w.shape[0]):
            c[b] = np.searchsorted(flat_u[b], flat_w[b], side="left")
        c = c.reshape(w.shape)
    c[..., -1] = n
    return np.diff(c, axis=-1, prepend=0)


@dataclass(frozen=True)
class Resampler:
    """A resampling scheme: its per-filter draw and its vectorised counts kernel.

    Attributes
    ----------
    name : str
    draw : callable ``(rng, n) -> (k,) ndarray``
        The random numbers one filter of ``n`` particles needs.
    counts : callable ``(weights (..., N), draws (..., k)) -> (..., N) int``
        Offspring counts; each row sums to ``N``.
    """

    name: str
    draw: Callable[[np.random.Generator, int], FloatArray]
    draw_block: Callable[[np.random.Generator, int, int], FloatArray]
    counts: Callable[[FloatArray, FloatArray], IntArray]

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # a built-in scheme pickles by name (its draws are lambdas); others field by field
        if RESAMPLERS.get(self.name) is self:
            return (get_resampler, (self.name,))
        return (Resampler, (self.name, self.draw, self.draw_block, self.counts))

    def draws(self, rng: RngLike, n: int, batch: int | None) -> FloatArray:
        """The draws for ``batch`` filters (None: one, unbatched), per the RNG contract."""
        if batch is None:
            if not isinstance(rng, np.random.Generator):
                raise TypeError("an unbatched resample takes one numpy Generator")
            return self.draw(rng, n)
        if isinstance(rng, np.random.Generator):
            return self.draw_block(rng, batch, n)
        if len(rng) != batch:
            raise ValueError(f"need one generator per row: {batch} rows, got {len(rng)}")
        return np.stack([self.draw(g, n) for g in rng])


RESAMPLERS: dict[str, Resampler] = {
    "systematic": Resampler(
        "systematic",
        lambda g, n: g.random(1),
        lambda g, b, n: g.random((b, 1)),
        _systematic_counts,
    ),
    "stratified": Resampler(
        "stratified",
        lambda g, n: g.random(n),
        lambda g, b, n: g.random((b, n)),
        _stratified_counts,
    ),
    "residual": Resampler(
        "residual",
        lambda g, n: g.random(n),
        lambda g, b, n: g.random((b, n)),
        _residual_counts,
    ),
    "multinomial": Resampler(
        "multinomial",
        lambda g, n: g.standard_exponential(n + 1),
        lambda g, b, n: g.standard_exponential((b, n + 1)),
        _multinomial_counts,
    ),
}


def get_resampler(name: str) -> Resampler:
    """Look a scheme up by name; ``ValueError`` lists the valid names."""
    try:
        return RESAMPLERS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown resampling scheme {name!r}; choose one of {sorted(RESAMPLERS)}"
        ) from None


def counts_to_indices(counts: NDArray[np.integer]) -> IntArray:
    """Offspring counts ``(..., N)`` (rows summing to N) to ancestor indices ``(..., N)``."""
    c = np.asarray(counts)
    n = c.shape[-1]
    base = np.broadcast_to(np.arange(n), c.shape).ravel()
    return np.repeat(base, c.ravel()).reshape(c.shape).astype(np.int64)


def resample(weights: NDArray[np.floating], rng: RngLike, scheme: str = "systematic") -> IntArray:
    """Ancestor indices for normalised (or unnormalised, non-negative) weights.

    Parameters
    ----------
    weights : (N,) or (B, N) array_like
        Non-negative, each row with a positive sum.
    rng : Generator or sequence of B Generators
        See the module's RNG contract.
    scheme : str
        ``systematic`` (default), ``stratified``, ``residual`` or ``multinomial``.

    Returns
    -------
    (N,) or (B, N) int64 ndarray
        Sorted ancestor indices.

    Examples
    --------
    >>> resample(np.array([0.0, 1.0, 0.0]), np.random.default_rng(0)).tolist()
    [1, 1, 1]
    """
    r = get_resampler(scheme)
    w = np.asarray(weights, dtype=float)
    if w.ndim not in (1, 2) or w.shape[-1] < 1:
        raise ValueError(f"weights must have shape (N,) or (B, N), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(np.sum(w, axis=-1) <= 0):
        raise ValueError("weights must be finite, >= 0 and have a positive sum per row")
    draws = r.draws(rng, w.shape[-1], None if w.ndim == 1 else w.shape[0])
    return counts_to_indices(r.counts(w, draws))


def _scheme(name: str) -> Callable[[NDArray[np.floating], RngLike], IntArray]:
    def fn(weights: NDArray[np.floating], rng: RngLike) -> IntArray:
        return resample(weights, rng, name)

    fn.__name__ = name
    fn.__doc__ = f"``{name}`` resampling: ``resample(weights, rng, {name!r})``."
    return fn


systematic = _scheme("systematic")
stratified = _scheme("stratified")
residual = _scheme("residual")
multinomial = _scheme("multinomial")
