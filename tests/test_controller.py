"""The analytic navigation-function controller on the environment (issue 2, acceptance 3)."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import parts_env  # noqa: F401  (registers the env)
from baselines.nav import NavigationController
from baselines.policy import Policy
from leaderboard.episode import run_episode
from parts_env import control


def _rates(p: int, difficulty: str, seeds: range) -> tuple[int, int, list[int]]:
    env = gym.make("PartsRearrange-v2", n_parts=p, noise="none", difficulty=difficulty)
    ok = clean = 0
    steps = []
    for s in seeds:
        r = run_episode(env, NavigationController(), seed=s)
        ok += r.success
        clean += r.summary["collisions"] == 0
        steps.append(r.steps)
    env.close()
    return ok, clean, steps


@pytest.mark.parametrize("difficulty", ["easy", "medium", "hard"])
def test_noise_free_p3_quick(difficulty: str) -> None:
    ok, clean, _ = _rates(3, difficulty, range(8))
    assert ok == 8 and clean >= 7


def test_noise_free_p6_quick() -> None:
    ok, clean, _ = _rates(6, "medium", range(4))
    assert ok >= 3 and clean >= 3


@pytest.mark.slow
@pytest.mark.parametrize("difficulty", ["easy", "medium", "hard"])
def test_noise_free_acceptance(difficulty: str) -> None:
    """Issue 2 acceptance 3: p = 6 ≥ 95 % success and collision-free; p = 3 30/30, ≥ 29."""
    ok, clean, _ = _rates(6, difficulty, range(30))
    assert ok >= 29 and clean >= 29
    ok, clean, _ = _rates(3, difficulty, range(30))
    assert ok == 30 and clean >= 29


def test_protocol_and_closed_loop_map() -> None:
    env = gym.make("PartsRearrange-v2", n_parts=3, noise="none", difficulty="hard")
    obs, _ = env.reset(seed=4)
    ctrl = NavigationController()
    assert isinstance(ctrl, Policy)
    ctrl.reset(obs, env.unwrapped.task)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(400):
        action = ctrl.act(None, obs)
        assert action.shape == (4,) and action.dtype == np.float32
        assert np.all(np.abs(action) <= 1.0)
        sub = ctrl.subtask
        if sub is not None and sub.phase not in seen:
            seen.add(sub.phase)
            pose = obs["observation"][:3].astype(float)
            poses = pose + rng.normal(0, 0.3, (16, 3))
            mapped = ctrl.closed_loop_map(poses)
            assert mapped.shape == (16, 3)
            # the map is the law the action came from: at the observed pose it reproduces it
            if sub.phase == "engage":
                parts = obs["observation"][7:].reshape(3, 2).astype(float)
                task = env.unwrapped.task
                ref = control.closed_loop_map(pose[None], parts, task, ctrl.law, sub)[0]
                np.testing.assert_allclose(ctrl.closed_loop_map(pose[None])[0], ref)
            # its Jacobian against central differences
            jac = ctrl.closed_loop_jacobian(poses)
            h = 1e-6
            for a in range(3):
                e = np.zeros(3)
                e[a] = h
                fd = (ctrl.closed_loop_map(poses + e) - ctrl.closed_loop_map(poses - e)) / (2 * h)
                fd[:, 2] = (fd[:, 2] + np.pi / h) % (2 * np.pi / h) - np.pi / h  # unwrap θ
                good = np.all(np.isfinite(fd), axis=1)
                np.testing.assert_allclose(jac[good, :, a], fd[good], rtol=1e-4, atol=1e-4)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert seen == {"engage", "move"}
    env.close()


def test_act_before_reset_is_a_clear_error() -> None:
    with pytest.raises(RuntimeError, match="call reset"):
        NavigationController().act(None, {"observation": np.zeros(13, np.float32)})


#: A hard p = 6 arrangement (bench_loop's episode 79 of entropy 12345, rounded): the goal of
#: part 3, selected last, lies in a pocket of the placed parts 0, 1, 4 and 5 (gaps 0.85, 0.99,
#: 2.61 and 1.53 from the part at its goal); the potentials hold the robot behind the cluster.
POCKET_LAYOUT = {
    "robot": [14.34, 6.15, 2.47],
    "parts": [[20.1, 25.55], [8.25, 18.69], [4.94, 20.71], [9.38, 22.23], [20.57, 19.21],
              [12.14, 19.6]],
    "goals": [[20.18, 11.37], [20.46, 14.49], [4.9, 15.22], [17.86, 13.02], [14.73, 16.4],
              [18.01, 16.54]],
}  # fmt: skip


@pytest.mark.parametrize("detour", [True, False])
def test_detour_finishes_a_pocket(detour: bool) -> None:
    """Noise-free, the detour (a grid path after a repeated stall) places the pocketed part
    with no collision; without it the stall-escape loop does not finish in 1500 steps."""
    env = gym.make("PartsRearrange-v2", n_parts=6, noise="none", max_episode_steps=1500)
    ctrl = NavigationController(detour=detour)
    r = run_episode(env, ctrl, seed=0, options={"layout": POCKET_LAYOUT})
    env.close()
    names = [name for _, name, _ in ctrl.events]
    if detour:
        assert r.success and r.summary["collisions"] == 0
        assert "detour" in names
    else:
        assert not r.success and "detour" not in names


class _AllAtGoals:
    """An estimator that believes every part sits on its goal (true robot pose)."""

    def __init__(self, env: Any) -> None:
        from leaderboard.methods import OracleEstimator

        self._oracle = OracleEstimator(env)
        self._goals = env.unwrapped.task.goals_array

    def _fake(self, est: Any) -> Any:
        return dataclasses.replace(est, parts_mean=np.array(self._goals, dtype=float))

    def reset(self, obs: Any, task: Any, *, rng: np.random.Generator) -> Any:
        return self._fake(self._oracle.reset(obs, task, rng=rng))

    def step(self, action: Any, obs: Any) -> Any:
        return self._fake(self._oracle.step(action, obs))


def test_stop_false_never_reports_done_and_the_env_ends_the_episode() -> None:
    """``stop=False``: the all-placed stop is not reported, so the harness runs the episode
    until the env ends it; with the default the same belief is ``done`` at once."""
    from parts_env.env import PartsRearrangeEnv

    outcomes = {}
    for stop in (True, False):
        env = PartsRearrangeEnv(n_parts=2, difficulty="medium", noise="none")
        env.reset(seed=3)  # the goals, for the fake belief
        ctrl = NavigationController(stop=stop)
        res = run_episode(
            env, ctrl, _AllAtGoals(env), seed=3, estimator_rng=np.random.default_rng(3)
        )
        outcomes[stop] = (res.outcome, res.summary["steps"])
    assert outcomes[True] == ("policy_stop", 0)
    assert outcomes[False] == ("truncated", env.unwrapped.task.max_episode_steps)
    with pytest.raises(ValueError, match="stop must be True or False, got 'false'"):
        NavigationController(stop="false")  # type: ignore[arg-type]
