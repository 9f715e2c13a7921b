"""The policy protocol (docs/DESIGN.md, "Key interfaces"): what the harness, the env wrappers and
RL baselines call."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from parts_env.task import Task

__all__ = ["Policy"]


@runtime_checkable
class Policy(Protocol):
    """Anything that maps the current estimate (and observation) to an action.

    ``reset(obs, task)`` is called once per episode with the first observation and the
    episode's :class:`~parts_env.task.Task`; ``act(estimate, obs)`` returns a ``(4,)`` action
    in ``[-1, 1]`` (``vx, vy, ω, grip``). ``estimate`` has at least ``robot_mean`` ``(3,)``
    and ``parts_mean`` ``(p, 2)`` (an :class:`estimators.Estimate`).
    """

    def reset(self, obs: dict[str, NDArray[np.float32]], task: Task) -> None:
        """Start an episode."""
        ...

    def act(self, estimate: Any, obs: dict[str, NDArray[np.float32]]) -> NDArray[np.float32]:
        """Return the action for this step."""
        ...
