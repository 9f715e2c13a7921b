"""Compiled (numba) kernels of the particle filter.

Imported lazily, only when a ``backend="numba"`` (or ``"auto"`` with numba installed) object
is built: ``import estimators`` never imports numba. The pure-numpy code in
:mod:`estimators.particle` stays the reference; the kernels do
the same arithmetic on the same random draws and agree with it to ~1e-12 (tests). The draws
are the same because they come from the same ``Generator`` objects with the same algorithm:
:func:`draw_normals` and :func:`draw_uniforms` call numba's implementation of
``Generator.standard_normal`` / ``Generator.random`` (numpy's ziggurat, on the generator's
own bit generator), bit-identical to numpy's calls and ~3× faster than them.

Bit-for-bit batching still holds: each kernel runs the same code on each row ``b`` of a
``(B, 3, N)`` batch, with no dependence on ``B``.

* :func:`propose` is the proposal + importance weight, element-wise and in the same
  operation order as the numpy path (compiled without fast-math), so its particles and
  log-weights are **bit-identical** to numpy's.
* :func:`moments` normalises the weights and forms ESS, mean and covariance. It is compiled
  with ``reassoc`` (vectorised sums, a different summation order from numpy's pairwise sums:
  agreement ~1e-15 relative) and computes the circular mean exactly as
  ``ref + atan2(Σ w sin δ, Σ w cos δ)``, ``δ = wrap(θ − ref)``, ``ref`` the heading of the
  heaviest particle — an identity of the circular mean ``atan2(Σ w sin θ, Σ w cos θ)``, not
  an approximation. ``sin δ``/``cos δ`` come from their Taylor series to degree 27/28,
  valid on the whole circle ``|δ| ≤ π`` (truncation < 3e-17 absolute; tested against
  ``math.sin``/``math.cos``), which vectorises where ``libm`` calls do not (~10× faster).
* :func:`resample_systematic` computes the systematic offspring exactly as
  :func:`estimators.resampling._systematic_counts` (sequential cumulative sum, same
  rounding) and gathers the particles in one pass.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from parts_env.geometry import wrap_angle_scalar

try:
    from numba import njit
except ImportError:  # importable without numba (doctest collection); never selected then

    def njit(*args: Any, **kwargs: Any) -> Any:  # type: ignore[no-redef]
        if args and callable(args[0]):
            return args[0]
        return lambda fn: fn


__all__ = [
    "compile_seconds",
    "draw_normals",
    "draw_uniforms",
    "generator_list",
    "moments",
    "propose",
    "resample_systematic",
    "step",
]

_FAST = {"reassoc", "contract"}

# Taylor coefficients on the whole circle: sin δ = δ Σ_k S[k] u^k (k ≤ 13), cos δ = Σ_k C[k] u^k
# (k ≤ 14), u = δ², |δ| ≤ π; truncation < π²⁹/29! ≈ 3e-17 and π³⁰/30! ≈ 3e-18 (absolute).
SIN_COEFS = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(14))
COS_COEFS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(15))
(S0, S1, S2, S3, S4, S5, S6, S7, S8, S9, S10, S11, S12, S13) = SIN_COEFS
(C0, C1, C2, C3, C4, C5, C6, C7, C8, C9, C10, C11, C12, C13, C14) = COS_COEFS


#: parts_env.geometry.wrap_angle, bit for bit: its float form ``wrap_angle_scalar`` compiled
#: (numba's float ``%`` is Python's, as numpy's ``mod``).
_wrap = njit(cache=True, inline="always")(wrap_angle_scalar)


@njit(cache=True, inline="always")
def _unpack3(m: Any) -> tuple[float, ...]:
    return (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2])


@njit(cache=True, inline="always")
def _quadratic_terms(prec: Any) -> tuple[float, ...]:
    """``P⁻¹``'s coefficients of ``rᵀ P⁻¹ r``: the diagonal, then twice the off-diagonal."""
    return (
        prec[0, 0], prec[1, 1], prec[2, 2], 2.0 * prec[0, 1], 2.0 * prec[0, 2], 2.0 * prec[1, 2]
    )  # fmt: skip


@njit(cache=True, inline="always")
def _residual(
    z0: float, z1: float, z2: float, x0: float, x1: float, x2: float
) -> tuple[float, float, float]:
    """The reading's residual ``z − x``, heading wrapped."""
    return z0 - x0, z1 - x1, _wrap(z2 - x2)


@njit(cache=True, inline="always")
def _quadratic(pt: Any, r0: float, r1: float, r2: float) -> float:
    """``rᵀ P⁻¹ r`` from :func:`_quadratic_terms`' coefficients ``pt`` (``quad_form``'s
    order: the diagonal terms, then the cross terms)."""
    p00, p11, p22, p01, p02, p12 = pt
    q = p00 * r0 * r0 + p11 * r1 * r1 + p22 * r2 * r2
    return q + p01 * r0 * r1 + p02 * r0 * r2 + p12 * r1 * r2


@njit(cache=True, inline="always")
def _store(
    b: int, i: int, y0: float, y1: float, y2: float, q: float, log_norm: float, logw: Any,
    x_out: Any, lw_out: Any, q_out: Any,
) -> None:  # fmt: skip
    """Particle ``i`` of row ``b``: its pose (heading wrapped), ``q`` and its log-weight."""
    x_out[b, 0, i] = y0
    x_out[b, 1, i] = y1
    x_out[b, 2, i] = _wrap(y2)
    q_out[b, i] = q
    lw_out[b, i] = logw[b, i] + (log_norm - 0.5 * q)


@njit(cache=True, inline="always")
def _start_row(b: int, x: Any, f: Any, d: Any, use_f: bool, x_out: Any) -> None:
    """``x_out[b] =`` the propagated particles ``f[b]``, or ``x[b] + d[b]``."""
    n = x.shape[2]
    if use_f:
        for j in range(3):
            for i in range(n):
                x_out[b, j, i] = f[b, j, i]
    else:
        for j in range(3):
            dj = d[b, j]
            for i in range(n):
                x_out[b, j, i] = x[b, j, i] + dj


@njit(cache=True, inline="always")
def _optimal_row(
    b: int, z: Any, eps: Any, gain: Any, chol: Any, prec: Any, log_norm: float, logw: Any,
    x_out: Any, lw_out: Any, q_out: Any,
) -> None:  # fmt: skip
    """The optimal importance density: ``y = f + K (z − f) + L ε``, weighted by
    ``N(z; f, P)`` (``q = rᵀ P⁻¹ r``, ``r = z − f``)."""
    n = x_out.shape[2]
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = _unpack3(gain)
    l00, l01, l02, l10, l11, l12, l20, l21, l22 = _unpack3(chol)
    pt = _quadratic_terms(prec)
    z0, z1, z2 = z[b, 0], z[b, 1], z[b, 2]
    for i in range(n):
        f0, f1, f2 = x_out[b, 0, i], x_out[b, 1, i], x_out[b, 2, i]
        e0, e1, e2 = eps[b, 0, i], eps[b, 1, i], eps[b, 2, i]
        r0, r1, r2 = _residual(z0, z1, z2, f0, f1, f2)
        y0 = ((g00 * r0 + g01 * r1 + g02 * r2) + f0) + (l00 * e0 + l01 * e1 + l02 * e2)
        y1 = ((g10 * r0 + g11 * r1 + g12 * r2) + f1) + (l10 * e0 + l11 * e1 + l12 * e2)
        y2 = ((g20 * r0 + g21 * r1 + g22 * r2) + f2) + (l20 * e0 + l21 * e1 + l22 * e2)
        q = _quadratic(pt, r0, r1, r2)
        _store(b, i, y0, y1, y2, q, log_norm, logw, x_out, lw_out, q_out)


@njit(cache=True, inline="always")
def _prior_row(
    b: int, z: Any, eps: Any, chol: Any, prec: Any, log_norm: float, logw: Any,
    x_out: Any, lw_out: Any, q_out: Any,
) -> None:  # fmt: skip
    """The prior as proposal (SIR): ``y = f + L ε``, weighted by ``N(z; y, R)``."""
    n = x_out.shape[2]
    l00, l01, l02, l10, l11, l12, l20, l21, l22 = _unpack3(chol)
    pt = _quadratic_terms(prec)
    z0, z1, z2 = z[b, 0], z[b, 1], z[b, 2]
    for i in range(n):
        f0, f1, f2 = x_out[b, 0, i], x_out[b, 1, i], x_out[b, 2, i]
        e0, e1, e2 = eps[b, 0, i], eps[b, 1, i], eps[b, 2, i]
        y0 = (l00 * e0 + l01 * e1 + l02 * e2) + f0
        y1 = (l10 * e0 + l11 * e1 + l12 * e2) + f1
        y2 = (l20 * e0 + l21 * e1 + l22 * e2) + f2
        r0, r1, r2 = _residual(z0, z1, z2, y0, y1, y2)
        q = _quadratic(pt, r0, r1, r2)
        _store(b, i, y0, y1, y2, q, log_norm, logw, x_out, lw_out, q_out)


@njit(cache=True)
def _propose_row(
    b: int,
    x: Any,
    f: Any,
    d: Any,
    use_f: bool,
    z: Any,
    eps: Any,
    optimal: bool,
    diag: bool,
    gain: Any,
    chol: Any,
    prec: Any,
    log_norm: float,
    logw: Any,
    x_out: Any,
    lw_out: Any,
    q_out: Any,
    mx_out: Any,
    kmax_out: Any,
    qmin_out: Any,
) -> None:
    """Row ``b`` of :func:`propose`.

    Branch-free inner loops (so they vectorise): ``f`` is first written into ``x_out``, then
    each case's loop reads and overwrites it. The full 3×3 forms equal numpy's diagonal
    shortcuts bit for bit (the extra terms add exact zeros), so ``diag`` is not needed.
    """
    _start_row(b, x, f, d, use_f, x_out)
    if optimal:
        _optimal_row(b, z, eps, gain, chol, prec, log_norm, logw, x_out, lw_out, q_out)
    else:
        _prior_row(b, z, eps, chol, prec, log_norm, logw, x_out, lw_out, q_out)
    mx = -np.inf
    km = 0
    qm = np.inf
    for i in range(x.shape[2]):
        v = lw_out[b, i]
        if v > mx:
            mx = v
            km = i
        qm = min(qm, q_out[b, i])
    mx_out[b] = mx
    kmax_out[b] = km
    qmin_out[b] = qm


@njit(cache=True)
def propose(
    x: Any,
    f: Any,
    d: Any,
    use_f: bool,
    z: Any,
    eps: Any,
    optimal: bool,
    diag: bool,
    gain: Any,
    chol: Any,
    prec: Any,
    log_norm: float,
    logw: Any,
    x_out: Any,
    lw_out: Any,
    q_out: Any,
    mx_out: Any,
    kmax_out: Any,
    qmin_out: Any,
) -> None:
    """Propose, wrap, weight (Gaussian noise); per-row max / argmax of the log-weights and
    minimum squared Mahalanobis distance.

    ``f`` (B, 3, N) is used when ``use_f`` (closed-loop model), else ``x + d[:, :, None]``.
    Operation order equals :class:`estimators.particle.OptimalGaussianProposal` /
    :class:`~estimators.particle.BootstrapProposal` with ``quad_form`` and ``mat_apply``.
    """
    for b in range(x.shape[0]):
        _propose_row(
            b,
            x,
            f,
            d,
            use_f,
            z,
            eps,
            optimal,
            diag,
            gain,
            chol,
            prec,
            log_norm,
            logw,
            x_out,
            lw_out,
            q_out,
            mx_out,
            kmax_out,
            qmin_out,
        )


@njit(cache=True, fastmath=_FAST)
def _row_sums(w: Any, x: Any, b: int, n: int, ref: float) -> tuple[float, ...]:
    ss = 0.0
    sx = 0.0
    sy = 0.0
    sn = 0.0
    cs = 0.0
    # positions relative to the first particle: a cloud far from the origin (a reading of
    # 1e300) keeps exact deviations, so its covariance does not overflow
    rx = x[b, 0, 0]
    ry = x[b, 1, 0]
    for i in range(n):
        wi = w[b, i]
        ss += wi * wi
        sx += wi * (x[b, 0, i] - rx)
        sy += wi * (x[b, 1, i] - ry)
        dl = _wrap(x[b, 2, i] - ref)
        u = dl * dl
        sp = S12 + u * S13
        sp = S11 + u * sp
        sp = S10 + u * sp
        sp = S9 + u * sp
        sp = S8 + u * sp
        sp = S7 + u * sp
        sp = S6 + u * sp
        sp = S5 + u * sp
        sp = S4 + u * sp
        sp = S3 + u * sp
        sp = S2 + u * sp
        sp = S1 + u * sp
        sp = S0 + u * sp
        cp = C13 + u * C14
        cp = C12 + u * cp
        cp = C11 + u * cp
        cp = C10 + u * cp
        cp = C9 + u * cp
        cp = C8 + u * cp
        cp = C7 + u * cp
        cp = C6 + u * cp
        cp = C5 + u * cp
        cp = C4 + u * cp
        cp = C3 + u * cp
        cp = C2 + u * cp
        cp = C1 + u * cp
        cp = C0 + u * cp
        sn += wi * (dl * sp)
        cs += wi * cp
    return ss, rx + sx, ry + sy, sn, cs


@njit(cache=True, fastmath=_FAST)
def _row_sum(w: Any, b: int, n: int) -> float:
    s = 0.0
    for i in range(n):
        s += w[b, i]
    return s


@njit(cache=True, fastmath=_FAST)
def _row_cov(w: Any, x: Any, b: int, n: int, m0: float, m1: float, m2: float) -> tuple[float, ...]:
    c00 = 0.0
    c01 = 0.0
    c02 = 0.0
    c11 = 0.0
    c12 = 0.0
    c22 = 0.0
    for i in range(n):
        wi = w[b, i]
        a0 = x[b, 0, i] - m0
        a1 = x[b, 1, i] - m1
        a2 = _wrap(x[b, 2, i] - m2)
        v0 = wi * a0
        v1 = wi * a1
        v2 = wi * a2
        c00 += v0 * a0
        c01 += v0 * a1
        c02 += v0 * a2
        c11 += v1 * a1
        c12 += v1 * a2
        c22 += v2 * a2
    return c00, c01, c02, c11, c12, c22


@njit(cache=True)
def _row_normalise(w: Any, lw: Any, b: int, n: int, s: float, ls: float) -> None:
    for i in range(n):
        w[b, i] = w[b, i] / s
        lw[b, i] -= ls


@njit(cache=True)
def _moments_row(
    b: int, x: Any, w: Any, lw: Any, mx: Any, kmax: Any, mean_out: Any, cov_out: Any, ess_out: Any
) -> None:
    n = x.shape[2]
    s = _row_sum(w, b, n)
    ls = math.log(s) + mx[b]
    _row_normalise(w, lw, b, n, s, ls)
    ref = x[b, 2, kmax[b]]
    ss, sx, sy, sn, cs = _row_sums(w, x, b, n, ref)
    m2 = _wrap(ref + math.atan2(sn, cs))
    mean_out[b, 0] = sx
    mean_out[b, 1] = sy
    mean_out[b, 2] = m2
    ess_out[b] = 1.0 / ss
    c00, c01, c02, c11, c12, c22 = _row_cov(w, x, b, n, sx, sy, m2)
    cov_out[b, 0, 0] = c00
    cov_out[b, 0, 1] = c01
    cov_out[b, 0, 2] = c02
    cov_out[b, 1, 0] = c01
    cov_out[b, 1, 1] = c11
    cov_out[b, 1, 2] = c12
    cov_out[b, 2, 0] = c02
    cov_out[b, 2, 1] = c12
    cov_out[b, 2, 2] = c22


@njit(cache=True)
def moments(
    x: Any,
    w: Any,
    lw: Any,
    mx: Any,
    kmax: Any,
    rows: Any,
    mean_out: Any,
    cov_out: Any,
    ess_out: Any,
) -> None:
    """For the rows ``rows[b]``: normalise ``w = exp(lw − mx)`` in place, update ``lw`` to the
    normalised log-weights, and write ESS, the weighted mean (circular for the heading) and
    covariance."""
    for b in range(x.shape[0]):
        if rows[b]:
            _moments_row(b, x, w, lw, mx, kmax, mean_out, cov_out, ess_out)


@njit(cache=True)
def _exp_row(w: Any, lw: Any, b: int, n: int, m: float) -> None:
    for i in range(n):
        w[b, i] = math.exp(lw[b, i] - m)


@njit(cache=True)
def step(
    x: Any,
    f: Any,
    d: Any,
    use_f: bool,
    z: Any,
    eps: Any,
    optimal: bool,
    diag: bool,
    gain: Any,
    chol: Any,
    prec: Any,
    log_norm: float,
    rec2: float,
    logw: Any,
    x_out: Any,
    lw_out: Any,
    q_out: Any,
    w_out: Any,
    mx_out: Any,
    kmax_out: Any,
    qmin_out: Any,
    lost_out: Any,
    mean_out: Any,
    cov_out: Any,
    ess_out: Any,
) -> int:
    """:func:`propose`, lost-track test, ``w = exp(lw − mx)`` (``math.exp``) and
    :func:`moments` in one call (small ``N``, where call overhead dominates); returns the
    number of lost rows, whose moments are left to the caller (recovery)."""
    n = x.shape[2]
    n_lost = 0
    for b in range(x.shape[0]):
        _propose_row(
            b, x, f, d, use_f, z, eps, optimal, diag, gain, chol, prec, log_norm, logw, x_out,
            lw_out, q_out, mx_out, kmax_out, qmin_out,
        )  # fmt: skip
        m = mx_out[b]
        lost = not (math.isfinite(m) and qmin_out[b] <= rec2)
        lost_out[b] = lost
        if lost:
            n_lost += 1
            continue
        _exp_row(w_out, lw_out, b, n, m)
        _moments_row(b, x_out, w_out, lw_out, mx_out, kmax_out, mean_out, cov_out, ess_out)
    return n_lost


@njit(cache=True)
def resample_systematic(x: Any, w: Any, u: Any, which: Any, out: Any, marks: Any) -> None:
    """Rows with ``which[b]`` get systematic offspring of ``x[b]`` (uniform ``u[b]``), the
    others a copy of ``x[b]``; indices sorted as :func:`counts_to_indices` gives them.

    Branch-free: the cumulative offspring ``c_i`` of particle ``i < N−1`` is counted into
    ``marks`` (``N + 1`` int64 scratch); slot ``m``'s ancestor is ``#{i : c_i ≤ m}``.
    """
    bsz, _, n = x.shape
    fn = float(n)
    for b in range(bsz):
        if not which[b]:
            for j in range(3):
                for i in range(n):
                    out[b, j, i] = x[b, j, i]
            continue
        total = 0.0
        for i in range(n):
            total += w[b, i]
        for i in range(n + 1):
            marks[i] = 0
        ub = u[b]
        acc = 0.0
        for i in range(n - 1):
            acc += w[b, i]
            c = np.ceil((acc / total) * fn - ub)  # as _systematic_counts: cumsum / last
            c = min(max(c, 0.0), fn)
            marks[int(c)] += 1
        s = 0
        for m in range(n):
            s += marks[m]
            out[b, 0, m] = x[b, 0, s]
            out[b, 1, m] = x[b, 1, s]
            out[b, 2, m] = x[b, 2, s]


_COMPILE_SECONDS: float | None = None


def generator_list(rngs: Any) -> Any:
    """The generators as a ``numba.typed.List``, to pass to :func:`draw_normals`.

    Build it once per filter reset: numba unboxes a ``Generator`` through ``ctypes`` (~8 µs
    each), once when it is appended here instead of at every kernel call. The list holds
    references to the same Python objects, so a draw in a kernel advances the generator's
    state exactly as the same draw from numpy would.
    """
    from numba.typed import List

    lst = List()
    for g in rngs:
        lst.append(g)
    return lst


@njit(cache=True)
def draw_normals(gens: Any, out: Any) -> None:
    """``out[b] = gens[b].standard_normal(out[b].shape)`` for each row ``b`` of ``out``
    ``(B, 3, N)``, in C order.

    numba's ``Generator.standard_normal`` is numpy's 256-step ziggurat on the same bit
    generator, so the draws and the generators' states afterwards are bit-identical to
    ``gens[b].standard_normal(out=out[b])`` (tested for every numpy bit generator), at ~3×
    numpy's speed (no per-call dispatch and no per-value function-pointer indirection in the
    fill loop). Not thread-safe with respect to the generator: numpy's per-generator lock is
    not taken (a filter owns its generators).
    """
    for b in range(out.shape[0]):
        g = gens[b]
        for j in range(out.shape[1]):
            for i in range(out.shape[2]):
                out[b, j, i] = g.standard_normal()


@njit(cache=True)
def draw_uniforms(gens: Any, rows: Any, out: Any) -> None:
    """``out[b] = gens[b].random()`` for ``b`` in ``rows`` (the systematic and stratified
    resamplers' draw; bit-identical to numpy's)."""
    for b in rows:
        out[b] = gens[b].random()


def compile_seconds() -> float:
    """Compile (or load from the on-disk cache) every kernel once; returns the seconds the
    first call took in this process (0 on later calls)."""
    global _COMPILE_SECONDS
    if _COMPILE_SECONDS is not None:
        return 0.0
    t0 = time.perf_counter()
    b, n = 1, 4
    x = np.zeros((b, 3, n))
    eye = np.eye(3)
    lw = np.zeros((b, n))
    w = np.ones((b, n))
    mx = np.zeros(b)
    km = np.zeros(b, np.int64)
    for opt in (True, False):
        propose(
            x, x, np.zeros((b, 3)), False, np.zeros((b, 3)), x, opt, True, eye, eye, eye, 0.0,
            lw, np.empty_like(x), np.empty_like(lw), np.empty_like(lw), np.empty(b),
            np.empty(b, np.int64), np.empty(b),
        )  # fmt: skip
    mean, cov, ess = np.empty((b, 3)), np.empty((b, 3, 3)), np.empty(b)
    moments(x, w, lw, mx, km, np.ones(b, np.bool_), mean, cov, ess)
    for opt in (True, False):
        step(
            x, x, np.zeros((b, 3)), False, np.zeros((b, 3)), x, opt, True, eye, eye, eye, 0.0,
            1.0, lw, np.empty_like(x), np.empty_like(lw), np.empty_like(lw), np.empty_like(lw),
            np.empty(b), np.empty(b, np.int64), np.empty(b), np.empty(b, np.bool_), mean, cov,
            ess,
        )  # fmt: skip
    resample_systematic(
        x, w, np.zeros(b), np.ones(b, np.bool_), np.empty_like(x), np.empty(n + 1, np.int64)
    )
    gens = generator_list([np.random.default_rng(0)])
    draw_normals(gens, np.empty((1, 3, 1)))
    draw_uniforms(gens, np.zeros(1, np.intp), np.empty(1))
    _COMPILE_SECONDS = time.perf_counter() - t0
    return _COMPILE_SECONDS
