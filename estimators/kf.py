"""The Kalman filter's two steps, written once: prediction and the Joseph-form update.

Used by the robot's Kalman filter (:mod:`estimators.kalman`, 3-D pose with a wrapped
heading) and by the parts tracker (:mod:`estimators.parts`, ``p`` 2-D beliefs at once);
both broadcast over leading axes. docs/MODEL.md §5.2 states the equations.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from parts_env.geometry import wrap_angle

__all__ = ["kf_predict", "kf_predict_cov", "kf_update"]

FloatArray = NDArray[np.float64]


def kf_predict(
    mean: NDArray[np.floating],
    cov: NDArray[np.floating],
    process_cov: NDArray[np.floating],
    *,
    transition: NDArray[np.floating] | None = None,
    control: NDArray[np.floating] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Kalman prediction ``x⁻ = F x + u``, ``P⁻ = F P Fᵀ + Q``.

    Parameters
    ----------
    mean : (..., d) array_like
    cov : (..., d, d) array_like
    process_cov : (..., d, d) array_like
        ``Q``; broadcast against ``cov``.
    transition : (..., d, d) array_like, optional
        ``F`` (identity when omitted).
    control : (..., d) array_like, optional
        Additive known input ``u`` (zero when omitted).

    Returns
    -------
    mean : (..., d) ndarray
    cov : (..., d, d) ndarray
        New arrays; the covariance is :func:`kf_predict_cov`'s (symmetrised).
    """
    m = np.asarray(mean, dtype=float)
    if transition is not None:
        m = np.einsum("...ij,...j->...i", np.asarray(transition, dtype=float), m)
    m = m + (0.0 if control is None else np.asarray(control, dtype=float))
    return m, kf_predict_cov(cov, process_cov, transition=transition)


def kf_predict_cov(
    cov: NDArray[np.floating],
    process_cov: NDArray[np.floating],
    *,
    transition: NDArray[np.floating] | None = None,
) -> FloatArray:
    """The prediction's covariance ``P⁻ = F P Fᵀ + Q``, symmetrised ``(P⁻ + P⁻ᵀ)/2``.

    :func:`kf_predict` and the robot filter's EKF prediction through the closed-loop map
    (whose mean is the map's, not ``F x``) share it.

    Parameters
    ----------
    cov : (..., d, d) array_like
    process_cov : (..., d, d) array_like
        ``Q``; broadcast against ``cov``.
    transition : (..., d, d) array_like, optional
        ``F`` (identity when omitted).

    Returns
    -------
    (..., d, d) ndarray
        A new array.
    """
    p = np.asarray(cov, dtype=float)
    if transition is not None:
        f = np.asarray(transition, dtype=float)
        p = f @ p @ np.swapaxes(f, -1, -2)
    p = p + np.asarray(process_cov, dtype=float)
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def kf_update(
    mean: NDArray[np.floating],
    cov: NDArray[np.floating],
    z: NDArray[np.floating],
    meas_cov: NDArray[np.floating],
    *,
    observation: NDArray[np.floating] | None = None,
    angle_index: int | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Kalman measurement update for ``z = H x + ν``, ``ν ~ N(0, R)`` (Joseph form).

    Parameters
    ----------
    mean : (..., d) array_like
    cov : (..., d, d) array_like
    z : (..., m) array_like
    meas_cov : (..., m, m) array_like
        ``R``.
    observation : (..., m, d) array_like, optional
        ``H`` (identity when omitted, then ``m = d``).
    angle_index : int, optional
        Component of the innovation that is an angle: it is wrapped to ``(-π, π]`` and the
        same component of the updated mean is wrapped too (only with ``H = I``).

    Returns
    -------
    mean : (..., d) ndarray
    cov : (..., d, d) ndarray
        New arrays; the covariance is symmetrised, ``(P + Pᵀ)/2``.

    Raises
    ------
    numpy.linalg.LinAlgError
        When the innovation covariance ``S = H P Hᵀ + R`` is singular (a floored ``R``
        keeps it positive definite).
    """
    m = np.asarray(mean, dtype=float)
    p = np.asarray(cov, dtype=float)
    zz = np.asarray(z, dtype=float)
    r = np.asarray(meas_cov, dtype=float)
    d = m.shape[-1]
    if observation is None:  # H = I: the same arithmetic without the products by I
        innov = zz - m
        s = p + r
        hp = p
    else:
        h = np.asarray(observation, dtype=float)
        innov = zz - np.einsum("...ij,...j->...i", h, m)
        s = h @ p @ np.swapaxes(h, -1, -2) + r
        hp = h @ p
    if angle_index is not None:
        innov = innov.copy()
        innov[..., angle_index] = wrap_angle(innov[..., angle_index])
    s = 0.5 * (s + np.swapaxes(s, -1, -2))
    # K = P Hᵀ S⁻¹  ⇔  Kᵀ = S⁻¹ H P (S, P symmetric)
    gain = np.swapaxes(np.linalg.solve(s, hp), -1, -2)
    m_new = m + np.einsum("...ij,...j->...i", gain, innov)
    a = np.eye(d) - (gain if observation is None else gain @ h)
    p_new = a @ p @ np.swapaxes(a, -1, -2) + gain @ r @ np.swapaxes(gain, -1, -2)
    p_new = 0.5 * (p_new + np.swapaxes(p_new, -1, -2))
    if angle_index is not None:
        m_new = m_new.copy()
        m_new[..., angle_index] = wrap_angle(m_new[..., angle_index])
    return m_new, p_new
