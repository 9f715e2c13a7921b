"""Posterior Cramér–Rao lower bounds along a true trajectory (seed §6, docs/MODEL.md §6).

Three recursions on the Fisher information ``J_k`` of the state ``x_k`` (dimension ``d``),
all for the measurement model ``z_k = H x_k + ν_k``, ``ν_k ~ N(0, R)`` (``H = I`` unless
given) and the transition ``x_{k+1} = f(x_k) + η_k``, ``η_k ~ N(0, Q)``:

* :func:`posterior_crlb` — the full bound of Tichavský, Muravchik and Nehorai (1998) for
  additive Gaussian noise along one true trajectory (the expectations dropped),
  ``J_{k+1} = (Q + F_k J_k⁻¹ F_kᵀ)⁻¹ + Hᵀ R⁻¹ H``, ``J_0 = Hᵀ R⁻¹ H`` (the prior
  ``N(z_0, R)``). For ``F = I`` it is the Kalman filter's posterior information.
* :func:`seed_crlb` — the seed's eq. 10, process noise dropped,
  ``J_{k+1} = F_k⁻ᵀ J_k F_k⁻¹ + Hᵀ R⁻¹ H``. It needs ``F_k`` invertible and decays towards
  0 along a contracting flow, where it stops being a bound (docs/MODEL.md §6.3, §6.5).
* :func:`tichavsky_general` — the general form ``J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12``
  with caller-supplied (e.g. Monte-Carlo) expectations; :func:`tichavsky_terms` builds them
  from sampled Jacobians.

:func:`crlb_position` turns ``J`` into the position bound of eq. 12 and :func:`crlb_gap`
into the RMS ratio of docs/MODEL.md §7.3. Everything is pure numpy; batch over trajectories with a
Python loop or by stacking runs.

References
----------
P. Tichavský, C. H. Muravchik, A. Nehorai, "Posterior Cramér-Rao bounds for discrete-time
nonlinear filtering", IEEE Trans. Signal Processing 46(5), 1998.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "COND_MAX",
    "VAR_FLOOR",
    "SeedBound",
    "crlb_gap",
    "crlb_position",
    "ensemble_crlb",
    "floor_covariance",
    "posterior_crlb",
    "seed_crlb",
    "tichavsky_general",
    "tichavsky_terms",
]

FloatArray = NDArray[np.float64]

#: Smallest eigenvalue a noise covariance is given before it is inverted (variance units).
#: A zero ``Q`` (noise level ``none``) or a zero ``R`` is replaced by ``VAR_FLOOR · I`` in
#: its null space; with ``Q = 0`` and an invertible ``F`` the full bound then equals the
#: seed's eq. 10 to about ``VAR_FLOOR · ||J||``.
VAR_FLOOR: float = 1e-12
#: Condition number above which :func:`seed_crlb` treats ``F_k`` as singular.
COND_MAX: float = 1e12


def _sym(a: FloatArray) -> FloatArray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _square(name: str, a: ArrayLike, d: int | None = None) -> FloatArray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or (d is not None and arr.shape[0] != d):
        want = f"({d}, {d})" if d is not None else "(d, d)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr!r}")
    return arr


def _stack(name: str, a: ArrayLike) -> FloatArray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 3 or arr.shape[1] != arr.shape[2]:
        raise ValueError(f"{name} must have shape (K, d, d), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"{name} has a non-finite entry at index {bad}")
    return arr


def floor_covariance(cov: ArrayLike, floor: float = VAR_FLOOR) -> FloatArray:
    """Symmetrise a covariance and raise its eigenvalues to at least ``floor``.

    Parameters
    ----------
    cov : (d, d) array_like
        A symmetric positive semi-definite matrix.
    floor : float
        Smallest eigenvalue kept (``> 0``).

    Returns
    -------
    (d, d) ndarray
        ``V max(λ, floor) Vᵀ``; equal to ``cov`` when it is already well above the floor.

    Raises
    ------
    ValueError
        If ``cov`` has an eigenvalue below ``-1e-9 · max(1, |λ|_max)`` (not PSD).
    """
    c = _sym(_square("cov", cov))
    if floor <= 0:
        raise ValueError(f"floor must be > 0, got {floor!r}")
    lam, vec = np.linalg.eigh(c)
    scale = max(1.0, float(np.max(np.abs(lam))))
    if lam.min() < -1e-9 * scale:
        raise ValueError(f"covariance must be positive semi-definite, got eigenvalues {lam}")
    if lam.min() >= floor:
        return c
    out: FloatArray = (vec * np.maximum(lam, floor)) @ vec.T
    return _sym(out)


def _measurement_information(R: ArrayLike, H: ArrayLike | None, d: int, floor: float) -> FloatArray:
    if H is None:
        Rm = floor_covariance(_square("R", R, d), floor)
        return _sym(np.asarray(np.linalg.inv(Rm), dtype=float))
    Hm = np.asarray(H, dtype=float)
    if Hm.ndim != 2 or Hm.shape[1] != d:
        raise ValueError(f"H must have shape (m, {d}), got {Hm.shape}")
    Rm = floor_covariance(_square("R", R, Hm.shape[0]), floor)
    info: FloatArray = Hm.T @ np.linalg.solve(Rm, Hm)
    return _sym(info)


def posterior_crlb(
    F: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    J0: ArrayLike | None = None,
    *,
    H: ArrayLike | None = None,
    var_floor: float = VAR_FLOOR,
) -> FloatArray:
    """Full posterior Cramér–Rao bound (Tichavský et al. 1998) along a true trajectory.

    ``J_{k+1} = (Q + F_k J_k⁻¹ F_kᵀ)⁻¹ + Hᵀ R⁻¹ H`` (docs/MODEL.md §6.1), computed in covariance
    form: ``P_k = J_k⁻¹``, ``P⁻ = Q + F_k P_k F_kᵀ``, ``J_{k+1} = (P⁻)⁻¹ + Hᵀ R⁻¹ H``.

    Parameters
    ----------
    F : (K, d, d) array_like
        Jacobians ``F̃_k = ∂f/∂x`` at the true states ``x_0 .. x_{K-1}`` (eq. 11); identity
        for the environment's truth between contacts (the command is a known input).
    Q : (d, d) array_like
        Process noise covariance ``Σ_η`` per step. A singular or zero ``Q`` (noise level
        ``none``) is floored to eigenvalues ``>= var_floor`` (see :data:`VAR_FLOOR`).
    R : (d, d) array_like, or (m, m) with ``H``
        Measurement noise covariance ``Σ_ν`` (floored the same way).
    J0 : (d, d) array_like, optional
        Initial information; default ``Hᵀ R⁻¹ H`` (``= Σ_ν⁻¹``, the prior ``N(z_0, Σ_ν)``).
    H : (m, d) array_like, optional
        Measurement matrix; default the identity.
    var_floor : float
        Eigenvalue floor of ``Q`` and ``R``.

    Returns
    -------
    (K+1, d, d) ndarray
        ``J_0 .. J_K``.

    Examples
    --------
    >>> J = posterior_crlb(np.ones((200, 1, 1)), [[0.06]], [[0.2]])
    >>> round(float(np.sqrt(2 / J[-1, 0, 0])), 2)
    0.41
    """
    Fs = _stack("F", F)
    d = Fs.shape[1]
    Qm = floor_covariance(_square("Q", Q, d), var_floor)
    Jz = _measurement_information(R, H, d, var_floor)
    J = np.empty((Fs.shape[0] + 1, d, d))
    J[0] = Jz if J0 is None else _sym(_square("J0", J0, d))
    P = np.linalg.inv(J[0])
    for k, Fk in enumerate(Fs):
        P_pred = _sym(Qm + Fk @ P @ Fk.T)
        J[k + 1] = _sym(np.linalg.inv(P_pred) + Jz)
        P = _sym(np.linalg.inv(J[k + 1]))
    return J


class SeedBound(NamedTuple):
    """Result of :func:`seed_crlb`.

    Attributes
    ----------
    J : (K+1, d, d) ndarray
        Information of the seed's eq. 10.
    valid : (K+1,) bool ndarray
        ``valid[k+1]`` is False where ``F_k`` was singular or ill-conditioned
        (``cond > cond_max``) and the pseudo-inverse was used; ``valid[0]`` is True.
    """

    J: FloatArray
    valid: NDArray[np.bool_]

    @property
    def breaks(self) -> NDArray[np.intp]:
        """Step indices ``k+1`` where the recursion used a pseudo-inverse."""
        return np.flatnonzero(~self.valid)


def seed_crlb(
    F: ArrayLike,
    R: ArrayLike,
    J0: ArrayLike | None = None,
    *,
    H: ArrayLike | None = None,
    cond_max: float = COND_MAX,
    var_floor: float = VAR_FLOOR,
) -> SeedBound:
    """The seed's bound (eq. 10, no process noise): ``J_{k+1} = F_k⁻ᵀ J_k F_k⁻¹ + Hᵀ R⁻¹ H``.

    Where ``F_k`` is singular or ill-conditioned (``cond(F_k) > cond_max``: the saturated law
    flattens across track just before a goal) the Moore–Penrose pseudo-inverse replaces
    ``F_k⁻¹`` and step ``k+1`` is marked invalid; the information along ``F_k``'s null
    direction then restarts from the measurement alone. Along a contracting flow the result
    decays towards 0 and is no longer a lower bound (docs/MODEL.md §6.5): use it for figures,
    :func:`posterior_crlb` for ``crlb_gap``.

    Parameters
    ----------
    F : (K, d, d) array_like
        Jacobians at the true states.
    R : (d, d) array_like, or (m, m) with ``H``
        Measurement covariance (floored like :func:`posterior_crlb`).
    J0 : (d, d) array_like, optional
        Initial information; default ``Hᵀ R⁻¹ H``.
    H : (m, d) array_like, optional
        Measurement matrix; default the identity.
    cond_max : float
        Condition-number threshold for the pseudo-inverse.
    var_floor : float
        Eigenvalue floor of ``R``.

    Returns
    -------
    SeedBound
        ``(J (K+1, d, d), valid (K+1,) bool)``; ``.breaks`` lists the invalid steps.
    """
    Fs = _stack("F", F)
    d = Fs.shape[1]
    Jz = _measurement_information(R, H, d, var_floor)
    K = Fs.shape[0]
    J = np.empty((K + 1, d, d))
    valid = np.ones(K + 1, dtype=bool)
    J[0] = Jz if J0 is None else _sym(_square("J0", J0, d))
    conds = np.linalg.cond(Fs)
    for k, Fk in enumerate(Fs):
        if not np.isfinite(conds[k]) or conds[k] > cond_max:
            Finv = np.linalg.pinv(Fk, rcond=1.0 / cond_max)
            valid[k + 1] = False
        else:
            Finv = np.linalg.inv(Fk)
        J[k + 1] = _sym(Finv.T @ J[k] @ Finv + Jz)
    return SeedBound(J, valid)


def tichavsky_general(D11: ArrayLike, D12: ArrayLike, D22: ArrayLike, J0: ArrayLike) -> FloatArray:
    """General Tichavský recursion ``J_{k+1} = D22_k − D21_k (J_k + D11_k)⁻¹ D12_k``.

    ``D21 = D12ᵀ``. For additive Gaussian noise (docs/MODEL.md §6.2)
    ``D11 = E[F̃ᵀ Q⁻¹ F̃]``, ``D12 = −E[F̃ᵀ] Q⁻¹``, ``D22 = Q⁻¹ + E[Hᵀ R⁻¹ H]``, the
    expectations over the joint law of the states (e.g. Monte-Carlo means over runs, see
    :func:`tichavsky_terms`). With one deterministic trajectory it equals
    :func:`posterior_crlb` (Woodbury identity).

    Parameters
    ----------
    D11, D12, D22 : (K, d, d) array_like
        The expectation terms per step.
    J0 : (d, d) array_like
        Initial information.

    Returns
    -------
    (K+1, d, d) ndarray
    """
    A = _stack("D11", D11)
    B = _stack("D12", D12)
    C = _stack("D22", D22)
    if not (A.shape == B.shape == C.shape):
        raise ValueError(
            f"D11, D12, D22 must share one shape (K, d, d), got {A.shape}, {B.shape}, {C.shape}"
        )
    d = A.shape[1]
    J = np.empty((A.shape[0] + 1, d, d))
    J[0] = _sym(_square("J0", J0, d))
    for k in range(A.shape[0]):
        J[k + 1] = _sym(C[k] - B[k].T @ np.linalg.solve(J[k] + A[k], B[k]))
    return J


def tichavsky_terms(
    F: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    H: ArrayLike | None = None,
    var_floor: float = VAR_FLOOR,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Monte-Carlo ``D`` terms of :func:`tichavsky_general` from sampled Jacobians.

    Parameters
    ----------
    F : (M, K, d, d) array_like
        Jacobians of ``M`` runs at each of ``K`` steps (runs aligned by step index).
    Q, R : array_like
        Noise covariances as in :func:`posterior_crlb` (floored the same way).
    H : (m, d) array_like, optional
        Constant measurement matrix; default the identity.

    Returns
    -------
    D11, D12, D22 : (K, d, d) ndarray
        ``E[Fᵀ Q⁻¹ F]``, ``−E[F]ᵀ Q⁻¹``, ``Q⁻¹ + Hᵀ R⁻¹ H``.
    """
    Fs = np.asarray(F, dtype=float)
    if Fs.ndim != 4 or Fs.shape[2] != Fs.shape[3]:
        raise ValueError(f"F must have shape (M, K, d, d), got {Fs.shape}")
    d = Fs.shape[2]
    Qi = np.linalg.inv(floor_covariance(_square("Q", Q, d), var_floor))
    Jz = _measurement_information(R, H, d, var_floor)
    D11 = _sym(np.mean(np.swapaxes(Fs, -1, -2) @ Qi @ Fs, axis=0))
    D12 = -np.swapaxes(np.mean(Fs, axis=0), -1, -2) @ Qi
    D22 = np.broadcast_to(_sym(Qi + Jz), D11.shape).copy()
    return D11, D12, D22


def ensemble_crlb(
    F_runs: Sequence[ArrayLike], Q: ArrayLike, R: ArrayLike, *, var_floor: float = VAR_FLOOR
) -> FloatArray:
    """The bound in its expectation form over an ensemble of true trajectories.

    Tichavský et al.'s bound takes its ``D`` terms as expectations over the joint law of the
    states; over a Monte-Carlo ensemble of runs these are means over the runs at each step
    (:func:`tichavsky_terms`), and the recursion is :func:`tichavsky_general` from
    ``J_0 = R⁻¹`` (the prior ``N(z_0, R)``). Runs of different lengths are cut to the
    shortest one (no conditioning on which runs are still going). With identical runs it
    equals :func:`posterior_crlb` of one of them.

    Parameters
    ----------
    F_runs : sequence of (K_i, d, d) array_like
        Each run's Jacobians ``F̃`` along its true trajectory.
    Q, R : (d, d) array_like
        As in :func:`posterior_crlb`.

    Returns
    -------
    (K+1, d, d) ndarray
        ``J_0 .. J_K`` with ``K = min K_i``.
    """
    runs = [_stack("F", f) for f in F_runs]
    if not runs:
        raise ValueError("ensemble_crlb needs at least one run")
    k = min(len(f) for f in runs)
    d = runs[0].shape[1]
    stack = np.stack([f[:k] for f in runs])
    D11, D12, D22 = tichavsky_terms(stack, Q, R, var_floor=var_floor)
    J0 = _measurement_information(R, None, d, var_floor)
    return tichavsky_general(D11, D12, D22, J0)


def crlb_position(J: ArrayLike, axes: tuple[int, int] = (0, 1)) -> FloatArray:
    """Position bound of eq. 12: ``sqrt(J⁻¹[x,x] + J⁻¹[y,y])`` per step.

    Parameters
    ----------
    J : (K+1, d, d) or (d, d) array_like
        Fisher information per step.
    axes : (int, int)
        State indices of ``x`` and ``y``.

    Returns
    -------
    (K+1,) ndarray (or a 0-d array for one matrix)
        A lower bound on the position RMSE at each step.
    """
    Jm = np.asarray(J, dtype=float)
    if Jm.ndim not in (2, 3) or Jm.shape[-1] != Jm.shape[-2]:
        raise ValueError(f"J must have shape (K+1, d, d) or (d, d), got {Jm.shape}")
    P = np.linalg.inv(Jm)
    i, j = axes
    out: FloatArray = np.sqrt(P[..., i, i] + P[..., j, j])
    return out


def crlb_gap(err: ArrayLike, bound: ArrayLike, mask: ArrayLike | None = None) -> float:
    """RMS ratio of estimation error to bound (docs/MODEL.md §7.3); 1 means efficient.

    ``crlb_gap = sqrt(mean_k ||r̂_k − r_k||²) / sqrt(mean_k CRLB_k²)``.

    Parameters
    ----------
    err : (K+1, 2) array_like
        Position errors ``r̂_k − r_k`` (a ``(K+1,)`` array is read as their norms).
    bound : (K+1,) array_like
        ``CRLB_k`` from :func:`crlb_position`.
    mask : (K+1,) bool array_like, optional
        Steps to include (e.g. contact-free stretches); default all.

    Returns
    -------
    float
        The ratio; ``inf`` if the bound is 0 and the error is not, ``nan`` if both are 0 or
        the mask selects no step.

    Examples
    --------
    >>> crlb_gap(np.full((4, 2), 0.3), np.full(4, 0.3 * np.sqrt(2)))
    1.0
    """
    e = np.asarray(err, dtype=float)
    b = np.asarray(bound, dtype=float)
    sq = np.sum(e**2, axis=1) if e.ndim == 2 else e**2
    if sq.shape != b.shape or b.ndim != 1:
        raise ValueError(
            f"err must have shape (K+1, 2) or (K+1,) matching bound (K+1,), got {e.shape} "
            f"and {b.shape}"
        )
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != b.shape:
            raise ValueError(f"mask must have shape {b.shape}, got {m.shape}")
        sq, b = sq[m], b[m]
    if b.size == 0:
        return float("nan")
    num = float(np.mean(sq))
    den = float(np.mean(b**2))
    if den == 0.0:
        return float("nan") if num == 0.0 else float("inf")
    return float(np.sqrt(num / den))
