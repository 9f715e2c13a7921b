"""Residual RL on the controller (baselines/rl/residual.py): the combined action in closed
form, a zero residual reproducing the controller's harness episode action for action (the
training stack and the evaluation policy both), the argument checks, and a killed and
resumed residual run giving the unbroken run's weights."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from baselines.nav import NavigationController
from baselines.rl.policy import SB3Policy
from baselines.rl.residual import CONTROLLER_KEY, ResidualWrapper, check_scale, combine
from baselines.rl.train import TrainConfig, make_env, train
from estimators.base import make_estimator
from leaderboard.episode import run_episode
from parts_env.env import PartsRearrangeEnv

SEED = 4


def test_combine_is_the_clipped_sum() -> None:
    got = combine(np.array([1.0, 0.0, -0.2, 1.0]), np.array([1.0, -3.0, 0.5, -1.0]), 0.3)
    # 1 + 0.3 -> 1 (clipped); the residual is clipped to [-1, 1] before scaling
    np.testing.assert_array_equal(got, np.float32([1.0, -0.3, -0.05, 0.7]))
    assert got.dtype == np.float32
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"residual scale must be a float in \(0, 1\]"):
            check_scale(bad)


class _Recorder:
    """The controller, recording its actions (the harness's reference)."""

    def __init__(self) -> None:
        self.inner = NavigationController(stop=False)
        self.actions: list[np.ndarray] = []
        self.done = False

    def reset(self, obs: Any, task: Any) -> None:
        self.inner.reset(obs, task)

    def act(self, estimate: Any, obs: Any) -> np.ndarray:
        a = self.inner.act(estimate, obs)
        self.actions.append(np.array(a))
        return a


def _harness_actions() -> list[np.ndarray]:
    env = PartsRearrangeEnv(n_parts=2, difficulty="medium", noise="medium")
    rec = _Recorder()
    res = run_episode(
        env, rec, make_estimator("kalman"), seed=SEED, estimator_rng=np.random.default_rng(0)
    )
    assert res.outcome == "success" and len(rec.actions) == res.summary["steps"] > 50
    return rec.actions


def test_a_zero_residual_is_the_controller_in_training_and_at_evaluation() -> None:
    ref = _harness_actions()
    steps = len(ref)
    # training: ResidualWrapper above EstimatorWrapper, zero residuals
    env = make_env(n_parts=2, difficulty="medium", estimator="kalman", residual=0.3, seed=0)
    obs, _ = env.reset(seed=SEED)
    inner = env.get_wrapper_attr("controller_action")
    np.testing.assert_array_equal(inner, ref[0])
    for k in range(1, steps):
        obs, _, terminated, _, _ = env.step(np.zeros(4, dtype=np.float32))
        assert not terminated
        np.testing.assert_array_equal(env.get_wrapper_attr("controller_action"), ref[k])
        # the feature vector ends with the controller's action
        np.testing.assert_array_equal(obs["observation"][-4:], ref[k])
    assert env.step(np.zeros(4, dtype=np.float32))[2]  # the same step ends it: success

    # evaluation: SB3Policy of a residual model whose output is zero, through the harness
    class Zero:
        def predict(self, x: Any, **_: Any) -> tuple[np.ndarray, None]:
            assert x["observation"].shape == (9 + 7 * 2,)
            return np.zeros(4, dtype=np.float32), None

    meta = {"algo": "ppo", "estimator": "kalman", "residual": 0.3, "env_kwargs": {"n_parts": 2}}
    pol = SB3Policy(Zero(), meta)
    seen: list[np.ndarray] = []
    act = pol.act

    def spy(estimate: Any, o: Any) -> np.ndarray:
        a = act(estimate, o)
        seen.append(a)
        return a

    pol.act = spy  # type: ignore[method-assign]
    env2 = PartsRearrangeEnv(n_parts=2, difficulty="medium", noise="medium")
    est = make_estimator("kalman")
    res = run_episode(env2, pol, est, seed=SEED, estimator_rng=np.random.default_rng(0))
    assert res.outcome == "success"
    assert len(seen) == steps
    for a, b in zip(seen, ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_residual_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match=r"residual scale must be a float in \(0, 1\], got 2"):
        TrainConfig(residual=2)
    with pytest.raises(ValueError, match="--residual cannot be used with --her"):
        TrainConfig(algo="sac", her=True, residual=0.3)
    with pytest.raises(TypeError, match="directly above EstimatorWrapper"):
        ResidualWrapper(PartsRearrangeEnv(n_parts=1), 0.3)
    env = make_env(n_parts=1, estimator="kalman", residual=0.5, seed=0, monitor=False)
    assert env.get_wrapper_attr("scale") == 0.5
    base = env.env  # the FeatureWrapper wraps the ResidualWrapper
    assert isinstance(base, ResidualWrapper)
    assert CONTROLLER_KEY in base.observation_space.spaces
    assert env.observation_space["observation"].shape == (9 + 7,)


def test_residual_run_is_reproducible_and_resumes(tmp_path: Path) -> None:
    from tests.test_rl_determinism import KillAt, Killed, _equal, _state_dicts

    run: dict[str, Any] = dict(
        algo="ppo", n_parts=1, noise="medium", estimator="kalman", residual=0.3, steps=1000,
        seed=0, eval_freq=0, max_episode_steps=150, checkpoint_freq=500, progress=False,
        overrides={"n_steps": 250, "batch_size": 125, "n_epochs": 2,
                   "policy_kwargs": {"net_arch": [32, 32], "log_std_init": -1.5}},
    )  # fmt: skip
    first = train(out=tmp_path / "a", **run)
    assert first.name == "ppo-residual.zip"
    again = train(out=tmp_path / "b", **run)
    assert _equal(_state_dicts(first), _state_dicts(again))
    with pytest.raises(Killed):
        train(out=tmp_path / "c", callbacks=[KillAt(700)], **run)
    resumed = train(out=tmp_path / "c", resume=True, **run)
    assert _equal(_state_dicts(resumed), _state_dicts(first))
