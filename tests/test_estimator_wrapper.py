"""EstimatorWrapper: belief in the observation, own RNG stream, checkers, reward contract."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import parts_env  # noqa: F401
from estimators.wrapper import EstimatorWrapper

ENV_ID = "PartsRearrange-v2"


@pytest.mark.parametrize("name", ["raw", "kalman", "sir-pf", "opt-pf"])
def test_gymnasium_checker_and_reward_contract(name: str) -> None:
    env = EstimatorWrapper(gym.make(ENV_ID, n_parts=3, noise="high"), name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on wrappers
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs in env.observation_space
    for _ in range(20):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        assert obs in env.observation_space
        assert reward == float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        np.testing.assert_array_equal(obs["achieved_goal"], obs["observation"][4 + 3 :])
    env.close()


def test_sb3_checker_on_wrapper() -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = EstimatorWrapper(gym.make(ENV_ID, n_parts=2, noise="medium").unwrapped, "opt-pf")
    sb3_checker.check_env(env, warn=True)


def test_belief_replaces_readings_and_filter_helps() -> None:
    """The observation carries the estimate; the Kalman belief is closer to the truth."""
    errs: dict[str, list[float]] = {"raw": [], "kalman": []}
    for name in errs:
        env = EstimatorWrapper(gym.make(ENV_ID, n_parts=2, noise="high"), name)
        obs, _ = env.reset(seed=11)
        for _ in range(60):
            obs, *_ = env.step(np.array([0.3, 0.1, 0.0, -1.0], np.float32))
            truth = env.unwrapped.true_state()
            errs[name].append(float(np.hypot(*(obs["observation"][:2] - truth.robot[:2]))))
            est = env.estimate
            assert est is not None
            np.testing.assert_allclose(obs["observation"][:2], est.robot_mean[:2], atol=1e-4)
    assert np.mean(errs["kalman"][10:]) < 0.7 * np.mean(errs["raw"][10:])


def test_own_stream_never_shifts_env_noise() -> None:
    """The env's readings are the same with any estimator (paired comparisons)."""
    seen = []
    for name in ("raw", "opt-pf"):
        base = gym.make(ENV_ID, n_parts=2, noise="medium")
        env = EstimatorWrapper(base, name)
        env.reset(seed=5)
        readings = []
        for _ in range(10):
            env.step(np.array([0.2, 0.0, 0.0, -1.0], np.float32))
            readings.append(env.unwrapped.true_state().robot.copy())
        seen.append(np.array(readings))
    np.testing.assert_array_equal(seen[0], seen[1])


def test_same_seed_same_bytes() -> None:
    outs = []
    for _ in range(2):
        env = EstimatorWrapper(gym.make(ENV_ID, n_parts=2, noise="medium"), "opt-pf")
        obs, _ = env.reset(seed=9)
        seq = [obs["observation"].tobytes()]
        for _ in range(15):
            obs, *_ = env.step(np.array([0.1, 0.2, 0.1, -1.0], np.float32))
            seq.append(obs["observation"].tobytes())
        outs.append(seq)
    assert outs[0] == outs[1]


def test_closed_loop_is_refused() -> None:
    with pytest.raises(ValueError, match="closed-loop"):
        EstimatorWrapper(gym.make(ENV_ID, n_parts=2), "opt-pf", {"motion": "closed-loop"})
