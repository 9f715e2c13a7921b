"""A method's parts, built from their specs: the policy, the estimator, and the harness's
true-state reference (``oracle``), with a suite's defaults passed where they apply.

Both truths' episode functions use these (:mod:`leaderboard.evaluate` for the environment,
:mod:`leaderboard.eq9` for the seed's eq. 9), and so does ``parts-bench episode``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.base import (
    Estimate,
)
from estimators.model import VARIANCE_FLOOR
from leaderboard.factory import builder
from leaderboard.isolation import is_plugin, remote
from parts_env.task import Task

__all__ = ["OracleEstimator", "build_estimator", "build_policy"]


class OracleEstimator:
    """Harness-internal reference: the true state as the estimate (never a real method)."""

    def __init__(self, env: Any) -> None:
        self._env = env.unwrapped

    def _estimate(self) -> Estimate:
        st = self._env.true_state()
        task: Task = self._env.task
        floor = VARIANCE_FLOOR
        p = task.n_parts
        return Estimate(
            robot_mean=np.asarray(st.robot, dtype=float),
            robot_cov=floor * np.eye(3),
            parts_mean=np.asarray(st.parts, dtype=float),
            parts_cov=np.broadcast_to(floor * np.eye(2), (p, 2, 2)).copy(),
        )

    def reset(self, obs: Any, task: Task, *, rng: np.random.Generator) -> Estimate:
        return self._estimate()

    def step(self, action: Any, obs: Any) -> Estimate:
        return self._estimate()


def build_estimator(
    spec: str,
    kwargs: dict[str, Any],
    env: Any,
    defaults: dict[str, Any] | None = None,
    *,
    isolate: bool = True,
) -> Any:
    """The estimator of a method (``raw`` and the built-ins, third-party specs, ``oracle``).

    ``defaults`` (suite settings such as ``n_particles``) are passed only where the class
    accepts them; ``kwargs`` (the method's own) always are, so a typo fails loudly. A
    third-party spec is built in its own process (:mod:`leaderboard.isolation`) unless
    ``isolate`` is False; this process then never imports it.
    """
    if isolate and is_plugin(spec):
        return remote("estimator", spec, dict(kwargs), defaults)
    if spec == "oracle":
        return OracleEstimator(env)
    return builder("estimator", spec, kwargs, defaults)[0]()


def build_policy(
    spec: str,
    kwargs: dict[str, Any] | None = None,
    defaults: dict[str, Any] | None = None,
    *,
    isolate: bool = True,
) -> Any:
    """The policy of a method: ``nav``, ``module:Class``, ``path.py:Class`` or an SB3 model.

    ``defaults`` (a suite's ``[policy_defaults]``, e.g. the controller's ``placement`` rule)
    go to a policy class that accepts them; ``kwargs`` (the method's own) always do. A
    third-party class is built in its own process (:mod:`leaderboard.isolation`) unless
    ``isolate`` is False.
    """
    kwargs = dict(kwargs or {})
    if isolate and is_plugin(spec):
        return remote("policy", spec, kwargs, defaults)
    return builder("policy", spec, kwargs, defaults)[0]()
