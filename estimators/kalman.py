"""Kalman filters: pure predict/update functions and the ``kalman`` estimator.

The functions are batched over any leading axes (parts, environments). The estimator
filters the robot pose ``[x, y, θ]`` under the control-input model
``x_{k+1} = x_k + τ·u_k + η_k`` (docs/MODEL.md §4.2, §5.2; optimal between contacts) with
the heading innovation wrapped, and each part under the static model (seed §3.2,
docs/MODEL.md §5.5) via :class:`estimators.parts.PartsTracker`. Without the command
(``motion="random-walk"`` or ``"closed-loop"``, an EKF on the controller's closed-loop map)
it runs with ``action=None`` (docs/MODEL.md §4.7, §5.2).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.grasp import check_grasp_update, grasp_attempt, grasp_moment_update
from estimators.kf import kf_predict, kf_predict_cov, kf_update
from estimators.model import (
    FD_STEP,
    VARIANCE_FLOOR,
    closed_loop_fd,
    command_displacement,
    floored_cov,
    parse_observation,
)
from estimators.parts import PartsTracker
from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = ["KALMAN_MOTIONS", "KalmanEstimator", "kf_predict", "kf_update", "random_walk_cov"]

FloatArray = NDArray[np.float64]

#: Motion models of the ``kalman`` estimator's robot filter.
KALMAN_MOTIONS: tuple[str, ...] = ("control-input", "random-walk", "closed-loop")


def random_walk_cov(task: Task) -> FloatArray:
    """``(3, 3)`` process covariance of the ``random-walk`` robot model: the actuation noise
    plus the spread of one control step whose command is unknown.

    A full-speed step in a uniformly random direction has variance ``s²/2`` per axis
    (``s = τ·max_speed``); a turn uniform in ``±τ·max_turn_rate`` has variance
    ``(τ·max_turn_rate)²/3``. This is the model an estimator must use when it knows neither
    the command nor the controller's law.
    """
    s = task.step_length
    turn = task.max_turn
    extra = np.diag([0.5 * s * s, 0.5 * s * s, turn * turn / 3.0])
    return floored_cov(task.proc_cov + extra, VARIANCE_FLOOR)


class KalmanEstimator:
    """``kalman``: Kalman filters for the robot pose and for each part.

    Robot: ``x_{k+1} = x_k + τ·u_k + η``, ``η ~ N(0, Σ_η)`` with ``u_k`` decoded from the
    commanded action as the environment does (:func:`estimators.model.command_displacement`),
    ``z_k = x_k + ν``, ``ν ~ N(0, Σ_ν)``; the heading innovation is wrapped. Initialised at
    ``N(z_0, Σ_ν)``. Both covariances are floored at
    :data:`~estimators.model.VARIANCE_FLOOR` on the diagonal, so the filter is defined at
    noise ``none``. Under heavy-tailed noise models the filter
    uses the same variances (it is then the best linear filter, not the optimal one).

    Parameters
    ----------
    motion : {"control-input", "random-walk", "closed-loop"}
        The robot's motion model. ``control-input`` (default): the command is a known input
        (the exact filter between contacts). ``random-walk``: the command is not used,
        ``x_{k+1} = x_k + w`` with ``w ~ N(0, random_walk_cov(task))``. ``closed-loop``: an
        extended Kalman filter on the controller's closed-loop map ``f`` (bound with
        :meth:`bind_closed_loop`, as for the particle filters), ``x⁻ = f(x̂)``,
        ``P⁻ = F P Fᵀ + Σ_η`` with ``F`` the central-difference Jacobian of ``f`` at ``x̂``
        (step :data:`FD_STEP`, heading differences wrapped). The last two accept
        ``action=None`` (a suite that withholds the command).
    part_model : {"static", "random-walk"}
        Model of a free part (:class:`estimators.parts.PartsTracker`): static between
        contacts with the push model (default), or the seed's random walk.
    part_process_var : float, optional
        Process variance per axis per step of a free part (default 0 for ``static``,
        ``task.proc_var`` for ``random-walk``).
    carry_model : {"rigid", "joint"}
        Model of the carried part (:class:`estimators.parts.PartsTracker`): rigid with the
        robot's estimate (default), or the joint filter of the gripper and the grasp arm
        that reads the robot and the part.
    grasp_update : bool
        Update the pose belief by each grasp outcome (part taken or not) as a measurement
        of the pose at the closing, by moment matching (:mod:`estimators.grasp`; default
        False).
    """

    def __init__(
        self,
        *,
        motion: str = "control-input",
        part_model: str = "static",
        part_process_var: float | None = None,
        carry_model: str = "rigid",
        grasp_update: bool = False,
    ) -> None:
        # validate now (fail at construction, not at reset)
        self.grasp_update = check_grasp_update(grasp_update)
        if motion not in KALMAN_MOTIONS:
            raise ValueError(f"motion must be one of {list(KALMAN_MOTIONS)}, got {motion!r}")
        PartsTracker.check_arguments(part_model, part_process_var, carry_model=carry_model)
        self.motion = motion
        self._map: Any = None
        self.part_model = part_model
        self.part_process_var = part_process_var
        self.carry_model = carry_model
        self._task: Task | None = None
        self._mean = np.zeros(3)
        self._cov = np.eye(3)
        self._parts: PartsTracker | None = None
        self._closed = False
        self._last_parts: tuple[FloatArray, FloatArray] | None = None

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Initialise from ``obs`` (``rng`` is unused: the filter is deterministic)."""
        del rng
        self._task = task
        self._q = (
            random_walk_cov(task)
            if self.motion == "random-walk"
            else floored_cov(task.proc_cov, VARIANCE_FLOOR)
        )
        self._r = floored_cov(task.meas_cov, VARIANCE_FLOOR)
        o = parse_observation(obs, task.n_parts)
        self._mean = o.robot.copy()
        self._mean[2] = float(wrap_angle(self._mean[2]))
        self._cov = self._r.copy()
        self._parts = PartsTracker(
            task,
            model=self.part_model,
            part_process_var=self.part_process_var,
            carry_model=self.carry_model,
        )
        parts_mean, parts_cov = self._parts.reset(o, self._mean, self._cov)
        self._closed, self._last_parts = o.gripper_closed, (parts_mean, parts_cov)
        return Estimate(self._mean.copy(), self._cov.copy(), parts_mean, parts_cov)

    def bind_closed_loop(self, fn: Any) -> None:
        """Bind the controller's closed-loop map ``poses (M, 3) -> (M, 3)`` (``x + τu(x)``)
        for ``motion="closed-loop"``."""
        if not callable(fn):
            raise TypeError(f"closed_loop_map must be callable, got {type(fn).__name__}")
        self._map = fn

    def _predict_closed_loop(self) -> tuple[FloatArray, FloatArray]:
        """EKF prediction through the bound map (one call on the mean and its six
        central-difference neighbours)."""
        if self._map is None:
            raise RuntimeError(
                "motion='closed-loop' needs the controller's closed-loop map: call "
                "bind_closed_loop(controller.closed_loop_map) before step()"
            )
        m, jac = closed_loop_fd(self._map, self._mean, FD_STEP)
        m[2] = float(wrap_angle(m[2]))
        return m, kf_predict_cov(self._cov, self._q, transition=jac)

    def step(self, action: NDArray[np.floating] | None, obs: dict[str, Any]) -> Estimate:
        """Predict (with the commanded ``action`` (4,) under ``control-input``), update with
        ``obs``. ``action=None`` means the command is withheld (``random-walk`` and
        ``closed-loop`` only)."""
        if self._task is None or self._parts is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        task = self._task
        o = parse_observation(obs, task.n_parts)
        attempted, taken = grasp_attempt(action, self._closed, o.held)
        if self.grasp_update and attempted and self._last_parts is not None:
            # the grasp was decided on the pose at the start of the step (before its motion)
            self._mean, self._cov = grasp_moment_update(
                self._mean, self._cov, *self._last_parts, task, taken
            )
        delta: FloatArray | None = None
        if self.motion == "control-input":
            if action is None:
                raise ValueError(
                    "motion='control-input' needs the commanded action, but this run withholds "
                    "it (action=None); use motion='random-walk' or 'closed-loop'"
                )
            delta = command_displacement(action, task)
            m, p = kf_predict(self._mean, self._cov, self._q, control=delta)
        elif self.motion == "random-walk":
            m, p = kf_predict(self._mean, self._cov, self._q)
        else:
            m, p = self._predict_closed_loop()
        m, p = kf_update(m, p, o.robot, self._r, angle_index=2)
        self._mean, self._cov = m, p
        parts_mean, parts_cov = self._parts.step(o, m, p, delta)
        self._closed, self._last_parts = o.gripper_closed, (parts_mean, parts_cov)
        return Estimate(m.copy(), p.copy(), parts_mean, parts_cov)
