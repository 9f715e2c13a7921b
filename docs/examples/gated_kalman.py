"""A third-party estimator, written only against the public API: a gated Kalman filter.

The textbook cheap answer to outliers: a Kalman filter that skips any reading whose
innovation is implausible under its own prediction (``νᵀ S⁻¹ ν`` above the χ²₃ quantile
``1 − gate``), and that re-initialises on the latest reading when ``lost_after``
consecutive readings are gated out yet agree with one another (the filter itself has lost
track; uniform outliers almost never agree). The parts are tracked as the built-in filters
track them (:class:`estimators.parts.PartsTracker`, given the commanded displacement of each
step, by which the carried part moves).

Run it on a suite and compare it with the committed baselines::

    parts-bench run --suite robust-v3 --estimator docs/examples/gated_kalman.py:GatedKalman \\
        --workers 2 --out my-results
    parts-bench board leaderboard/results/robust-v3-dev.jsonl my-results/robust-v3-dev.jsonl \\
        --out-md my-board.md --out-html my-board.html
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators import Estimate, kf_predict, kf_update
from estimators.model import VARIANCE_FLOOR, command_displacement, floored_cov, parse_observation
from estimators.parts import PartsTracker
from parts_env.geometry import wrap_angle
from parts_env.task import Task

# χ²₃ quantiles by tail probability (scipy.stats.chi2.isf(p, 3)); a table keeps the example
# free of a scipy dependency
_CHI2_3 = {1e-2: 11.344866730144368, 1e-3: 16.26623619623813, 1e-4: 21.10751346616021}


class GatedKalman:
    """Kalman filter with χ² innovation gating and a track-loss reset.

    Parameters
    ----------
    gate : float
        Tail probability of the gate: a reading whose squared Mahalanobis innovation exceeds
        the χ²₃ quantile ``1 − gate`` is skipped. One of 1e-2, 1e-3 (default), 1e-4.
    lost_after : int
        Re-initialise after this many consecutive gated readings that agree with one another
        (each within ``task.step_length`` plus 4σ of the previous one); 0 disables.
    """

    def __init__(self, gate: float = 1e-3, lost_after: int = 3) -> None:
        if gate not in _CHI2_3:
            raise ValueError(f"gate must be one of {sorted(_CHI2_3)}, got {gate!r}")
        if isinstance(lost_after, bool) or not isinstance(lost_after, int) or lost_after < 0:
            raise ValueError(f"lost_after must be an int >= 0, got {lost_after!r}")
        self.gate = gate
        self.lost_after = lost_after
        self._threshold = _CHI2_3[gate]
        self._task: Task | None = None
        self._parts: PartsTracker | None = None

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Start at ``N(z_0, Σ_ν)`` (``rng`` unused: the filter is deterministic)."""
        del rng
        self._task = task
        self._q = floored_cov(task.proc_cov, VARIANCE_FLOOR)
        self._r = floored_cov(task.meas_cov, VARIANCE_FLOOR)
        pair = 2.0 * self._r[:2, :2] + self._q[:2, :2]
        reach = task.step_length + 4.0 * math.sqrt(float(np.linalg.eigvalsh(pair)[-1]))
        self._reach2 = reach * reach
        o = parse_observation(obs, task.n_parts)
        self._mean = o.robot.copy()
        self._mean[2] = float(wrap_angle(self._mean[2]))
        self._cov = self._r.copy()
        self._gated = 0
        self._z_last = o.robot.copy()
        self._parts = PartsTracker(task)
        pm, pc = self._parts.reset(o, self._mean, self._cov)
        return Estimate(self._mean.copy(), self._cov.copy(), pm, pc)

    def step(self, action: NDArray[np.floating], obs: dict[str, Any]) -> Estimate:
        """Predict with the commanded action, then update unless the reading is gated."""
        if self._task is None or self._parts is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        task = self._task
        o = parse_observation(obs, task.n_parts)
        z = o.robot
        delta = command_displacement(action, task)
        m, p = kf_predict(self._mean, self._cov, self._q, control=delta)
        innov = z - m
        innov[2] = float(wrap_angle(innov[2]))
        d2 = float(innov @ np.linalg.solve(p + self._r, innov))
        if d2 <= self._threshold:
            m, p = kf_update(m, p, z, self._r, angle_index=2)
            self._gated = 0
        else:
            jump = z[:2] - self._z_last[:2]
            agree = float(jump @ jump) <= self._reach2
            self._gated = self._gated + 1 if (agree and self._gated > 0) else 1
            if self.lost_after and self._gated >= self.lost_after:
                m = z.copy()
                m[2] = float(wrap_angle(m[2]))
                p = self._r.copy()
                self._gated = 0
        self._z_last = z.copy()
        self._mean, self._cov = m, p
        pm, pc = self._parts.step(o, m, p, delta)  # the carried part moves by the command
        return Estimate(m.copy(), p.copy(), pm, pc)
