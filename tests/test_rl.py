"""RL baselines: belief features, shaping, SB3 training smoke tests, the policy adapter.

The feature and suite tests need only numpy/Gymnasium; the training tests skip without the
``rl`` extra (stable-baselines3, sb3-contrib).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from policy_checks import assert_policy_acts_like_its_model

import parts_env  # noqa: F401
from baselines.rl.features import (
    FeatureWrapper,
    ShapingWrapper,
    belief_observation,
    feature_space,
    features,
    potential,
)
from estimators.wrapper import EstimatorWrapper


class _Recorder(gym.Wrapper):  # type: ignore[type-arg]
    """Keeps the last raw observation (what the harness hands a policy)."""

    def reset(self, **kw: Any) -> Any:
        obs, info = self.env.reset(**kw)
        self.raw = obs
        return obs, info

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.raw = out[0]
        return out


def _rollout_actions(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, 4).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("estimator", ["raw", "opt-pf"])
def test_belief_observation_matches_estimator_wrapper(estimator: str) -> None:
    rec = _Recorder(gym.make("PartsRearrange-v2", n_parts=2, noise="medium"))
    env = EstimatorWrapper(rec, estimator)
    space = rec.observation_space
    obs, _ = env.reset(seed=3)
    task = env.unwrapped.task
    for a in [None, *_rollout_actions(15)]:
        if a is not None:
            obs, *_ = env.step(a)
        mine, _ = belief_observation(rec.raw, env.estimate, task, space)
        for k in ("observation", "achieved_goal", "desired_goal"):
            np.testing.assert_array_equal(mine[k], obs[k])


def test_features_layout_and_space() -> None:
    env = FeatureWrapper(gym.make("PartsRearrange-v2", n_parts=2, noise="medium"))
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    assert obs["observation"].shape == (5 + 7 * 2,)
    assert obs in env.observation_space
    assert env.observation_space == feature_space(task)
    # robot-frame bearing is a unit vector; goals are rescaled by the same affine map
    raw = gym.make("PartsRearrange-v2", n_parts=2, noise="medium")
    robs, _ = raw.reset(seed=0)
    f = features(robs, task)
    np.testing.assert_array_equal(f["observation"], obs["observation"])
    per = f["observation"][7:].reshape(2, 6)
    np.testing.assert_allclose(np.hypot(per[:, 4], per[:, 5]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(per[:, 0:2].reshape(-1), f["achieved_goal"], rtol=1e-6)


def test_feature_wrapper_reward_is_compute_reward() -> None:
    env = FeatureWrapper(
        EstimatorWrapper(gym.make("PartsRearrange-v2", n_parts=2, noise="medium"), "opt-pf"),
        reward_scale=0.1,
    )
    env.reset(seed=1)
    for a in _rollout_actions(5):
        obs, r, *_, info = env.step(a)
        assert r == pytest.approx(
            env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        )
    ag = np.stack([obs["achieved_goal"]] * 2)
    dg = np.stack([obs["desired_goal"]] * 2)
    assert env.compute_reward(ag, dg, [{}, {}]).shape == (2,)


def test_shaping_is_potential_difference() -> None:
    base = EstimatorWrapper(gym.make("PartsRearrange-v2", n_parts=1, noise="medium"), "raw")
    env = ShapingWrapper(base, gamma=1.0)
    obs, _ = env.reset(seed=2)
    task = env.unwrapped.task
    phi0 = potential(obs, task)
    total = 0.0
    for a in _rollout_actions(20):
        obs, r, term, _trunc, info = env.step(a)
        total += info["shaping"]
        # the env reward is untouched underneath
        assert r - info["shaping"] == pytest.approx(
            env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info), abs=1e-5
        )
        assert not term
    assert total == pytest.approx(potential(obs, task) - phi0, abs=1e-6)
    assert math.isfinite(phi0) and phi0 < 0


def test_path_cost_charges_the_commanded_step_length() -> None:
    """``path_cost`` lowers each step's reward by ``path_cost · τ ||u_xy||`` exactly: a
    full-speed translation costs ``path_cost · step_length``, a pure turn nothing."""

    def rewards(path_cost: float, action: np.ndarray) -> list[float]:
        base = EstimatorWrapper(gym.make("PartsRearrange-v2", n_parts=1, noise="medium"), "raw")
        env = ShapingWrapper(base, gamma=0.99, path_cost=path_cost)
        env.reset(seed=3)
        return [float(env.step(action)[1]) for _ in range(5)]

    from parts_env.task import make_task

    task = make_task(n_parts=1, noise="medium")
    diag = np.array([0.6, 0.8, 0.0, -1.0], dtype=np.float32)  # |(vx, vy)| = 1: full speed
    cost = np.subtract(rewards(0.0, diag), rewards(2.0, diag))
    assert cost == pytest.approx([2.0 * task.tau * task.max_speed] * 5, rel=1e-6)
    turn = np.array([0.0, 0.0, 1.0, -1.0], dtype=np.float32)
    assert rewards(2.0, turn) == rewards(0.0, turn)
    with pytest.raises(ValueError, match="path_cost must be a finite number >= 0"):
        ShapingWrapper(gym.make("PartsRearrange-v2", n_parts=1), path_cost=-1.0)
    from baselines.rl.train import TrainConfig

    with pytest.raises(ValueError, match="drop path_cost or --residual"):
        TrainConfig(residual=0.3, shaping="potential", shaping_kwargs={"path_cost": 1.0})


def test_rl_suite_loads() -> None:
    from leaderboard.suites import load_suite

    s = load_suite("rl-v1")
    eps = s.episodes("dev")
    assert [c["n_parts"] for c in s.cells()] == [1, 2]
    assert all(c["noise"] == "medium" for c in s.cells())
    for p in (1, 2):
        assert sum(e.cell["n_parts"] == p for e in eps) >= 100
    assert len({e.env_seed for e in eps}) == len(eps)


# ---------------------------------------------------------------- SB3 (the rl extra)


def test_hyperparams_file_matches_table() -> None:
    yaml = pytest.importorskip("yaml")
    from baselines.rl.train import DEFAULT_HYPERPARAMS_FILE, HYPERPARAMS

    table = yaml.safe_load(DEFAULT_HYPERPARAMS_FILE.read_text())
    for key, hp in HYPERPARAMS.items():
        entry = table[key]["PartsRearrange-v2"]
        for k, v in hp.items():
            assert entry[k] == v, (key, k)


def test_train_parser_wiring() -> None:
    from baselines.rl.train import add_train_parser, cmd_train

    parser = argparse.ArgumentParser(prog="parts-bench")
    add_train_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        "train --algo sac --her --parts 2 --noise medium --estimator opt-pf "
        '--estimator-kwargs {"n_particles":50} --steps 10 --seed 3 --out x'.split()
    )
    assert args.func is cmd_train
    assert args.her and args.parts == 2 and args.estimator_kwargs == {"n_particles": 50}


def _smoke(tmp_path: Path, name: str, **kw: Any) -> Path:
    from baselines.rl.train import train

    return train(
        n_parts=1,
        noise="medium",
        steps=kw.pop("steps", 256),
        seed=0,
        out=tmp_path / name,
        eval_freq=kw.pop("eval_freq", 128),
        eval_episodes=1,
        max_episode_steps=40,
        progress=False,
        **kw,
    )


def _run_loaded(path: Path) -> dict[str, Any]:
    from baselines.rl.policy import load_policy
    from estimators import make_estimator
    from leaderboard.episode import run_episode

    pol = load_policy(path)
    env = gym.make("PartsRearrange-v2", n_parts=1, noise="medium", max_episode_steps=30)
    res = run_episode(
        env,
        pol,
        make_estimator(pol.estimator, **pol.estimator_kwargs),
        seed=123,
        estimator_rng=np.random.default_rng(0),
    )
    assert res.steps == 30 or res.success
    return {"label": pol.label, "summary": res.summary, "policy": pol}


def test_ppo_smoke_trains_saves_and_runs_in_harness(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    path = _smoke(
        tmp_path,
        "ppo",
        algo="ppo",
        estimator="opt-pf",
        estimator_kwargs={"n_particles": 20},
        shaping="potential",
        overrides={"n_steps": 64, "batch_size": 64, "n_epochs": 2},
    )
    assert path.name == "ppo.zip" and path.is_file()
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["algo"] == "ppo" and meta["steps"] >= 256 and meta["seed"] == 0
    assert meta["estimator_kwargs"] == {"n_particles": 20, "motion": "control-input"}
    assert (tmp_path / "ppo" / "eval" / "evaluations.npz").is_file()
    assert (tmp_path / "ppo" / "progress.csv").is_file()
    out = _run_loaded(path)
    assert out["label"] == "ppo(opt-pf, control-input, n_particles=20)"
    assert {"success", "dry", "kh", "collisions"} <= set(out["summary"])


def test_policy_matches_model_on_wrapper_observations(tmp_path: Path) -> None:
    """The adapter, fed the harness's estimate, gives the action the model gives on the
    training wrapper's observation (same estimator stream)."""
    pytest.importorskip("stable_baselines3")
    from baselines.rl.policy import load_policy
    from baselines.rl.train import make_env

    path = _smoke(
        tmp_path,
        "ppo",
        algo="ppo",
        estimator="kalman",
        steps=128,
        overrides={"n_steps": 64, "batch_size": 64, "n_epochs": 1},
        eval_freq=0,
    )
    pol = load_policy(path)
    env = make_env(n_parts=1, estimator="kalman", monitor=False)
    est_wrapper = env.env  # FeatureWrapper -> EstimatorWrapper
    assert_policy_acts_like_its_model(pol, env)
    assert est_wrapper.estimate is not None


def test_sac_her_smoke(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    path = _smoke(
        tmp_path,
        "sac",
        algo="sac",
        her=True,
        estimator="opt-pf",
        estimator_kwargs={"n_particles": 20},
        steps=300,
        overrides={
            "learning_starts": 100,
            "buffer_size": 2000,
            "batch_size": 32,
            "policy_kwargs": {"net_arch": [32, 32]},
        },
    )
    assert path.name == "sac.zip"
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["her"] is True and meta["hyperparams"]["replay_buffer_class"] == "HerReplayBuffer"
    out = _run_loaded(path)
    assert out["label"].startswith("sac(opt-pf, control-input")


def test_recurrent_ppo_smoke_keeps_and_resets_state(tmp_path: Path) -> None:
    pytest.importorskip("sb3_contrib")
    path = _smoke(
        tmp_path,
        "lstm",
        algo="ppo",
        recurrent=True,
        estimator="raw",
        steps=128,
        overrides={
            "n_steps": 64,
            "batch_size": 64,
            "n_epochs": 1,
            "policy_kwargs": {"lstm_hidden_size": 16, "net_arch": [16]},
        },
    )
    assert path.name == "recurrentppo.zip"
    out = _run_loaded(path)
    pol = out["policy"]
    assert out["label"] == "recurrentppo(raw)" and pol.recurrent
    assert pol._state is not None
    env = gym.make("PartsRearrange-v2", n_parts=1, noise="medium")
    obs, _ = env.reset(seed=0)
    pol.reset(obs, env.unwrapped.task)
    assert pol._state is None and pol._start
    a = pol.act(None, obs)
    assert a.shape == (4,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    env2 = gym.make("PartsRearrange-v2", n_parts=2)
    obs2, _ = env2.reset(seed=0)
    with pytest.raises(ValueError, match="n_parts"):
        pol.reset(obs2, env2.unwrapped.task)


def test_hyperparams_env_wrappers_build_like_rl_zoo() -> None:
    """rl-zoo3 applies ``env_wrapper`` entries in order as ``Class(env, **kwargs)``."""
    yaml = pytest.importorskip("yaml")
    import importlib

    from baselines.rl.train import DEFAULT_HYPERPARAMS_FILE, SHAPING_DEFAULTS

    table = yaml.safe_load(DEFAULT_HYPERPARAMS_FILE.read_text())
    for key in ("ppo", "recurrentppo", "sac_her"):
        env: Any = gym.make("PartsRearrange-v2", n_parts=1, max_episode_steps=400)
        for item in table[key]["PartsRearrange-v2"]["env_wrapper"]:
            ((path, kwargs),) = item.items()
            mod, _, cls = path.rpartition(".")
            env = getattr(importlib.import_module(mod), cls)(env, **kwargs)
            if cls == "ShapingWrapper":
                assert {k: kwargs[k] for k in SHAPING_DEFAULTS} == SHAPING_DEFAULTS
        obs, _ = env.reset(seed=0)
        assert obs in env.observation_space
        env.step(env.action_space.sample())


def test_done_tol_stops_on_the_belief() -> None:
    from baselines.rl.policy import SB3Policy

    class Zero:
        def predict(self, x: Any, **kw: Any) -> Any:
            return np.zeros(4, dtype=np.float32), None

    env = gym.make("PartsRearrange-v2", n_parts=1, noise="medium")
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    meta = {"algo": "ppo", "estimator": "raw", "env_kwargs": {"n_parts": 1}}
    pol = SB3Policy(Zero(), meta, done_tol=0.15)
    pol.reset(obs, task)
    est = type("E", (), {})()
    est.robot_mean = obs["observation"][:3].astype(float)
    est.parts_mean = task.goals_array + 0.1  # within 0.15 of the goal
    pol.act(est, obs)
    assert pol.done
    est.parts_mean = task.goals_array + 1.0
    pol.act(est, obs)
    assert not pol.done
    never = SB3Policy(Zero(), meta)
    never.reset(obs, task)
    est.parts_mean = task.goals_array
    never.act(est, obs)
    assert not never.done and never.label == "ppo(raw)"


def test_potential_rewards_grasp_and_free_release_of_placed_parts() -> None:
    from parts_env.task import make_task

    task = make_task(2, noise="medium").replace(goals=((5.0, 5.0), (25.0, 25.0)))

    def obs(robot: tuple[float, float, float], parts: list[tuple[float, float]], held: int | None):
        vec = np.zeros(4 + 3 * 2, dtype=np.float32)
        vec[0:3] = robot
        vec[3] = float(held is not None)
        if held is not None:
            vec[4 + held] = 1.0
        vec[6:] = np.asarray(parts, dtype=np.float32).reshape(-1)
        return {"observation": vec, "desired_goal": task.goals_array.reshape(-1)}

    near = [(12.0, 10.0), (20.0, 20.0)]  # part 0 just ahead of the robot at (10, 10), θ = 0
    free = potential(obs((10.0, 10.0, 0.0), near, None), task)
    grasped = potential(obs((10.0, 10.0, 0.0), near, 0), task)
    assert grasped - free == pytest.approx(2.0)  # the grasp bonus (gap 0, bearing 0)
    placed = [(5.0, 5.0), (20.0, 20.0)]  # part 0 at its goal
    holding_placed = potential(obs((3.0, 5.0, 0.0), placed, 0), task)
    released = potential(obs((3.0, 5.0, 0.0), placed, None), task)
    assert holding_placed == pytest.approx(released)
    done = potential(obs((3.0, 5.0, 0.0), [(5.0, 5.0), (25.0, 25.0)], None), task)
    assert done == pytest.approx(0.0, abs=1e-5)
