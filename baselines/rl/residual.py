"""Residual RL on the analytic controller: the policy corrects the controller's action.

The action the environment gets is ``clip(a_c + scale · clip(a_r, −1, 1), −1, 1)``, with
``a_c`` the :class:`~baselines.nav.NavigationController`'s action on the estimator's belief
and ``a_r`` the learned policy's output (Johannink et al. 2019, "Residual reinforcement
learning for robot control"; Silver et al. 2018, "Residual policy learning"). A residual of
zero is the controller itself, so training starts from the controller's behaviour and the
policy only has to learn what improves on it; ``scale`` bounds how far it can move away
(with ``scale < 1`` a residual cannot flip the controller's ±1 grip command). The policy
sees the controller's action as an input (the ``controller_action`` entry of the
observation, appended to the feature vector by :func:`baselines.rl.features.features`).

:class:`ResidualWrapper` goes directly above :class:`~estimators.wrapper.EstimatorWrapper`
in the training stack (``parts-bench train --residual SCALE``); at evaluation
:class:`~baselines.rl.policy.SB3Policy` runs the same controller on the harness's estimate
(a model's sidecar holds ``residual``), so a residual model plugs into the harness as any
other model does. The controller reads only the exact gripper fields of the observation when
it has an estimate, so the belief observation of training and the raw observation of the
harness give it the same input.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

__all__ = ["CONTROLLER_KEY", "ResidualWrapper", "check_scale", "combine"]

#: The observation entry that holds the controller's action ``(4,)``.
CONTROLLER_KEY = "controller_action"


def check_scale(scale: float) -> float:
    """``scale`` as a float in ``(0, 1]``, or ``ValueError`` naming the value."""
    if not (isinstance(scale, int | float) and math.isfinite(scale) and 0.0 < scale <= 1.0):
        raise ValueError(f"residual scale must be a float in (0, 1], got {scale!r}")
    return float(scale)


def combine(
    controller: NDArray[np.floating], residual: NDArray[np.floating], scale: float
) -> NDArray[np.float32]:
    """The environment's action ``clip(a_c + scale · clip(a_r, −1, 1), −1, 1)``.

    Parameters
    ----------
    controller : (4,) array_like
        The controller's action ``a_c``.
    residual : (4,) array_like
        The policy's output ``a_r`` (clipped to ``[−1, 1]`` first, as SB3 clips a
        Gaussian policy's sample to the action space).
    scale : float
        In ``(0, 1]``.

    Returns
    -------
    (4,) float32 ndarray
    """
    a_c = np.asarray(controller, dtype=np.float64).reshape(4)
    a_r = np.clip(np.asarray(residual, dtype=np.float64).reshape(4), -1.0, 1.0)
    return np.clip(a_c + scale * a_r, -1.0, 1.0).astype(np.float32)


class ResidualWrapper(gym.Wrapper):
    """The controller's action plus the policy's scaled residual (module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        An :class:`~estimators.wrapper.EstimatorWrapper` (its ``estimate`` is the
        controller's input).
    scale : float
        Largest residual per action component, in ``(0, 1]``.

    Attributes
    ----------
    controller : NavigationController
        With its defaults: the controller :class:`~baselines.rl.policy.SB3Policy` runs at
        evaluation (the sidecar records no controller settings).
    controller_action : (4,) float32 ndarray
        The controller's action for the coming step (also ``obs["controller_action"]``).
    """

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        from baselines.nav import NavigationController

        self.scale = check_scale(scale)
        self.controller = NavigationController()
        base = env.observation_space
        if not isinstance(base, spaces.Dict) or not hasattr(env, "estimate"):
            raise TypeError(
                "ResidualWrapper goes directly above EstimatorWrapper (it needs its Dict "
                f"observation and its estimate), got {type(env).__name__}"
            )
        box = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Dict({**base.spaces, CONTROLLER_KEY: box})
        self.controller_action = np.zeros(4, dtype=np.float32)

    def _with_action(self, obs: dict[str, Any]) -> dict[str, Any]:
        est = self.env.estimate  # type: ignore[attr-defined]
        self.controller_action = np.asarray(self.controller.act(est, obs), dtype=np.float32)
        return {**obs, CONTROLLER_KEY: self.controller_action.copy()}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset(obs, self.env.unwrapped.task)  # type: ignore[attr-defined]
        return self._with_action(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], SupportsFloat, bool, bool, dict[str, Any]]:
        a = combine(self.controller_action, action, self.scale)
        obs, reward, terminated, truncated, info = self.env.step(a)
        return self._with_action(obs), reward, terminated, truncated, info

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The wrapped env's reward (the residual does not change it)."""
        return self.env.compute_reward(achieved_goal, desired_goal, info)  # type: ignore[attr-defined]
