"""Kalman filters: pure predict/update functions and the ``kalman`` estimator.

The functions are batched over any leading axes (parts, environments). The estimator
filters the robot pose ``[x, y, θ]`` under the control-input model
``x_{k+1} = x_k + τ·u_k + η_k`` (docs/MODEL.md §4.2, §5.2; optimal between contacts) with
the heading innovation wrapped, and each part under the static model (seed §3.2,
docs/MODEL.md §5.5) via :class:`estimators.parts.PartsTracker`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.model import command_displacement, floored_cov, parse_observation
from estimators.parts import PartsTracker
from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = ["KalmanEstimator", "kf_predict", "kf_update"]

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
    """
    m = np.asarray(mean, dtype=float)
    p = np.asarray(cov, dtype=float)
    if transition is not None:
        f = np.asarray(transition, dtype=float)
        m = np.einsum("...ij,...j->...i", f, m)
        p = f @ p @ np.swapaxes(f, -1, -2)
    m = m + (0.0 if control is None else np.asarray(control, dtype=float))
    p = p + np.asarray(process_cov, dtype=float)
    return m, 0.5 * (p + np.swapaxes(p, -1, -2))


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
    """
    m = np.asarray(mean, dtype=float)
    p = np.asarray(cov, dtype=float)
    zz = np.asarray(z, dtype=float)
    r = np.asarray(meas_cov, dtype=float)
    d = m.shape[-1]
    h = np.eye(d) if observation is None else np.asarray(observation, dtype=float)
    innov = zz - np.einsum("...ij,...j->...i", h, m)
    if angle_index is not None:
        innov = innov.copy()
        innov[..., angle_index] = wrap_angle(innov[..., angle_index])
    ht = np.swapaxes(h, -1, -2)
    s = h @ p @ ht + r
    s = 0.5 * (s + np.swapaxes(s, -1, -2))
    # K = P Hᵀ S⁻¹  ⇔  Kᵀ = S⁻¹ H P (S, P symmetric)
    gain = np.swapaxes(np.linalg.solve(s, h @ p), -1, -2)
    m_new = m + np.einsum("...ij,...j->...i", gain, innov)
    a = np.eye(d) - gain @ h
    p_new = a @ p @ np.swapaxes(a, -1, -2) + gain @ r @ np.swapaxes(gain, -1, -2)
    p_new = 0.5 * (p_new + np.swapaxes(p_new, -1, -2))
    if angle_index is not None:
        m_new = m_new.copy()
        m_new[..., angle_index] = wrap_angle(m_new[..., angle_index])
    return m_new, p_new


class KalmanEstimator:
    """``kalman``: Kalman filters for the robot pose and for each part.

    Robot: ``x_{k+1} = x_k + τ·u_k + η``, ``η ~ N(0, Σ_η)`` with ``u_k`` decoded from the
    commanded action as the environment does (:func:`estimators.model.command_displacement`),
    ``z_k = x_k + ν``, ``ν ~ N(0, Σ_ν)``; the heading innovation is wrapped. Initialised at
    ``N(z_0, Σ_ν)``. Both covariances are floored at ``task.variance_floor`` on the diagonal,
    so the filter is defined at noise ``none``. Under heavy-tailed noise models the filter
    uses the same variances (it is then the best linear filter, not the optimal one).

    Parameters
    ----------
    part_model : {"static", "random-walk"}
        Model of a free part (:class:`estimators.parts.PartsTracker`): static between
        contacts with the push model (default), or the seed's random walk.
    part_process_var : float, optional
        Process variance per axis per step of a free part (default 0 for ``static``,
        ``task.proc_var`` for ``random-walk``).
    """

    def __init__(
        self, *, part_model: str = "static", part_process_var: float | None = None
    ) -> None:
        # validate now (fail at construction, not at reset)
        PartsTracker.check_arguments(part_model, part_process_var)
        self.part_model = part_model
        self.part_process_var = part_process_var
        self._task: Task | None = None
        self._mean = np.zeros(3)
        self._cov = np.eye(3)
        self._parts: PartsTracker | None = None

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Initialise from ``obs`` (``rng`` is unused: the filter is deterministic)."""
        del rng
        self._task = task
        self._q = floored_cov(task.proc_cov, task.variance_floor)
        self._r = floored_cov(task.meas_cov, task.variance_floor)
        o = parse_observation(obs, task.n_parts)
        self._mean = o.robot.copy()
        self._mean[2] = float(wrap_angle(self._mean[2]))
        self._cov = self._r.copy()
        self._parts = PartsTracker(
            task, model=self.part_model, part_process_var=self.part_process_var
        )
        parts_mean, parts_cov = self._parts.reset(o, self._mean, self._cov)
        return Estimate(self._mean.copy(), self._cov.copy(), parts_mean, parts_cov)

    def step(self, action: NDArray[np.floating], obs: dict[str, Any]) -> Estimate:
        """Predict with the commanded ``action`` (4,), update with ``obs``."""
        if self._task is None or self._parts is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        task = self._task
        delta = command_displacement(action, task)
        o = parse_observation(obs, task.n_parts)
        m, p = kf_predict(self._mean, self._cov, self._q, control=delta)
        m, p = kf_update(m, p, o.robot, self._r, angle_index=2)
        self._mean, self._cov = m, p
        parts_mean, parts_cov = self._parts.step(o, m, p, delta)
        return Estimate(m.copy(), p.copy(), parts_mean, parts_cov)
