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

from baselines.rl.imitation import ExpertWrapper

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


class ResidualWrapper(ExpertWrapper):
    """The controller's action plus the policy's scaled residual (module docstring).

    The controller runs as in :class:`~baselines.rl.imitation.ExpertWrapper`; this wrapper
    adds its action to the observation and combines it with the policy's residual.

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
        self.scale = check_scale(scale)
        super().__init__(env)
        base = env.observation_space.spaces  # type: ignore[attr-defined]
        box = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Dict({**base, CONTROLLER_KEY: box})

    @property
    def controller_action(self) -> NDArray[np.float32]:
        """The controller's action for the coming step (:attr:`expert_action`)."""
        return self.expert_action

    def _label(self, obs: dict[str, Any]) -> dict[str, Any]:
        return {**super()._label(obs), CONTROLLER_KEY: self.expert_action.copy()}

    def step(self, action: Any) -> tuple[dict[str, Any], SupportsFloat, bool, bool, dict[str, Any]]:
        return super().step(combine(self.expert_action, action, self.scale))
