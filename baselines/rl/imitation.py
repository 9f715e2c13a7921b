"""DAgger from the analytic controller: a warm start for PPO on the belief.

Dataset Aggregation (Ross, Gordon & Bagnell 2011, "A reduction of imitation learning and
structured prediction to no-regret online learning"): round 0 lets the
:class:`~baselines.nav.NavigationController` drive and records, at every step, the network
input the policy would see and the controller's action; every later round lets the policy
drive and records the controller's action on the states the *policy* reaches (its own
mistakes included, which plain behaviour cloning never sees). After each round the policy is
fitted to all the pairs so far. The controller runs on the same belief as the policy
(:class:`ExpertWrapper`, directly above :class:`~estimators.wrapper.EstimatorWrapper`), so
it labels with what it would do given what the policy knows, never the truth.

The fit regresses the Gaussian policy's mean on the controller's motion (``vx, vy, ω``,
clipped to the action box) by least squares and fits its grip output, a binary decision
the env reads by its sign, by a class-balanced hinge loss (the controller closes on a few
steps of an episode, so least squares on ``±1`` would learn "never close"); the value head
regresses on the discounted return of the training reward along the recorded episodes, so
that PPO, which starts from here, starts with a critic too. The
policy's log-std is left as the hyperparameters set it. ``parts-bench train --dagger
ROUNDS`` runs it before PPO; the sidecar records each round (docs/RL.md, "DAgger").
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BC_BATCH",
    "BC_EPOCHS",
    "BC_LR",
    "SUBTASK_KEY",
    "DaggerRound",
    "ExpertWrapper",
    "dagger",
    "subtask_features",
    "subtask_size",
]

#: The observation entry that holds the controller's subtask ``(p + 6,)``.
SUBTASK_KEY = "controller_subtask"

#: Passes over the aggregated data after each round.
BC_EPOCHS = 30
#: Minibatch size of the fit.
BC_BATCH = 256
#: Adam's learning rate of the fit (its own optimizer; PPO's is untouched).
BC_LR = 1e-3
#: The grip's index in the action ``(vx, vy, ω, grip)``.
GRIP = 3


def subtask_size(n_parts: int) -> int:
    """Length of :func:`subtask_features`: ``p + 6``."""
    return n_parts + 6


def subtask_features(controller: Any, belief: dict[str, Any], task: Any) -> NDArray[np.float32]:
    """The controller's current subtask as network input ``(p + 6,)``: the one-hot of its
    target part ``t`` (zeros without one), ``[phase == "engage", phase == "move"]``, then
    the believed offsets ``b_t − r`` (robot to part) and ``g_t − b_t`` (part to goal) in the
    world frame, divided by the workspace's half-extent (zeros without a target).

    Read after ``controller.act``: it describes the subtask that step's action came from.

    Parameters
    ----------
    controller : NavigationController
    belief : dict
        The belief observation (``observation`` ``(4 + 3p,)``, ``desired_goal`` ``(2p,)``).
    task : Task
    """
    p = task.n_parts
    out = np.zeros(subtask_size(p), dtype=np.float32)
    out[p] = controller.phase == "engage"
    out[p + 1] = controller.phase == "move"
    target = controller.target
    if target is None:
        return out
    t = int(target)
    x0, y0, x1, y1 = task.workspace
    half = max(x1 - x0, y1 - y0) / 2  # features._frame's scale (features imports this module)
    o = np.asarray(belief["observation"], dtype=np.float64)
    part = o[4 + p + 2 * t : 4 + p + 2 * t + 2]
    goal = np.asarray(belief["desired_goal"], dtype=np.float64)[2 * t : 2 * t + 2]
    out[t] = 1.0
    out[p + 2 : p + 4] = (part - o[0:2]) / half
    out[p + 4 : p + 6] = (goal - part) / half
    return out


class ExpertWrapper(gym.Wrapper):
    """The analytic controller's action on the estimator's belief, for the coming step.

    Goes directly above :class:`~estimators.wrapper.EstimatorWrapper` (it needs its Dict
    observation and its ``estimate``). Actions pass through unchanged. With ``subtask``
    the observation gains :data:`SUBTASK_KEY`, the controller's subtask
    (:func:`subtask_features`), which :func:`baselines.rl.features.features` appends to the
    feature vector: a policy conditioned on which part the controller would work on, and
    how (``parts-bench train --subtask``).

    Attributes
    ----------
    controller : NavigationController
        With its defaults.
    expert_action : (4,) float32 ndarray
        What the controller would do now (after ``reset`` and after each ``step``).
    """

    def __init__(self, env: gym.Env, subtask: bool = False) -> None:
        super().__init__(env)
        from baselines.nav import NavigationController

        if not isinstance(env.observation_space, gym.spaces.Dict) or not hasattr(env, "estimate"):
            raise TypeError(
                f"{type(self).__name__} goes directly above EstimatorWrapper (it needs its "
                f"Dict observation and its estimate), got {type(env).__name__}"
            )
        self.controller = NavigationController()
        self.expert_action = np.zeros(4, dtype=np.float32)
        self.subtask = bool(subtask)
        if self.subtask:
            n = subtask_size(env.unwrapped.task.n_parts)  # type: ignore[attr-defined]
            box = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
            self.observation_space = gym.spaces.Dict(
                {**env.observation_space.spaces, SUBTASK_KEY: box}
            )

    def _label(self, obs: dict[str, Any]) -> dict[str, Any]:
        est = self.env.estimate  # type: ignore[attr-defined]
        self.expert_action = np.asarray(self.controller.act(est, obs), dtype=np.float32)
        if not self.subtask:
            return obs
        task = self.env.unwrapped.task  # type: ignore[attr-defined]
        return {**obs, SUBTASK_KEY: subtask_features(self.controller, obs, task)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset(obs, self.env.unwrapped.task)  # type: ignore[attr-defined]
        return self._label(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._label(obs), reward, terminated, truncated, info

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> Any:
        """The wrapped env's reward (the controller does not change it)."""
        return self.env.compute_reward(achieved_goal, desired_goal, info)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class DaggerRound:
    """One round: who drove, how often the episodes succeeded, the data and the fit."""

    round: int
    driver: str  # "controller" or "policy"
    episodes: int
    success: float
    steps: int
    dataset: int
    loss_action: float
    loss_value: float
    cpu_time_s: float


class _Data:
    """The aggregated ``(observation, controller action, return)`` triples."""

    def __init__(self) -> None:
        self.obs: list[dict[str, NDArray[np.float32]]] = []
        self.actions: list[NDArray[np.float32]] = []
        self.returns: list[float] = []

    def add_episode(
        self,
        obs: list[dict[str, NDArray[np.float32]]],
        actions: list[NDArray[np.float32]],
        rewards: list[float],
        gamma: float,
    ) -> None:
        g, returns = 0.0, []
        for r in reversed(rewards):
            g = r + gamma * g
            returns.append(g)
        self.obs.extend(obs)
        self.actions.extend(actions)
        self.returns.extend(reversed(returns))


def _rollouts(
    model: Any, env: gym.Env, data: _Data, episodes: int, first_seed: int, expert_drives: bool
) -> tuple[float, int]:
    """Run ``episodes`` episodes (reset seeds ``first_seed + k``), adding to ``data``;
    returns the success rate and the steps taken."""
    gamma = float(getattr(model, "gamma", 0.99))
    successes, steps = 0, 0
    for k in range(episodes):
        obs, _ = env.reset(seed=first_seed + k)
        ep_obs, ep_act, ep_rew = [], [], []
        done, info = False, dict[str, Any]()
        while not done:
            label = np.asarray(env.get_wrapper_attr("expert_action"), dtype=np.float32).copy()
            ep_obs.append({key: np.array(v, copy=True) for key, v in obs.items()})
            ep_act.append(label)
            if expert_drives:
                action = label
            else:
                action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            ep_rew.append(float(reward))
            done = bool(terminated or truncated)
        data.add_episode(ep_obs, ep_act, ep_rew, gamma)
        successes += bool(info.get("is_success", False))
        steps += len(ep_rew)
    return successes / max(episodes, 1), steps


def _grip_weights(grip: NDArray[np.float32]) -> NDArray[np.float32]:
    """Class-balanced weights of the grip labels ``(n,)``: each sign's steps weigh ``n / 2``
    together (a sign that never occurs gets none)."""
    close = grip > 0
    n, k = len(grip), int(close.sum())
    w_close = n / (2.0 * k) if k else 0.0
    w_open = n / (2.0 * (n - k)) if n - k else 0.0
    return np.where(close, w_close, w_open).astype(np.float32)


def _fit(model: Any, data: _Data, generator: Any) -> tuple[float, float]:
    """Fit the policy's mean to the controller's actions (least squares on the motion, a
    class-balanced hinge on the grip's sign) and its value to the returns
    (:data:`BC_EPOCHS` passes, Adam at :data:`BC_LR`); the last epoch's mean losses
    (action: motion + grip, value)."""
    import torch
    import torch.nn.functional as F

    policy = model.policy
    obs = {k: torch.as_tensor(np.stack([o[k] for o in data.obs])) for k in data.obs[0]}
    low, high = model.action_space.low, model.action_space.high
    actions = np.clip(np.stack(data.actions), low, high)
    target = torch.as_tensor(actions, dtype=torch.float32)
    sign = torch.where(target[:, GRIP] > 0, 1.0, -1.0)
    weight = torch.as_tensor(_grip_weights(actions[:, GRIP]))
    motion = [i for i in range(target.shape[1]) if i != GRIP]
    returns = torch.as_tensor(np.asarray(data.returns, dtype=np.float32))
    optimizer = torch.optim.Adam(policy.parameters(), lr=BC_LR)
    n = len(target)
    policy.set_training_mode(True)
    last = (float("nan"), float("nan"))
    for _ in range(BC_EPOCHS):
        perm = torch.randperm(n, generator=generator)
        sums, batches = np.zeros(2), 0
        for i in range(0, n, BC_BATCH):
            idx = perm[i : i + BC_BATCH]
            batch = {k: v[idx] for k, v in obs.items()}
            mean = policy.get_distribution(batch).distribution.mean
            value = policy.predict_values(batch).flatten()
            hinge = torch.relu(1.0 - sign[idx] * mean[:, GRIP]) * weight[idx]
            loss_a = F.mse_loss(mean[:, motion], target[idx][:, motion]) + hinge.mean()
            loss_v = F.mse_loss(value, returns[idx])
            optimizer.zero_grad()
            (loss_a + loss_v).backward()
            optimizer.step()
            sums += (float(loss_a.detach()), float(loss_v.detach()))
            batches += 1
        last = (sums[0] / batches, sums[1] / batches)
    policy.set_training_mode(False)
    return last


def dagger(
    model: Any,
    env: gym.Env,
    *,
    rounds: int,
    episodes: int,
    seed: int,
    progress: bool = False,
) -> list[DaggerRound]:
    """Warm-start ``model``'s policy and value by DAgger from the controller (module docstring).

    Parameters
    ----------
    model : stable_baselines3.PPO
        With a Gaussian (``Box``) policy on ``env``'s observation space.
    env : gymnasium.Env
        The training stack with an :class:`ExpertWrapper` (``make_env(..., expert=True)``).
    rounds : int
        ``>= 1``: round 0 is the controller's, rounds ``1 .. rounds − 1`` the policy's.
    episodes : int
        ``>= 1`` episodes per round.
    seed : int
        Episode ``k`` of round ``j`` resets with ``seed + j · episodes + k``; the fit's
        minibatch order comes from a torch generator seeded with ``seed``.
    progress : bool
        Print one line per round.

    Returns
    -------
    list of DaggerRound
    """
    import torch

    if rounds < 1 or episodes < 1:
        raise ValueError(
            f"dagger needs rounds >= 1 and episodes >= 1, got rounds={rounds}, episodes={episodes}"
        )
    generator = torch.Generator().manual_seed(int(seed))
    data, out = _Data(), []
    for j in range(rounds):
        cpu0 = time.process_time()
        success, steps = _rollouts(model, env, data, episodes, seed + j * episodes, j == 0)
        loss_a, loss_v = _fit(model, data, generator)
        out.append(
            DaggerRound(
                round=j,
                driver="controller" if j == 0 else "policy",
                episodes=episodes,
                success=round(success, 4),
                steps=steps,
                dataset=len(data.actions),
                loss_action=round(loss_a, 5),
                loss_value=round(loss_v, 5),
                cpu_time_s=round(time.process_time() - cpu0, 1),
            )
        )
        if progress:
            r = out[-1]
            print(
                f"dagger round {j} ({r.driver} drives): success {r.success:.2f}, "
                f"{r.steps} steps, {r.dataset} pairs, action loss {r.loss_action:.4f}",
                flush=True,
            )
    return out
