"""rl-zoo3 end to end: a model trained by ``python -m rl_zoo3.train`` with the project's
hyperparameter file runs through ``parts-bench episode --policy`` (no sidecar needed).

The training tests skip without rl-zoo3 (the ``zoo`` extra; CI installs it). The checks of
the run-folder reader (refused stacks, algorithms, envs; the missing-sidecar message) need
only PyYAML and fake run folders.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from policy_checks import assert_policy_acts_like_its_model

import parts_env  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "PartsRearrange-v2"
#: The zoo command of docs/RL.md, shortened for a test: 256 steps (one PPO rollout of
#: 2 envs x 128 steps, one epoch) on 40-step episodes; the rest is the project's file.
ZOO_ARGS = [
    "--algo", "ppo", "--env", ENV_ID, "--gym-packages", "parts_env", "--conf-file", "ppo.yml",
    "--env-kwargs", "n_parts:1", "noise:'medium'", "max_episode_steps:40",
    "-n", "256", "-params", "n_steps:128", "batch_size:64", "n_epochs:1",
    "--seed", "0", "--eval-freq", "-1", "--num-threads", "1", "-f", "logs", "--verbose", "0",
]  # fmt: skip


@pytest.fixture(scope="module")
def zoo_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A zoo run folder ``logs/ppo/PartsRearrange-v2_1`` trained in a subprocess."""
    pytest.importorskip("rl_zoo3")
    yaml = pytest.importorskip("yaml")
    from baselines.rl.train import DEFAULT_HYPERPARAMS_FILE

    work = tmp_path_factory.mktemp("zoo")
    table = yaml.safe_load(DEFAULT_HYPERPARAMS_FILE.read_text())
    (work / "ppo.yml").write_text(yaml.safe_dump(table["ppo"]))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    res = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.train", *ZOO_ARGS],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    run = work / "logs" / "ppo" / f"{ENV_ID}_1"
    assert (run / f"{ENV_ID}.zip").is_file() and not (run / f"{ENV_ID}.json").exists()
    return run


def test_zoo_model_runs_through_parts_bench_episode(
    zoo_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from leaderboard.cli import main

    model = zoo_run / f"{ENV_ID}.zip"
    argv = ["episode", "--policy", str(model), "--parts", "1", "--estimator", "opt-pf"]
    assert main([*argv, "--particles", "100", "--seed", "0", "--name", "ppo-zoo"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "ppo-zoo" and out["seed"] == 0
    assert out["outcome"] in ("success", "truncated") and 1 <= out["steps"] <= 1300
    assert {"dry", "kh", "collisions", "rmse_parts"} <= set(out)


def test_zoo_metadata_from_the_run_folder(zoo_run: Path) -> None:
    from baselines.rl.policy import load_policy, read_metadata

    pol = load_policy(zoo_run)  # the run folder: its PartsRearrange-v2.zip
    assert pol.metadata == read_metadata(zoo_run / f"{ENV_ID}.zip")
    meta = pol.metadata
    assert meta["source"] == "rl-zoo3" and meta["algo"] == "ppo" and not meta["her"]
    assert pol.label == "ppo(opt-pf, control-input, n_particles=100)"
    assert (pol.estimator, pol.estimator_kwargs) == (
        "opt-pf",
        {"n_particles": 100, "motion": "control-input"},
    )
    assert meta["env_kwargs"] == {"n_parts": 1, "noise": "medium"}
    assert meta["max_episode_steps"] == 40 and meta["seed"] == 0
    assert meta["steps"] == 256 and meta["steps_requested"] == 256
    assert meta["shaping"] == "potential" and meta["reward_scale"] == 1.0
    assert meta["shaping_kwargs"]["env_weight"] == 0.01
    assert meta["hyperparams"]["n_steps"] == 128 and meta["vecnormalize"] is None


def _zoo_env(run: Path, **overrides: Any) -> Any:
    """The zoo's training env: ``gym.make`` with its env kwargs, then its ``env_wrapper``."""
    from rl_zoo3.utils import get_wrapper_class

    from baselines.rl.zoo import load_zoo_yaml

    config = load_zoo_yaml(run / ENV_ID / "config.yml")
    kwargs = load_zoo_yaml(run / ENV_ID / "args.yml")["env_kwargs"]
    wrap = get_wrapper_class({**config, **overrides})
    return wrap(gym.make(ENV_ID, **kwargs))


def test_zoo_policy_acts_like_the_model_on_the_zoo_env(zoo_run: Path) -> None:
    """The adapter, fed the harness's estimate, gives the model's action on the zoo's own
    wrapped observation (same estimator stream)."""
    from baselines.rl.policy import load_policy

    pol = load_policy(zoo_run / f"{ENV_ID}.zip")
    assert_policy_acts_like_its_model(pol, _zoo_env(zoo_run))


def test_zoo_sidecar_lets_the_model_travel(
    zoo_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from baselines.rl.policy import load_policy
    from baselines.rl.zoo import zoo_metadata
    from leaderboard.cli import main

    run = tmp_path / "run"
    shutil.copytree(zoo_run, run)
    assert main(["zoo-sidecar", str(run)]) == 0
    printed = json.loads(capsys.readouterr().out)
    side = run / f"{ENV_ID}.json"
    label = "ppo(opt-pf, control-input, n_particles=100)"
    assert printed == {"sidecar": str(side), "label": label, "algo": "ppo"}
    assert main(["zoo-sidecar", str(run)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(run / f"{ENV_ID}.zip", alone / "ppo-zoo.zip")
    shutil.copy(side, alone / "ppo-zoo.json")
    pol = load_policy(alone / "ppo-zoo.zip")
    assert pol.metadata == json.loads(json.dumps(zoo_metadata(run)))


def test_zoo_normalize_statistics_are_applied(zoo_run: Path, tmp_path: Path) -> None:
    """A run with ``normalize`` needs its ``vecnormalize.pkl``; the policy then feeds the
    model the normalised features."""
    import yaml
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from baselines.rl.policy import load_policy
    from baselines.rl.zoo import load_zoo_yaml

    run = tmp_path / "run"
    shutil.copytree(zoo_run, run)
    config = load_zoo_yaml(run / ENV_ID / "config.yml")
    (run / ENV_ID / "config.yml").write_text(yaml.dump(OrderedDict(config, normalize=True)))
    with pytest.raises(ValueError, match=r"normalize=True but .*vecnormalize.pkl' is missing"):
        load_policy(run)
    venv = VecNormalize(DummyVecEnv([lambda: _zoo_env(run, normalize=None)]), gamma=0.99)
    venv.seed(0)
    venv.reset()
    for _ in range(20):
        venv.step(np.zeros((1, 4), dtype=np.float32))
    venv.save(str(run / ENV_ID / "vecnormalize.pkl"))
    pol = load_policy(run)
    assert pol.metadata["vecnormalize"] == f"{ENV_ID}/vecnormalize.pkl"
    raw_env = gym.make(ENV_ID, n_parts=1, noise="medium")
    obs, _ = raw_env.reset(seed=1)
    pol.reset(obs, raw_env.unwrapped.task)
    x = pol.observation(None, obs)
    want, _ = pol.model.predict(venv.normalize_obs(x), deterministic=True)
    np.testing.assert_allclose(pol.act(None, obs), np.clip(want, -1, 1), atol=1e-6)
    (run / ENV_ID / "vecnormalize.pkl").rename(tmp_path / "elsewhere.pkl")
    (run / f"{ENV_ID}.json").write_text(json.dumps(pol.metadata))
    with pytest.raises(ValueError, match=r"copy the zoo's vecnormalize\.pkl there"):
        load_policy(run / f"{ENV_ID}.zip")


# -- the run-folder reader on fake runs (PyYAML only) -------------------------------------

_WRAPPERS: list[Any] = [
    {"estimators.wrapper.EstimatorWrapper": {"estimator": "kalman"}},
    {"baselines.rl.features.FeatureWrapper": {"reward_scale": 0.1}},
]


def _fake_run(tmp_path: Path, config: dict[str, Any], **args: Any) -> Path:
    """A zoo run folder with a placeholder model, YAML written the zoo's way."""
    yaml = pytest.importorskip("yaml")
    run = tmp_path / "logs" / "sac" / f"{ENV_ID}_1"
    (run / ENV_ID).mkdir(parents=True)
    (run / f"{ENV_ID}.zip").write_bytes(b"")
    base = {"n_envs": 1, "n_timesteps": 1000.0, "policy": "MultiInputPolicy"}
    (run / ENV_ID / "config.yml").write_text(
        yaml.dump(OrderedDict(sorted({**base, **config}.items())))
    )
    a = {"algo": "sac", "env": ENV_ID, "env_kwargs": {"n_parts": 2}, "n_timesteps": -1, "seed": 3}
    (run / ENV_ID / "args.yml").write_text(yaml.dump(OrderedDict(sorted({**a, **args}.items()))))
    return run


def test_fake_zoo_run_metadata(tmp_path: Path) -> None:
    from baselines.rl.zoo import zoo_metadata

    run = _fake_run(
        tmp_path,
        {
            "env_wrapper": _WRAPPERS,
            "replay_buffer_class": "HerReplayBuffer",
            "train_freq": (1, "episode"),
        },
        env_kwargs={"n_parts": 2, "difficulty": 0.4, "max_episode_steps": 600},
    )
    meta = zoo_metadata(run / f"{ENV_ID}.zip")
    assert meta["algo"] == "sac" and meta["her"] and meta["label"] == "sac(kalman)"
    assert meta["env_kwargs"] == {"n_parts": 2, "difficulty": 0.4}
    assert meta["max_episode_steps"] == 600 and meta["steps_requested"] == 1000
    assert (meta["shaping"], meta["reward_scale"], meta["steps"]) == ("none", 0.1, None)
    assert meta["hyperparams"]["train_freq"] == (1, "episode")  # a !!python/tuple


@pytest.mark.parametrize(
    ("config", "args", "match"),
    [
        ({"env_wrapper": ["rl_zoo3.wrappers.TimeFeatureWrapper"]}, {}, "is not one of"),
        ({"env_wrapper": _WRAPPERS[:1]}, {}, "ending with baselines.rl.features.FeatureWrapper"),
        ({"env_wrapper": _WRAPPERS[::-1]}, {}, "expected an ordered subset"),
        ({"env_wrapper": _WRAPPERS, "frame_stack": 4}, {}, "frame_stack=4 changes"),
        ({"env_wrapper": _WRAPPERS}, {"algo": "tqc"}, "algo must be one of .* got 'tqc'"),
        ({"env_wrapper": _WRAPPERS}, {"env": "CartPole-v1"}, "got 'CartPole-v1'"),
    ],
)
def test_fake_zoo_run_refused(
    tmp_path: Path, config: dict[str, Any], args: dict[str, Any], match: str
) -> None:
    from baselines.rl.policy import load_policy

    run = _fake_run(tmp_path, config, **args)
    with pytest.raises(ValueError, match=match):
        load_policy(run)


def test_fake_zoo_run_without_the_named_model(tmp_path: Path) -> None:
    from baselines.rl.zoo import find_zoo_run

    run = _fake_run(tmp_path, {"env_wrapper": _WRAPPERS})
    with pytest.raises(ValueError, match=r"no model 'best_model\.zip' \(it holds \['Parts"):
        find_zoo_run(run / "best_model.zip")
    (run / f"{ENV_ID}.zip").unlink()
    with pytest.raises(ValueError, match=r"it holds no \.zip"):
        find_zoo_run(run)


def test_no_sidecar_and_no_zoo_run_says_how_to_fix(tmp_path: Path) -> None:
    from baselines.rl.policy import load_policy

    (tmp_path / "ppo.zip").write_bytes(b"")
    with pytest.raises(ValueError, match="no metadata sidecar") as err:
        load_policy(tmp_path / "ppo.zip")
    assert "'parts-bench zoo-sidecar RUN'" in str(err.value)
    assert "is not an rl-zoo3 run folder" in str(err.value)
