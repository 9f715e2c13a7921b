"""Part tracking shared by the ``kalman``, ``sir-pf`` and ``opt-pf`` estimators.

Each part that is not carried has its own 2-D Kalman filter under the static model
(seed §3.2, PAPER_NOTES.md §6): predict ``P⁻ = P + Q_b``, update with the part's reading.
The filters for all parts run as one batched computation over the leading ``(p,)`` axis.

A carried part is not filtered: the gripper holds it rigidly at its relative pose at the
grasp (SPEC.md §2), so its estimate is ``b̂_i = r̂ + d̂·u(θ̂ + δ̂)``. The grasp distance
``d̂`` is ``||b̂_i − r̂||`` on the step the held flag appears, clipped to
``[c_ri, c_ri + task.grasp_reach]`` (the part must be in reach to be taken), and the grasp
bearing ``δ̂ = atan2(b̂_i − r̂) − θ̂`` clipped to ``±task.grasp_half_angle`` (the gripper
takes parts within that cone). Its covariance is the robot's pushed through the Jacobian
``J = [I₂, d̂·u'(θ̂ + δ̂)]`` (``J Σ_r Jᵀ``, plus the variance floor). On release the part's Kalman
filter is re-initialised with the last carried estimate (where the gripper left it) and
that covariance, then updated with the step's reading.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.model import floored_cov
from parts_env.geometry import heading_normal, heading_vector, wrap_angle
from parts_env.spaces import ObservationParts
from parts_env.task import Task

__all__ = ["PartsTracker", "carried_part", "static_kf_step"]

FloatArray = NDArray[np.float64]


def carried_part(
    robot_mean: NDArray[np.floating],
    robot_cov: NDArray[np.floating],
    distance: float,
    bearing: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Mean ``r̂ + d̂·u(θ̂ + δ̂)`` (2,) and covariance ``J Σ_r Jᵀ`` (2, 2) of a carried part."""
    m = np.asarray(robot_mean, dtype=float)
    jac = np.zeros((2, 3))
    jac[0, 0] = jac[1, 1] = 1.0
    jac[:, 2] = distance * heading_normal(m[2] + bearing)
    mean = m[:2] + distance * heading_vector(m[2] + bearing)
    cov = jac @ np.asarray(robot_cov, dtype=float) @ jac.T
    return mean, 0.5 * (cov + cov.T)


def static_kf_step(
    mean: NDArray[np.floating],
    cov: NDArray[np.floating],
    z: NDArray[np.floating],
    q: NDArray[np.floating],
    r: NDArray[np.floating],
) -> tuple[FloatArray, FloatArray]:
    """Static-model Kalman predict ``P⁻ = P + Q`` and update with ``z = x + ν`` (Joseph form),
    all ``p`` 2-D filters at once in closed form (no ``solve``, no matmul).

    Equal to ``kf_update(*kf_predict(mean, cov, q), z, r)`` up to round-off; the numba
    kernel :func:`estimators._kernels.parts_kf_step` runs the same formulas.

    Parameters
    ----------
    mean : (p, 2) array_like
    cov : (p, 2, 2) array_like
    z : (p, 2) array_like
    q, r : (2, 2) array_like

    Returns
    -------
    mean : (p, 2) ndarray
    cov : (p, 2, 2) ndarray
    """
    m = np.asarray(mean, dtype=float)
    c = np.asarray(cov, dtype=float)
    a = c[:, 0, 0] + q[0, 0]
    b = 0.5 * (c[:, 0, 1] + c[:, 1, 0]) + q[0, 1]
    d = c[:, 1, 1] + q[1, 1]
    s00, s01, s11 = a + r[0, 0], b + r[0, 1], d + r[1, 1]
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    k00, k01 = a * i00 + b * i01, a * i01 + b * i11
    k10, k11 = b * i00 + d * i01, b * i01 + d * i11
    v = np.asarray(z, dtype=float) - m
    out_m = np.empty_like(m)
    out_m[:, 0] = m[:, 0] + (k00 * v[:, 0] + k01 * v[:, 1])
    out_m[:, 1] = m[:, 1] + (k10 * v[:, 0] + k11 * v[:, 1])
    # Joseph: (I − K) P⁻ (I − K)ᵀ + K R Kᵀ
    a00, a01, a10, a11 = 1.0 - k00, -k01, -k10, 1.0 - k11
    t00, t01 = a00 * a + a01 * b, a00 * b + a01 * d
    t10, t11 = a10 * a + a11 * b, a10 * b + a11 * d
    u00, u01 = k00 * r[0, 0] + k01 * r[0, 1], k00 * r[0, 1] + k01 * r[1, 1]
    u10, u11 = k10 * r[0, 0] + k11 * r[0, 1], k10 * r[0, 1] + k11 * r[1, 1]
    out_c = np.empty_like(c)
    out_c[:, 0, 0] = t00 * a00 + t01 * a01 + u00 * k00 + u01 * k01
    off = 0.5 * (
        (t00 * a10 + t01 * a11 + u00 * k10 + u01 * k11)
        + (t10 * a00 + t11 * a01 + u10 * k00 + u11 * k01)
    )
    out_c[:, 0, 1] = off
    out_c[:, 1, 0] = off
    out_c[:, 1, 1] = t10 * a10 + t11 * a11 + u10 * k10 + u11 * k11
    return out_m, out_c


class PartsTracker:
    """Kalman filters for the parts plus the carried-part rule (module docstring).

    Parameters
    ----------
    task : Task
    part_process_var : float, optional
        Static-model process variance per axis (default ``task.proc_var``; 0 allowed).
    backend : {"auto", "numpy", "numba"}
        ``numba``: the 2×2 updates run in one compiled call (same formulas as
        :func:`static_kf_step`); ``auto`` picks it when numba is installed.
    """

    def __init__(
        self, task: Task, *, part_process_var: float | None = None, backend: str = "numpy"
    ) -> None:
        from estimators.particle import _kernels, resolve_backend

        self.backend = resolve_backend(backend)
        self._k = _kernels() if self.backend == "numba" else None
        self.task = task
        q = task.proc_var if part_process_var is None else float(part_process_var)
        self.q = q * np.eye(2)
        self.r = floored_cov(task.part_meas_cov, task.variance_floor)
        p = task.n_parts
        self.mean = np.zeros((p, 2))
        self.cov = np.zeros((p, 2, 2))
        self.held: int | None = None
        self.grasp_distance: float | None = None
        self.grasp_bearing = 0.0

    def __getstate__(self) -> dict[str, Any]:
        # copy / pickle: the kernels module is re-imported, not copied
        return {**self.__dict__, "_k": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.backend == "numba":
            from estimators.particle import _kernels

            self._k = _kernels()

    def reset(
        self, obs: ObservationParts, robot_mean: FloatArray, robot_cov: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Initialise every part at ``N(z_{j,0}, Σ_ν)``; returns (p, 2) means, (p, 2, 2) covs."""
        self.mean = obs.parts.copy()
        self.cov = np.broadcast_to(self.r, (*self.mean.shape, 2)).copy()
        self.held = None
        self.grasp_distance = None
        self._apply_held(obs.held, robot_mean, robot_cov)
        return self.mean.copy(), self.cov.copy()

    def step(
        self, obs: ObservationParts, robot_mean: FloatArray, robot_cov: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """One predict/update of the free parts, then the carried-part rule."""
        prev_held = self.held
        if prev_held is not None and obs.held != prev_held:
            # released (or swapped): re-initialise at the last carried estimate
            self.held = None
            self.grasp_distance = None
        keep = prev_held if prev_held is not None and obs.held == prev_held else -1
        if self._k is not None:
            m, c = self.mean.copy(), self.cov.copy()
            self._k.parts_kf_step(m, c, obs.parts, self.q, self.r, keep)
        else:
            m, c = static_kf_step(self.mean, self.cov, obs.parts, self.q, self.r)
            if keep >= 0:
                m[keep] = self.mean[keep]
                c[keep] = self.cov[keep]
        self.mean, self.cov = m, c
        self._apply_held(obs.held, robot_mean, robot_cov)
        return self.mean.copy(), self.cov.copy()

    def _apply_held(self, held: int | None, robot_mean: FloatArray, robot_cov: FloatArray) -> None:
        if held is None:
            return
        if self.held != held:
            c_ri = float(self.task.robot_part_contact[held])
            off = self.mean[held] - robot_mean[:2]
            dist = float(np.hypot(*off))
            self.grasp_distance = float(np.clip(dist, c_ri, c_ri + self.task.grasp_reach))
            half = self.task.grasp_half_angle
            bearing = float(wrap_angle(np.arctan2(off[1], off[0]) - robot_mean[2]))
            self.grasp_bearing = float(np.clip(bearing, -half, half))
            self.held = held
        assert self.grasp_distance is not None
        mean, cov = carried_part(robot_mean, robot_cov, self.grasp_distance, self.grasp_bearing)
        self.mean[held] = mean
        self.cov[held] = floored_cov(cov, self.task.variance_floor)
