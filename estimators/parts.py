"""Part tracking shared by the ``kalman``, ``sir-pf`` and ``opt-pf`` estimators.

Each part that is not carried has its own 2-D Kalman filter under the static model
(seed §3.2, PAPER_NOTES.md §6): predict ``P⁻ = P + Q_b``, update with the part's reading.
The filters for all parts run as one batched computation over the leading ``(p,)`` axis.

A carried part is not filtered: it rides with the gripper, so its estimate is
``b̂_i = r̂ + d̂·u(θ̂)``. The grasp distance ``d̂`` is ``||b̂_i − r̂||`` on the step the held
flag appears, clipped to ``[c_ri, c_ri + task.grasp_reach]`` (the part must be in contact
reach to be taken). Its covariance is the robot's pushed through the Jacobian
``J = [I₂, d̂·u'(θ̂)]`` (``J Σ_r Jᵀ``, plus the variance floor). On release the part's Kalman
filter is re-initialised with the last carried estimate (where the gripper left it) and
that covariance, then updated with the step's reading.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimators.model import floored_cov
from parts_env.geometry import heading_normal, heading_vector
from parts_env.spaces import ObservationParts
from parts_env.task import Task

__all__ = ["PartsTracker", "carried_part"]

FloatArray = NDArray[np.float64]


def carried_part(
    robot_mean: NDArray[np.floating], robot_cov: NDArray[np.floating], distance: float
) -> tuple[FloatArray, FloatArray]:
    """Mean ``r̂ + d̂·u(θ̂)`` (2,) and covariance ``J Σ_r Jᵀ`` (2, 2) of a carried part."""
    m = np.asarray(robot_mean, dtype=float)
    jac = np.zeros((2, 3))
    jac[0, 0] = jac[1, 1] = 1.0
    jac[:, 2] = distance * heading_normal(m[2])
    mean = m[:2] + distance * heading_vector(m[2])
    cov = jac @ np.asarray(robot_cov, dtype=float) @ jac.T
    return mean, 0.5 * (cov + cov.T)


class PartsTracker:
    """Kalman filters for the parts plus the carried-part rule (module docstring).

    Parameters
    ----------
    task : Task
    part_process_var : float, optional
        Static-model process variance per axis (default ``task.proc_var``; 0 allowed).
    """

    def __init__(self, task: Task, *, part_process_var: float | None = None) -> None:
        self.task = task
        q = task.proc_var if part_process_var is None else float(part_process_var)
        self.q = q * np.eye(2)
        self.r = floored_cov(task.part_meas_cov, task.variance_floor)
        p = task.n_parts
        self.mean = np.zeros((p, 2))
        self.cov = np.zeros((p, 2, 2))
        self.held: int | None = None
        self.grasp_distance: float | None = None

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
        from estimators.kalman import kf_predict, kf_update

        prev_held = self.held
        if prev_held is not None and obs.held != prev_held:
            # released (or swapped): re-initialise at the last carried estimate
            self.held = None
            self.grasp_distance = None
        m, c = kf_predict(self.mean, self.cov, self.q)
        m, c = kf_update(m, c, obs.parts, self.r)
        if prev_held is not None and obs.held == prev_held:
            m[prev_held] = self.mean[prev_held]
            c[prev_held] = self.cov[prev_held]
        self.mean, self.cov = m, c
        self._apply_held(obs.held, robot_mean, robot_cov)
        return self.mean.copy(), self.cov.copy()

    def _apply_held(self, held: int | None, robot_mean: FloatArray, robot_cov: FloatArray) -> None:
        if held is None:
            return
        if self.held != held:
            c_ri = float(self.task.robot_part_contact[held])
            dist = float(np.hypot(*(self.mean[held] - robot_mean[:2])))
            self.grasp_distance = float(np.clip(dist, c_ri, c_ri + self.task.grasp_reach))
            self.held = held
        assert self.grasp_distance is not None
        mean, cov = carried_part(robot_mean, robot_cov, self.grasp_distance)
        self.mean[held] = mean
        self.cov[held] = floored_cov(cov, self.task.variance_floor)
