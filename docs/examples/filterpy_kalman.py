"""A third-party estimator, written only against the public API: ``kalman`` through filterpy.

The robot filter is :class:`filterpy.kalman.KalmanFilter` set up as the built-in ``kalman``
(:class:`estimators.kalman.KalmanEstimator`, ``motion="control-input"``) sets up its own:

* state ``x = [x, y, θ]``, ``F = I``, control ``u = τ·u_k`` (the commanded displacement
  :func:`estimators.model.command_displacement` decodes from the action) with ``B = I``;
* ``H = I`` (the sensor reads the pose), ``Q = Σ_η``, ``R = Σ_ν`` with their diagonals
  floored at :data:`estimators.model.VARIANCE_FLOOR` (so the filter is defined at noise
  ``none``);
* initialised at ``N(z_0, R)``, heading wrapped to ``(-π, π]``;
* the heading innovation wrapped: filterpy's ``update`` takes the plain residual ``z − Hx``,
  so the reading's heading is first moved onto the prediction's branch
  (``θ⁻ + wrap(θ_z − θ⁻)``), and the updated heading is wrapped after it.

The robot filter does not change while a part is carried (the carried part's motion is
the parts tracker's business). The parts are tracked as the built-in filters track them:
:class:`estimators.parts.PartsTracker`, given this step's commanded displacement, by which
the carried part moves.

filterpy is an optional dependency (``pip install "filterpy>=1.4"``; the project's ``dev``
extra has it). ``tests/test_filterpy_example.py`` checks that this filter's robot mean and
covariance match ``kalman``'s to 1e-6 on the same episodes.

Run it on a suite and compare it with the committed baselines::

    parts-bench run --suite filters-v3 --quick \\
        --estimator docs/examples/filterpy_kalman.py:FilterpyKalman --workers 2 --out my-results
    parts-bench board leaderboard/results/filters-v3-dev.jsonl my-results/filters-v3-dev.jsonl \\
        --out-md my-board.md --out-html my-board.html
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators import Estimate
from estimators.model import VARIANCE_FLOOR, command_displacement, floored_cov, parse_observation
from estimators.parts import PartsTracker
from parts_env.geometry import wrap_angle
from parts_env.task import Task

FloatArray = NDArray[np.float64]


def _kalman_filter_class() -> Any:
    """``filterpy.kalman.KalmanFilter``, imported on first use.

    Raises
    ------
    ImportError
        When filterpy is not installed, saying how to install it.
    """
    try:
        from filterpy.kalman import KalmanFilter
    except ImportError as exc:
        raise ImportError(
            "FilterpyKalman (docs/examples/filterpy_kalman.py) needs filterpy: "
            "pip install 'filterpy>=1.4' (or the project's dev extra, pip install -e '.[dev]')"
        ) from exc
    return KalmanFilter


class FilterpyKalman:
    """``kalman``'s robot filter as a :class:`filterpy.kalman.KalmanFilter`, and the
    built-in parts tracker.

    Takes no arguments. Construction raises ``ImportError`` (with the install command) when
    filterpy is missing.
    """

    def __init__(self) -> None:
        self._filter_class = _kalman_filter_class()
        self._kf: Any = None
        self._task: Task | None = None
        self._parts: PartsTracker | None = None

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Start at ``N(z_0, R)`` (``rng`` unused: the filter is deterministic).

        Parameters
        ----------
        obs : dict
            The env's first Dict observation.
        task : Task
            The episode's task (noise covariances, ``n_parts``, the decoding constants).
        rng : numpy.random.Generator
            Unused.

        Returns
        -------
        Estimate
        """
        del rng
        self._task = task
        o = parse_observation(obs, task.n_parts)
        kf = self._filter_class(dim_x=3, dim_z=3, dim_u=3)
        kf.F = np.eye(3)
        kf.B = np.eye(3)  # the control is the commanded displacement itself
        kf.H = np.eye(3)
        kf.Q = floored_cov(task.proc_cov, VARIANCE_FLOOR)
        kf.R = floored_cov(task.meas_cov, VARIANCE_FLOOR)
        x0 = o.robot.copy()
        x0[2] = float(wrap_angle(x0[2]))
        kf.x = x0  # 1-D state: filterpy keeps z and x 1-D too
        kf.P = kf.R.copy()
        self._kf = kf
        self._parts = PartsTracker(task)
        parts_mean, parts_cov = self._parts.reset(o, self._mean(), self._cov())
        return Estimate(self._mean(), self._cov(), parts_mean, parts_cov)

    def step(self, action: NDArray[np.floating] | None, obs: dict[str, Any]) -> Estimate:
        """Predict with the commanded ``action`` (4,), update with ``obs``.

        Parameters
        ----------
        action : (4,) ndarray
            The commanded action ``[vx, vy, ω, grip]``.
        obs : dict
            The Dict observation after the step.

        Returns
        -------
        Estimate

        Raises
        ------
        RuntimeError
            Before :meth:`reset`.
        ValueError
            When the command is withheld (``action=None``): this filter needs it.
        """
        if self._task is None or self._parts is None or self._kf is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        if action is None:
            raise ValueError(
                "FilterpyKalman needs the commanded action, but this run withholds it "
                "(action=None); use kalman with motion='random-walk' or 'closed-loop'"
            )
        kf = self._kf
        o = parse_observation(obs, self._task.n_parts)
        delta = command_displacement(action, self._task)
        kf.predict(u=delta)
        z = o.robot.copy()
        z[2] = kf.x[2] + float(wrap_angle(z[2] - kf.x[2]))  # residual z − x: wrapped heading
        kf.update(z)
        kf.x[2] = float(wrap_angle(kf.x[2]))
        kf.P = 0.5 * (kf.P + kf.P.T)  # Joseph form, symmetric up to round-off: make it exact
        mean, cov = self._mean(), self._cov()
        parts_mean, parts_cov = self._parts.step(o, mean, cov, delta)
        return Estimate(mean, cov, parts_mean, parts_cov)

    def _mean(self) -> FloatArray:
        """A copy of filterpy's state as a ``(3,)`` float array."""
        return np.array(self._kf.x, dtype=float).reshape(3)

    def _cov(self) -> FloatArray:
        """A copy of filterpy's covariance, ``(3, 3)``."""
        return np.array(self._kf.P, dtype=float)
