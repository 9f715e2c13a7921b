"""What a learned policy sees: the belief observation, normalised features, shaping.

Three pieces, each a pure function plus a thin Gymnasium wrapper around it, so that training
(wrappers around the env) and evaluation (:class:`baselines.rl.policy.SB3Policy`, fed by the
harness's estimator) build *the same* network input from the same estimate:

1. :func:`belief_observation` writes an estimate into the env's observation dict (robot pose
   and part positions replaced by the estimate, clipped to the observation bounds), exactly
   what :class:`estimators.wrapper.EstimatorWrapper` emits (a test checks the two agree).
2. :func:`features` maps that dict to the network input: ``observation`` is rescaled to
   about ``[-1, 1]`` and holds the robot position, ``cos θ, sin θ``, the gripper flag, the
   held one-hot, and per part its position, its offset from the robot (world frame) and its
   bearing in the gripper frame (``cos, sin``). No goal enters ``observation``: the goals are
   only in ``desired_goal``, so HER relabelling stays consistent. ``achieved_goal`` and
   ``desired_goal`` are the positions rescaled by the same affine map
   (:class:`FeatureWrapper` re-exports ``compute_reward`` on the rescaled goals, so HER's
   relabelled rewards equal the env's).
3. :class:`ShapingWrapper`: potential-based shaping ``F = γ Φ(s') − Φ(s)`` (Ng, Harada &
   Russell 1999: the optimal policies are unchanged) on the belief. It is *not* part of
   ``compute_reward`` (it depends on more than the goals), so it is for on-policy training
   (PPO, RecurrentPPO) only; SAC+HER uses the env's reward.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from baselines.rl.imitation import SUBTASK_KEY
from baselines.rl.residual import CONTROLLER_KEY
from estimators.wrapper import belief_observation
from parts_env.geometry import goal_distances
from parts_env.spaces import action_velocity
from parts_env.task import Task

__all__ = [
    "FeatureWrapper",
    "ShapingWrapper",
    "belief_observation",
    "feature_size",
    "feature_space",
    "features",
    "potential",
]

ObsDict = dict[str, NDArray[np.float32]]


def _frame(task: Task) -> tuple[NDArray[np.float64], float]:
    """Centre ``(2,)`` and half-extent of the workspace (the rescaling of positions)."""
    x0, y0, x1, y1 = task.workspace
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2]), max(x1 - x0, y1 - y0) / 2


def feature_size(n_parts: int, controller_action: bool = False, subtask: bool = False) -> int:
    """Length of the ``observation`` feature vector: ``5 + p + 6 p`` (``+ 4`` with the
    controller's action of a residual policy, :mod:`baselines.rl.residual`; ``+ p + 6``
    with the controller's subtask, :mod:`baselines.rl.imitation`)."""
    extra = (4 if controller_action else 0) + (n_parts + 6 if subtask else 0)
    return 5 + n_parts + 6 * n_parts + extra


def feature_space(
    task: Task, controller_action: bool = False, subtask: bool = False
) -> spaces.Dict:
    """Observation space of :func:`features` (bounds wide enough for the sensor range;
    ``controller_action``: the input of a residual policy; ``subtask``: the controller's
    subtask)."""
    p = task.n_parts
    centre, half = _frame(task)
    lo = (np.asarray(task.sensor_low) - centre) / half
    hi = (np.asarray(task.sensor_high) - centre) / half
    span = float(np.max(hi - lo))
    lim = float(max(np.max(np.abs(lo)), np.max(np.abs(hi)), span)) + 1.0
    n = feature_size(p, controller_action, subtask)
    goal = spaces.Box(-lim, lim, shape=(2 * p,), dtype=np.float32)
    return spaces.Dict(
        {
            "observation": spaces.Box(-lim, lim, shape=(n,), dtype=np.float32),
            "achieved_goal": goal,
            "desired_goal": spaces.Box(-lim, lim, shape=(2 * p,), dtype=np.float32),
        }
    )


def features(obs: dict[str, Any], task: Task) -> ObsDict:
    """Network input from a (belief) observation dict; see the module docstring.

    Parameters
    ----------
    obs : dict
        ``observation`` ``(4 + 3p,)``, ``achieved_goal`` ``(2p,)``, ``desired_goal`` ``(2p,)``;
        optionally ``controller_action`` ``(4,)`` (a residual policy's input,
        :mod:`baselines.rl.residual`) and ``controller_subtask`` ``(p + 6,)``
        (:mod:`baselines.rl.imitation`), appended as they are to the feature vector.
    task : Task

    Returns
    -------
    dict
        ``observation`` ``(5 + 7p,)`` (``4`` more with ``controller_action``, ``p + 6``
        more with ``controller_subtask``),
        ``achieved_goal`` ``(2p,)``, ``desired_goal`` ``(2p,)``, float32.
    """
    p = task.n_parts
    centre, half = _frame(task)
    o = np.asarray(obs["observation"], dtype=np.float64)
    r = o[0:2]
    th = float(o[2])
    c, s = math.cos(th), math.sin(th)
    parts = o[4 + p :].reshape(p, 2)
    rel = parts - r  # (p, 2) world frame
    # bearing of each part in the gripper frame
    bx = c * rel[:, 0] + s * rel[:, 1]
    by = -s * rel[:, 0] + c * rel[:, 1]
    nrm = np.hypot(bx, by)
    nrm = np.where(nrm > 1e-9, nrm, 1.0)
    per_part = np.concatenate(
        [(parts - centre) / half, rel / half, np.stack([bx / nrm, by / nrm], axis=1)], axis=1
    )  # (p, 6)
    vec = np.concatenate([(r - centre) / half, [c, s, o[3]], o[4 : 4 + p], per_part.reshape(-1)])
    if CONTROLLER_KEY in obs:
        vec = np.concatenate([vec, np.asarray(obs[CONTROLLER_KEY], dtype=np.float64)])
    if SUBTASK_KEY in obs:
        vec = np.concatenate([vec, np.asarray(obs[SUBTASK_KEY], dtype=np.float64)])
    ag = (np.asarray(obs["achieved_goal"], dtype=np.float64).reshape(p, 2) - centre) / half
    dg = (np.asarray(obs["desired_goal"], dtype=np.float64).reshape(p, 2) - centre) / half
    return {
        "observation": vec.astype(np.float32),
        "achieved_goal": ag.reshape(-1).astype(np.float32),
        "desired_goal": dg.reshape(-1).astype(np.float32),
    }


def _unscale(x: Any, task: Task) -> NDArray[np.float64]:
    centre, half = _frame(task)
    a = np.asarray(x, dtype=np.float64)
    flat_c = np.tile(centre, a.shape[-1] // 2)
    return a * half + flat_c


class FeatureWrapper(gym.Wrapper):
    """Replace the observation by :func:`features`; scale the reward by ``reward_scale``.

    ``compute_reward(ag, dg, info)`` takes the *rescaled* goals and returns
    ``reward_scale ·`` the env's reward of the unscaled ones (vectorised), so
    ``reward == compute_reward(obs["achieved_goal"], obs["desired_goal"], info)`` holds when
    nothing between the env and this wrapper adds to the reward.
    """

    def __init__(self, env: gym.Env, reward_scale: float = 1.0) -> None:
        super().__init__(env)
        if not (math.isfinite(reward_scale) and reward_scale > 0):
            raise ValueError(f"reward_scale must be a finite float > 0, got {reward_scale!r}")
        self.reward_scale = float(reward_scale)
        base = env.observation_space
        with_action = isinstance(base, spaces.Dict) and CONTROLLER_KEY in base.spaces
        with_subtask = isinstance(base, spaces.Dict) and SUBTASK_KEY in base.spaces
        task = env.unwrapped.task  # type: ignore[attr-defined]
        self.observation_space = feature_space(task, with_action, with_subtask)

    def _task(self) -> Task:
        return self.env.unwrapped.task  # type: ignore[attr-defined]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsDict, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return features(obs, self._task()), info

    def step(self, action: Any) -> tuple[ObsDict, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return (
            features(obs, self._task()),
            float(reward) * self.reward_scale,
            terminated,
            truncated,
            info,
        )

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """``reward_scale ·`` the env's reward of the unscaled goals (vectorised)."""
        task = self._task()
        out = self.env.unwrapped.compute_reward(  # type: ignore[attr-defined]
            _unscale(achieved_goal, task), _unscale(desired_goal, task), info
        )
        if isinstance(out, float):
            return out * self.reward_scale
        return (np.asarray(out) * self.reward_scale).astype(np.float32)


def potential(
    obs: dict[str, Any],
    task: Task,
    *,
    w_goal: float = 1.0,
    w_bearing: float = 1.0,
    grasp_bonus: float = 2.0,
) -> float:
    """Shaping potential ``Φ`` of a (belief) observation, in workspace units.

    ``Φ = −w_goal Σ_i ||b_i − g_i|| − [no unplaced part held] (gap_t + w_bearing (1 − cos β_t)
    + grasp_bonus)``, with ``t`` the unplaced part nearest to the robot (perceived distance to
    its goal above ``task.goal_tol``; the held part excluded), ``gap_t = max(||r − b_t|| −
    c_rt, 0)`` and ``β_t`` its bearing from the gripper heading; the bracket is 0 when every
    part is placed. Grasping an unplaced part raises ``Φ`` by at least ``grasp_bonus`` and
    releasing it lowers ``Φ`` by as much (no reward for toggling the gripper); holding a part
    that is already placed earns nothing, so releasing it costs nothing (for p >= 2).
    """
    p = task.n_parts
    o = np.asarray(obs["observation"], dtype=np.float64)
    r, th = o[0:2], float(o[2])
    onehot = o[4 : 4 + p]
    held = int(np.argmax(onehot)) if np.max(onehot, initial=0.0) > 0.5 else None
    parts = o[4 + p :].reshape(p, 2)
    goals = np.asarray(obs["desired_goal"], dtype=np.float64).reshape(p, 2)
    dist = goal_distances(parts, goals)
    phi = -w_goal * float(dist.sum())
    unplaced = dist > task.goal_tol
    if held is None or not unplaced[held]:
        if held is not None:
            unplaced[held] = False
        open_ = np.flatnonzero(unplaced)
        if open_.size:
            rel = parts[open_] - r
            d = np.hypot(rel[:, 0], rel[:, 1])
            k = int(np.argmin(d))
            t = int(open_[k])
            gap = max(float(d[k]) - float(task.robot_part_contact[t]), 0.0)
            bearing = math.atan2(float(rel[k, 1]), float(rel[k, 0])) - th
            phi -= gap + w_bearing * (1.0 - math.cos(bearing)) + grasp_bonus
    return phi


class ShapingWrapper(gym.Wrapper):
    """Training reward ``env_weight · r + scale · (γ Φ(s') − Φ(s)) + success_bonus · [term]
    − path_cost · τ ||u_xy||``.

    Wrap the *belief* env (below :class:`FeatureWrapper`): ``Φ`` reads the belief dict
    (:func:`potential`). ``Φ`` of a terminal state is 0 (Ng et al.'s condition for an
    unchanged optimum with episodic tasks); a truncation keeps ``Φ(s')``. Termination is
    success in this env, so ``success_bonus`` rewards what the benchmark scores.
    ``env_weight`` down-weights the env's dense reward (``−mean distance`` per step): at
    full weight it dwarfs the shaping term and the value function's error swamps the
    advantage of approaching the part (measured: no learning in 150k steps; docs/RL.md).
    ``path_cost`` charges the commanded step length ``τ ||u_xy||`` (workspace units, from
    the action this wrapper is given: not for a residual policy, whose action is not the
    command); the benchmark's ``dry`` is the path the robot truly drives.
    """

    def __init__(
        self,
        env: gym.Env,
        gamma: float = 0.99,
        scale: float = 1.0,
        env_weight: float = 1.0,
        success_bonus: float = 0.0,
        path_cost: float = 0.0,
        **potential_kwargs: float,
    ) -> None:
        super().__init__(env)
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")
        if not (math.isfinite(path_cost) and path_cost >= 0.0):
            raise ValueError(f"path_cost must be a finite number >= 0, got {path_cost!r}")
        self.path_cost = float(path_cost)
        self.gamma = float(gamma)
        self.scale = float(scale)
        self.env_weight = float(env_weight)
        self.success_bonus = float(success_bonus)
        self.potential_kwargs = dict(potential_kwargs)
        self._phi = 0.0

    def _potential(self, obs: dict[str, Any]) -> float:
        task = self.env.unwrapped.task  # type: ignore[attr-defined]
        return potential(obs, task, **self.potential_kwargs)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsDict, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._phi = self._potential(obs)
        return obs, info

    def step(self, action: Any) -> tuple[ObsDict, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi = 0.0 if terminated else self._potential(obs)
        shaping = self.scale * (self.gamma * phi - self._phi)
        self._phi = phi
        info = dict(info)
        info["shaping"] = shaping
        total = self.env_weight * float(reward) + shaping
        if self.path_cost:
            task = self.env.unwrapped.task  # type: ignore[attr-defined]
            u = action_velocity(action, task)
            total -= self.path_cost * task.tau * math.hypot(float(u[0]), float(u[1]))
        if terminated:
            total += self.success_bonus
        return obs, total, terminated, truncated, info

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The env's reward (without shaping: it is not a function of the goals alone)."""
        return self.env.unwrapped.compute_reward(  # type: ignore[attr-defined]
            achieved_goal, desired_goal, info
        )
