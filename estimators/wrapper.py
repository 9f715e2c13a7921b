"""``EstimatorWrapper``: a Gymnasium wrapper that replaces the perceived state by a belief.

The wrapper feeds every observation and the commanded action to an estimator and writes the
estimate back into the observation: the robot pose and the part positions in
``observation``, and ``achieved_goal``. The reward is recomputed from the estimated
``achieved_goal`` (so ``reward == compute_reward(obs["achieved_goal"], obs["desired_goal"],
info)`` holds, as Stable-Baselines3 and HER require) and ``compute_reward`` is re-exported
(Gymnasium 1.x wrappers do not forward attributes).

Randomness: the estimator draws from the wrapper's *own* stream, never from the env's
``np_random``. With ``reset(seed=s)`` the stream is ``SeedSequence(s, spawn_key=(3,))``, a
sibling of the env's layout, measurement and actuation streams (spawn keys 0-2) and
independent of them, re-seeds the wrapper's generator, and each episode's estimator gets a
child spawned from that generator; an unseeded reset spawns the next child (the generator is
seeded by the constructor's ``seed`` until the first seeded reset), so episodes after one
seeded reset are reproducible.

Examples
--------
>>> import gymnasium as gym
>>> import parts_env
>>> from estimators.wrapper import EstimatorWrapper
>>> env = EstimatorWrapper(gym.make("PartsRearrange-v2", n_parts=2), "kalman")
>>> obs, info = env.reset(seed=0)
>>> obs["achieved_goal"].shape, env.estimate.robot_cov.shape
((4,), (3, 3))
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate, make_estimator, validate_estimate
from parts_env.env import ENV_STREAMS, side_stream
from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = ["ESTIMATOR_SPAWN_KEY", "EstimatorWrapper", "belief_observation"]

#: Spawn key of the estimator stream under the reset seed (the env uses 0, 1, 2): the key of
#: :func:`parts_env.env.side_stream`.
ESTIMATOR_SPAWN_KEY = len(ENV_STREAMS)


def belief_observation(
    obs: dict[str, Any], estimate: Any, task: Task, space: gym.spaces.Dict
) -> tuple[dict[str, NDArray[np.float32]], int]:
    """The observation dict with the estimate written in (what ``EstimatorWrapper`` emits).

    Parameters
    ----------
    obs : dict
        The env's observation (noisy readings; gripper flag and held one-hot are exact).
    estimate : Estimate
        ``robot_mean`` ``(3,)`` and ``parts_mean`` ``(p, 2)``.
    task : Task
        The episode's task (``n_parts``).
    space : gymnasium.spaces.Dict
        The env's observation space (the estimate is clipped to its bounds).

    Returns
    -------
    (dict, int)
        The belief observation and the number of clipped entries.
    """
    p = task.n_parts
    flat = np.asarray(obs["observation"], dtype=np.float64).copy()
    flat[0:2] = np.asarray(estimate.robot_mean, dtype=float)[:2]
    flat[2] = float(wrap_angle(float(estimate.robot_mean[2])))
    flat[4 + p :] = np.asarray(estimate.parts_mean, dtype=float).reshape(-1)
    box = space["observation"]
    assert isinstance(box, gym.spaces.Box)
    out = np.clip(flat, box.low, box.high)
    saturated = int(np.count_nonzero(out != flat))
    new_obs = {
        "observation": out.astype(np.float32),
        "achieved_goal": out[4 + p :].astype(np.float32),
        "desired_goal": np.asarray(obs["desired_goal"], dtype=np.float32).copy(),
    }
    return new_obs, saturated


class EstimatorWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace the noisy readings in the observation by an estimator's belief.

    Parameters
    ----------
    env : gymnasium.Env
        A ``PartsRearrange`` env (any wrappers below this one).
    estimator : str or Estimator
        A built-in name (``raw``, ``kalman``, ``sir-pf``, ``opt-pf``), a
        ``"package.module:Class"`` / ``"path/to/file.py:Class"`` spec, or an estimator object.
    estimator_kwargs : dict, optional
        Keyword arguments for a named estimator (e.g. ``{"n_particles": 100}``).
    seed : int, optional
        Seed of the wrapper's generator, used for unseeded resets.

    Notes
    -----
    The last :class:`~estimators.Estimate` (covariances, particles) is ``wrapper.estimate``;
    ``info`` gains ``estimate_ess`` and ``estimate_resampled`` (None for non-particle
    filters) and ``estimate_saturated``; none of it holds truth. An estimate outside the
    observation bounds (a particle mean beyond the sensor range) is saturated to the bounds
    and counted in ``info["estimate_saturated"]``. Only the ``control-input`` motion model
    can run here: ``closed-loop`` needs the analytic controller, which a learned policy is
    not.
    """

    def __init__(
        self,
        env: gym.Env,
        estimator: Any = "opt-pf",
        estimator_kwargs: dict[str, Any] | None = None,
        *,
        seed: int | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, estimator=estimator, estimator_kwargs=estimator_kwargs, seed=seed
        )
        gym.Wrapper.__init__(self, env)
        if isinstance(estimator, str):
            estimator = make_estimator(estimator, **(estimator_kwargs or {}))
        elif estimator_kwargs:
            raise TypeError("estimator_kwargs is only for an estimator given by name")
        if not (hasattr(estimator, "reset") and hasattr(estimator, "step")):
            raise TypeError(
                f"estimator must have reset(obs, task, *, rng) and step(action, obs), got "
                f"{type(estimator).__name__}"
            )
        if getattr(estimator, "motion", "control-input") == "closed-loop":
            raise ValueError(
                "the closed-loop motion model needs the analytic controller's map and cannot "
                "run inside EstimatorWrapper; use motion='control-input'"
            )
        self.estimator = estimator
        self._rng = np.random.default_rng(seed)
        self.estimate: Estimate | None = None
        if not isinstance(env.observation_space, gym.spaces.Dict):
            raise TypeError(
                "EstimatorWrapper needs the env's goal-conditioned Dict observation space, got "
                f"{type(env.observation_space).__name__}"
            )

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = np.random.default_rng(side_stream(seed))
        rng = self._rng.spawn(1)[0]
        task = self.env.unwrapped.task  # type: ignore[attr-defined]
        est = self.estimator.reset(obs, task, rng=rng)
        return self._belief(obs, info, est)

    def step(
        self, action: Any
    ) -> tuple[dict[str, NDArray[np.float32]], SupportsFloat, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        est = self.estimator.step(np.asarray(action), obs)
        new_obs, info = self._belief(obs, info, est)
        reward = self.compute_reward(new_obs["achieved_goal"], new_obs["desired_goal"], info)
        return new_obs, float(reward), terminated, truncated, info

    def compute_reward(
        self, achieved_goal: NDArray[Any], desired_goal: NDArray[Any], info: Any
    ) -> Any:
        """The env's reward on the (estimated) achieved goal; vectorised like the env's."""
        return self.env.unwrapped.compute_reward(  # type: ignore[attr-defined]
            achieved_goal, desired_goal, info
        )

    # ------------------------------------------------------------------ helpers
    def _belief(
        self, obs: dict[str, NDArray[np.float32]], info: dict[str, Any], est: Estimate
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, Any]]:
        task = self.env.unwrapped.task  # type: ignore[attr-defined]
        est = validate_estimate(est, task.n_parts)
        self.estimate = est
        new_obs, saturated = belief_observation(obs, est, task, self.env.observation_space)  # type: ignore[arg-type]
        info = dict(info)
        info["estimate_ess"] = None if est.ess is None else float(est.ess)
        info["estimate_resampled"] = None if est.resampled is None else bool(est.resampled)
        info["estimate_saturated"] = saturated
        if hasattr(self.env.unwrapped, "set_overlay"):
            self.env.unwrapped.set_overlay(est)
        return new_obs, info
