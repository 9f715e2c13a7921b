"""``raw``: the observation is the estimate (no filtering)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.model import (
    VARIANCE_FLOOR,
    command_displacement,
    floored_cov,
    parse_observation,
)
from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = ["RawEstimator"]


class RawEstimator:
    """Reports the reading itself; covariances are the (floored) measurement covariances."""

    def __init__(self) -> None:
        self._task: Task | None = None

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Start an episode (``rng`` unused)."""
        del rng
        self._task = task
        self._r = floored_cov(task.meas_cov, VARIANCE_FLOOR)
        self._rb = floored_cov(task.part_meas_cov, VARIANCE_FLOOR)
        return self._estimate(obs)

    def step(self, action: NDArray[np.floating] | None, obs: dict[str, Any]) -> Estimate:
        """Report ``obs`` (``action`` is only checked; ``None``, a withheld command, is
        accepted: the reading needs no motion model)."""
        if self._task is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        if action is not None:
            command_displacement(action, self._task)
        return self._estimate(obs)

    def _estimate(self, obs: dict[str, Any]) -> Estimate:
        if self._task is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        p = self._task.n_parts
        o = parse_observation(obs, p)
        mean = o.robot.copy()
        mean[2] = float(wrap_angle(mean[2]))
        return Estimate(
            robot_mean=mean,
            robot_cov=self._r.copy(),
            parts_mean=o.parts,
            parts_cov=np.broadcast_to(self._rb, (p, 2, 2)).copy(),
        )
