"""DAgger from the controller (baselines.rl.imitation): labels, returns, the fit, runs, the
controller's subtask as the policy's input, and PPO fine-tuned from a saved model.

References: the labels against the residual stack's controller action with a zero residual
(an independent path, itself checked against the harness in test_rl_residual.py); the
returns against the closed form of a geometric sum; the fit against a constant expert; a
run against itself from the same seed, resumed after a kill, and against a run without
DAgger (so the comparison can fail); the subtask input in training and at evaluation
against the subtasks of the controller's harness episode; a fine-tune's starting weights
against the source model's file, and against a fresh initialisation.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_zip_file

import parts_env  # noqa: F401
from baselines.nav import NavigationController
from baselines.rl.imitation import ExpertWrapper, _Data, _fit, dagger
from baselines.rl.policy import SB3Policy
from baselines.rl.train import TrainConfig, make_env, train
from estimators.base import make_estimator
from leaderboard.episode import run_episode
from parts_env.env import PartsRearrangeEnv

ENV: dict[str, Any] = dict(
    n_parts=1, noise="medium", estimator="opt-pf", max_episode_steps=120, reward_scale=1.0
)

RUN: dict[str, Any] = dict(
    algo="ppo",
    n_parts=1,
    noise="medium",
    estimator="opt-pf",
    shaping="potential",
    steps=1000,
    seed=0,
    eval_freq=0,
    max_episode_steps=120,
    checkpoint_freq=500,
    progress=False,
    dagger=2,
    dagger_episodes=2,
    overrides={
        "n_steps": 250,
        "batch_size": 125,
        "n_epochs": 2,
        "policy_kwargs": {"net_arch": [32, 32], "log_std_init": -0.5},
    },
)


def _policy(path: Path) -> dict[str, torch.Tensor]:
    _data, params, _vars = load_from_zip_file(path, device="cpu")
    assert params is not None
    return params["policy"]


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_labels_are_the_residual_stacks_controller_actions() -> None:
    expert = make_env(**ENV, seed=5, expert=True, monitor=False)
    residual = make_env(**ENV, seed=5, residual=0.5, monitor=False)
    expert.reset(seed=11)
    residual.reset(seed=11)
    steps, done = 0, False
    while not done and steps < 120:
        label = np.asarray(expert.get_wrapper_attr("expert_action"))
        a_c = residual.get_wrapper_attr("controller_action")
        np.testing.assert_array_equal(label, a_c)
        expert.step(label)
        _, _, term, trunc, _ = residual.step(np.zeros(4, dtype=np.float32))
        done = term or trunc
        steps += 1
    assert steps > 20  # the episode went on long enough to grasp and carry


def test_returns_are_the_discounted_sums() -> None:
    data, gamma = _Data(), 0.9
    rewards = [1.0, -2.0, 0.5, 3.0]
    obs = [{"x": np.zeros(1, dtype=np.float32)}] * 4
    data.add_episode(obs, [np.zeros(4, dtype=np.float32)] * 4, rewards, gamma)
    want = [sum(gamma ** (k - t) * rewards[k] for k in range(t, 4)) for t in range(4)]
    np.testing.assert_allclose(data.returns, want, rtol=1e-12)
    # a constant reward r over L steps: G_t = r (1 - gamma^(L - t)) / (1 - gamma)
    data = _Data()
    data.add_episode(obs * 5, [np.zeros(4, dtype=np.float32)] * 20, [0.7] * 20, gamma)
    closed = [0.7 * (1 - gamma ** (20 - t)) / (1 - gamma) for t in range(20)]
    np.testing.assert_allclose(data.returns, closed, rtol=1e-12)


def test_fit_learns_the_motion_a_rare_grip_and_the_return() -> None:
    """A constant motion, a grip that closes on the 10 % of states with the largest robot x
    (a rare class, as the controller's closings are), a constant return."""
    env = make_env(**ENV, seed=0, monitor=False)
    model = PPO("MultiInputPolicy", env, seed=0, device="cpu", n_steps=64, batch_size=32)
    obs, (o, _) = [], env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(2048):  # the states a random policy visits
        obs.append({k: np.asarray(v) for k, v in o.items()})
        o, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            o, _ = env.reset()
    x = np.array([ob["observation"][0] for ob in obs])
    close = x > np.quantile(x, 0.9)
    motion = np.array([0.3, -0.5, 0.2], dtype=np.float32)
    data = _Data()
    data.obs, data.returns = obs, [2.0] * len(obs)
    data.actions = [np.append(motion, 1.0 if c else -1.0).astype(np.float32) for c in close]
    before = model.predict(obs[0], deterministic=True)[0]
    _fit(model, data, torch.Generator().manual_seed(0))
    pred = np.array([model.predict(ob, deterministic=True)[0] for ob in obs])
    err = np.abs(pred[:, :3] - motion).max(axis=1)
    assert np.median(err) < 0.03 and np.quantile(err, 0.98) < 0.2
    assert np.mean(pred[close, 3] > 0) > 0.9 and np.mean(pred[~close, 3] < 0) > 0.9
    for ob in obs[:20]:
        value = model.policy.predict_values(model.policy.obs_to_tensor(ob)[0])
        assert abs(float(value.detach()) - 2.0) < 0.1
    assert np.max(np.abs(before[:3] - motion)) > 0.05  # the fit changed the policy


def test_dagger_runs_are_reproducible_and_resume(tmp_path: Path) -> None:
    first = train(out=tmp_path / "a", **RUN)
    meta = json.loads(first.with_suffix(".json").read_text())
    log = meta["dagger"]["log"]
    assert [r["driver"] for r in log] == ["controller", "policy"]
    assert log[0]["success"] == 1.0 and meta["dagger"]["steps"] == sum(r["steps"] for r in log)
    again = train(out=tmp_path / "b", **RUN)
    assert _same(_policy(first), _policy(again))
    log2 = json.loads(again.with_suffix(".json").read_text())["dagger"]["log"]
    assert [{**r, "cpu_time_s": 0} for r in log2] == [{**r, "cpu_time_s": 0} for r in log]
    # resumed from the checkpoint at 500 steps: the same weights, the DAgger log carried
    out = tmp_path / "short"
    train(out=out, **{**RUN, "steps": 500})
    resumed = train(out=out, resume=True, **RUN)
    assert _same(_policy(resumed), _policy(first))
    assert json.loads(resumed.with_suffix(".json").read_text())["dagger"]["rounds"] == 2
    # steps=0: the DAgger policy itself, without PPO (its log is the same run's)
    only = train(out=tmp_path / "only", **{**RUN, "steps": 0, "checkpoint_freq": 0})
    only_meta = json.loads(only.with_suffix(".json").read_text())
    assert only_meta["steps"] == 0
    assert [{**r, "cpu_time_s": 0} for r in only_meta["dagger"]["log"]] == [
        {**r, "cpu_time_s": 0} for r in log
    ]
    assert not _same(_policy(only), _policy(first))  # PPO's 1,000 steps changed it
    # without DAgger the weights differ: the comparison can fail
    bare = train(out=tmp_path / "bare", **{**RUN, "dagger": 0})
    assert not _same(_policy(bare), _policy(first))
    assert "dagger" not in json.loads(bare.with_suffix(".json").read_text())


def test_bad_dagger_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="--recurrent"):
        TrainConfig(dagger=2, recurrent=True)
    with pytest.raises(ValueError, match="--residual"):
        TrainConfig(dagger=2, residual=0.3)
    with pytest.raises(ValueError, match="--algo ppo"):
        TrainConfig(dagger=2, algo="sac")
    with pytest.raises(ValueError, match=r"steps must be >= 1 \(>= 0 with --dagger"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="dagger must be an int >= 0"):
        TrainConfig(dagger=-1)
    with pytest.raises(ValueError, match="dagger_episodes must be an int >= 1"):
        TrainConfig(dagger=1, dagger_episodes=0)
    with pytest.raises(TypeError, match="directly above EstimatorWrapper"):
        ExpertWrapper(gym.make("PartsRearrange-v2", n_parts=1))
    env = make_env(**ENV, seed=0, expert=True, monitor=False)
    model = PPO("MultiInputPolicy", env, seed=0, device="cpu", n_steps=64, batch_size=32)
    with pytest.raises(ValueError, match="rounds >= 1"):
        dagger(model, env, rounds=0, episodes=1, seed=0)


class _Recorder:
    """The controller in the harness, recording its actions and, from the estimate's means in
    float64, the subtask input it implies (the reference)."""

    def __init__(self) -> None:
        self.inner = NavigationController(stop=False)
        self.actions: list[np.ndarray] = []
        self.subtasks: list[np.ndarray] = []
        self.done = False

    def reset(self, obs: Any, task: Any) -> None:
        self.inner.reset(obs, task)
        self.task = task

    def act(self, estimate: Any, obs: Any) -> np.ndarray:
        a = self.inner.act(estimate, obs)
        self.actions.append(np.array(a))
        x0, y0, x1, y1 = self.task.workspace
        half = max(x1 - x0, y1 - y0) / 2
        want = np.zeros(2 + 6)
        want[2] = self.inner.phase == "engage"
        want[3] = self.inner.phase == "move"
        t = self.inner.target
        if t is not None:
            part = estimate.parts_mean[t]
            goal = np.asarray(obs["desired_goal"], dtype=np.float64).reshape(2, 2)[t]
            want[t] = 1.0
            want[4:6] = (part - estimate.robot_mean[:2]) / half
            want[6:8] = (goal - part) / half
        self.subtasks.append(want)
        return a


def test_subtask_input_is_the_controllers_in_training_and_at_evaluation() -> None:
    env = PartsRearrangeEnv(n_parts=2, difficulty="medium", noise="medium")
    rec = _Recorder()
    res = run_episode(
        env, rec, make_estimator("kalman"), seed=4, estimator_rng=np.random.default_rng(0)
    )
    assert res.outcome == "success" and len(rec.actions) > 50
    targets = {int(np.argmax(s[:2])) for s in rec.subtasks if s[:2].any()}
    assert targets == {0, 1} and any(s[2] for s in rec.subtasks) and any(s[3] for s in rec.subtasks)
    assert max(np.abs(s[4:]).max() for s in rec.subtasks) > 0.05
    # training: the feature vector ends with the subtask of the controller's own action
    stack = make_env(n_parts=2, difficulty="medium", estimator="kalman", subtask=True, seed=0)
    obs, _ = stack.reset(seed=4)
    assert obs["observation"].shape == (5 + 7 * 2 + 8,)
    for k in range(len(rec.actions)):
        np.testing.assert_allclose(obs["observation"][-8:], rec.subtasks[k], atol=1e-5)
        np.testing.assert_array_equal(stack.get_wrapper_attr("expert_action"), rec.actions[k])
        obs, _, terminated, _, _ = stack.step(rec.actions[k])
    assert terminated

    # evaluation: SB3Policy runs the controller for the subtask input
    class Replay:
        k = 0

        def predict(self, x: Any, **_: Any) -> tuple[np.ndarray, None]:
            np.testing.assert_allclose(x["observation"][-8:], rec.subtasks[self.k], atol=1e-5)
            self.k += 1
            return rec.actions[self.k - 1], None

    meta = {"algo": "ppo", "estimator": "kalman", "subtask": True, "env_kwargs": {"n_parts": 2}}
    model = Replay()
    pol = SB3Policy(model, meta)
    env2 = PartsRearrangeEnv(n_parts=2, difficulty="medium", noise="medium")
    res2 = run_episode(
        env2, pol, make_estimator("kalman"), seed=4, estimator_rng=np.random.default_rng(0)
    )
    assert res2.outcome == "success" and model.k == len(rec.actions)
    with pytest.raises(ValueError, match="--subtask"):
        TrainConfig(subtask=True, residual=0.3)


class _StartWeights(BaseCallback):
    """Keeps the policy's weights as PPO starts learning."""

    def __init__(self) -> None:
        super().__init__()
        self.weights: dict[str, torch.Tensor] = {}

    def _on_training_start(self) -> None:
        self.weights = {k: v.clone() for k, v in self.model.policy.state_dict().items()}

    def _on_step(self) -> bool:
        return True


def test_fine_tune_starts_from_the_source_model(tmp_path: Path) -> None:
    source = train(out=tmp_path / "src", **{**RUN, "steps": 0, "checkpoint_freq": 0})
    policy_kwargs = {"net_arch": [32, 32], "log_std_init": -1.5}
    tune = {
        **RUN,
        "dagger": 0,
        "init_from": str(source),
        "overrides": {**RUN["overrides"], "policy_kwargs": policy_kwargs},
    }
    keep = _StartWeights()
    tuned = train(out=tmp_path / "ft", callbacks=[keep], **tune)
    want = _policy(source)
    assert keep.weights.keys() == want.keys()
    for k in want:  # the source's weights, bar the log-std, which is the run's log_std_init
        if k == "log_std":
            assert torch.equal(keep.weights[k], torch.full_like(want[k], -1.5))
            assert torch.equal(want[k], torch.full_like(want[k], -0.5))
        else:
            assert torch.equal(keep.weights[k], want[k]), k
    meta = json.loads(tuned.with_suffix(".json").read_text())
    assert meta["init_from"]["sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    assert meta["init_from"]["steps"] == 0 and meta["init_from"]["dagger_steps"] > 0
    # resumed after a kill at 500 steps: the unbroken run's weights
    out = tmp_path / "short"
    train(out=out, **{**tune, "steps": 500})
    assert _same(_policy(train(out=out, resume=True, **tune)), _policy(tuned))
    # from a fresh initialisation the weights differ: the comparison can fail
    fresh = train(out=tmp_path / "fresh", **{**tune, "init_from": None, "checkpoint_freq": 0})
    assert not _same(_policy(fresh), _policy(tuned))


def test_bad_fine_tune_settings_are_refused(tmp_path: Path) -> None:
    source = train(out=tmp_path / "src", **{**RUN, "steps": 0, "checkpoint_freq": 0})
    with pytest.raises(ValueError, match="not a file"):
        TrainConfig(init_from=str(tmp_path / "missing.zip"))
    with pytest.raises(ValueError, match="run the DAgger alone"):
        TrainConfig(init_from=str(source), dagger=2)
    with pytest.raises(ValueError, match="--recurrent"):
        TrainConfig(init_from=str(source), recurrent=True)
    other = {**RUN, "dagger": 0, "n_parts": 2, "init_from": str(source), "checkpoint_freq": 0}
    with pytest.raises(ValueError, match="observation_space"):
        train(out=tmp_path / "p2", **other)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot be loaded as a PPO model"):
        train(out=tmp_path / "j", **{**RUN, "dagger": 0, "init_from": str(junk),
                                      "checkpoint_freq": 0})  # fmt: skip
    wider = {**RUN["overrides"], "policy_kwargs": {"net_arch": [16, 16]}}
    with pytest.raises(ValueError, match="net_arch"):
        train(out=tmp_path / "w", **{**RUN, "dagger": 0, "init_from": str(source),
                                      "checkpoint_freq": 0, "overrides": wider})  # fmt: skip
