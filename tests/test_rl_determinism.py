"""Training is reproducible from its seed, and a killed run resumes to the same weights.

The runs are PPO on p = 1 with the estimator and shaping the project trains with (opt-pf,
``--shaping potential``), 2 envs x 250-step rollouts (four updates in 2,000 steps), a small
network, episodes of 150 steps (so a checkpoint at 1,000 steps finds both envs
mid-episode), an evaluation and a checkpoint every 500 steps. Weights are compared with
``torch.equal`` over every saved state dict: the policy's and the optimizer's.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_zip_file

from baselines.rl.checkpoint import CheckpointError, ReplayableEnv
from baselines.rl.train import main, make_env, train

#: The runs' settings (TrainConfig fields).
RUN: dict[str, Any] = dict(
    algo="ppo",
    n_parts=1,
    noise="medium",
    estimator="opt-pf",
    shaping="potential",
    steps=2000,
    seed=0,
    eval_freq=500,
    eval_episodes=1,
    max_episode_steps=150,
    checkpoint_freq=500,
    progress=False,
    overrides={
        "n_steps": 250,
        "batch_size": 125,
        "n_epochs": 2,
        "policy_kwargs": {"net_arch": [32, 32], "log_std_init": -0.5},
    },
)


class Killed(Exception):
    """Stands for the process being killed."""


class KillAt(BaseCallback):
    """Raise :class:`Killed` once ``steps`` environment steps are done (mid-rollout)."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.steps:
            raise Killed
        return True


def _state_dicts(path: Path) -> dict[str, dict[str, Any]]:
    """Every state dict in a saved model: ``policy`` and ``policy.optimizer``."""
    _data, params, _vars = load_from_zip_file(path, device="cpu")
    assert params is not None and set(params) == {"policy", "policy.optimizer"}
    return params


def _equal(a: Any, b: Any) -> bool:
    """Bit-identical nested state dicts (tensors by ``torch.equal``)."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _sidecar(path: Path) -> dict[str, Any]:
    return json.loads(path.with_suffix(".json").read_text())


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference: 2,000 steps in one go."""
    return train(out=tmp_path_factory.mktemp("unbroken"), **RUN)


def test_same_seed_gives_bit_identical_weights(unbroken: Path, tmp_path: Path) -> None:
    again = train(out=tmp_path / "again", **RUN)
    assert _sidecar(again)["steps"] == 2000
    assert _equal(_state_dicts(again), _state_dicts(unbroken))
    assert _sidecar(again)["evaluations"] == _sidecar(unbroken)["evaluations"]
    # neither the evaluations nor the checkpoints (ReplayableEnv) touch the training streams
    bare = train(out=tmp_path / "bare", **{**RUN, "eval_freq": 0, "checkpoint_freq": 0})
    assert not (tmp_path / "bare" / "checkpoint").exists()
    assert _equal(_state_dicts(bare), _state_dicts(unbroken))
    # a different seed gives other weights: the comparison can fail
    other = train(out=tmp_path / "seed1", **{**RUN, "seed": 1, "eval_freq": 0})
    assert not _equal(_state_dicts(other)["policy"], _state_dicts(unbroken)["policy"])


def test_killed_run_resumes_to_the_unbroken_weights(unbroken: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    with pytest.raises(Killed):
        train(out=out, callbacks=[KillAt(1300)], **RUN)
    ckpt = json.loads((out / "checkpoint" / "checkpoint.json").read_text())
    assert ckpt["steps"] == 1000 and not (out / "ppo.zip").exists()
    at_1000 = _state_dicts(out / "checkpoint" / "model.zip")
    assert not _equal(at_1000["policy"], _state_dicts(unbroken)["policy"])

    resumed = train(out=out, resume=True, **RUN)
    assert _equal(_state_dicts(resumed), _state_dicts(unbroken))
    meta, ref = _sidecar(resumed), _sidecar(unbroken)
    assert meta["steps"] == 2000 and meta["steps_requested"] == 2000
    assert meta["evaluations"] == ref["evaluations"]
    assert meta["resumed_from"] == [{"steps": 1000, "cpu_time_s": ckpt["cpu_time_s"]}]
    assert meta["cpu_time_s"] >= round(ckpt["cpu_time_s"], 1) > 0
    with open(out / "progress.csv") as fh:
        steps = [int(r["time/total_timesteps"]) for r in csv.DictReader(fh) if r["time/fps"]]
    assert steps == [500, 1000, 1500, 2000]  # the log reads as one run
    assert json.loads((out / "checkpoint" / "checkpoint.json").read_text())["steps"] == 2000


def test_finished_run_extends_to_the_unbroken_weights(unbroken: Path, tmp_path: Path) -> None:
    """A run of 1,000 steps, resumed to 2,000: the unbroken run's weights (the learning rate
    and clip range are constants, so the shorter horizon changed nothing)."""
    out = tmp_path / "short"
    first = train(out=out, **{**RUN, "steps": 1000})
    assert _sidecar(first)["steps"] == 1000
    longer = train(out=out, resume=True, **RUN)
    assert _equal(_state_dicts(longer), _state_dicts(unbroken))


def test_resume_refuses_bad_input(unbroken: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"no checkpoint to resume in .*--checkpoint-freq"):
        train(out=tmp_path / "empty", resume=True, **RUN)
    run = unbroken.parent
    more = {**RUN, "steps": 4000}
    with pytest.raises(
        CheckpointError, match=r"seed: the checkpoint has 0, this run has 1 \(--seed\)"
    ):
        train(out=run, resume=True, **{**more, "seed": 1})
    with pytest.raises(
        CheckpointError, match=r"algo: the checkpoint has 'ppo', this run has 'sac'"
    ):
        train(out=run, resume=True, **{**more, "algo": "sac", "shaping": "none"})
    with pytest.raises(CheckpointError, match=r"hyperparams\.n_steps: the checkpoint has 250"):
        train(out=run, resume=True, **{**more, "overrides": {**RUN["overrides"], "n_steps": 100}})
    with pytest.raises(CheckpointError, match="at 2000 steps and this run asks for 2000"):
        train(out=run, resume=True, **RUN)
    with pytest.raises(ValueError, match="checkpoint_freq must be >= 0"):
        train(out=run, **{**RUN, "checkpoint_freq": -1})


def test_cli_resume_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from baselines.rl.train import add_train_parser

    parser = argparse.ArgumentParser()
    add_train_parser(parser.add_subparsers())
    args = parser.parse_args(["train", "--out", "x"])
    assert args.resume is False and args.checkpoint_freq == 100_000
    args = parser.parse_args(["train", "--out", "x", "--resume", "--checkpoint-freq", "0"])
    assert args.resume is True and args.checkpoint_freq == 0
    assert parser.parse_args(["train", "--out", "x", "--resume", "y/checkpoint"]).resume == (
        "y/checkpoint"
    )
    assert main(["--out", str(tmp_path), "--resume", "--no-progress"]) == 2
    assert "no checkpoint to resume" in capsys.readouterr().err


def test_replayable_env_restores_an_episode_exactly() -> None:
    """Mid-episode, with contacts: the restored env steps bit-identically to the original."""
    kw: dict[str, Any] = dict(n_parts=2, estimator="opt-pf", max_episode_steps=800, seed=0)
    env = ReplayableEnv(make_env(**kw, shaping="potential"))
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    actions = [rng.uniform(-1, 1, 4).astype(np.float32) for _ in range(600)]
    for a in actions[:450]:
        env.step(a)
    state = env.replay_state()
    assert state is not None and len(state["actions"]) == 450
    copy = ReplayableEnv(make_env(**kw, shaping="potential"))
    copy.restore_replay_state(state)
    contacts = 0
    for a in actions[450:]:
        o1, r1, t1, u1, i1 = env.step(a)
        o2, r2, t2, u2, i2 = copy.step(a)
        contacts += sum(i1["contacts"].values())
        assert all(np.array_equal(o1[k], o2[k]) for k in o1)
        assert (r1, t1, u1, i1["contacts"]) == (r2, t2, u2, i2["contacts"])
    assert contacts > 0  # the stretch compared has contacts (where a plain pickle drifts)
    w1, w2 = env.unwrapped._world, copy.unwrapped._world
    assert np.array_equal(w1.body_state(), w2.body_state())


def test_sac_her_resumes_with_its_replay_buffer(tmp_path: Path) -> None:
    """Off-policy: the replay buffer (HER's episode bookkeeping included) is checkpointed."""
    run = {
        **RUN,
        "algo": "sac",
        "her": True,
        "shaping": "none",
        "steps": 400,
        "checkpoint_freq": 100,
        "eval_freq": 0,
        "overrides": {
            "learning_starts": 160,
            "buffer_size": 1000,
            "batch_size": 32,
            "policy_kwargs": {"net_arch": [32, 32]},
        },
    }
    ref = train(out=tmp_path / "ref", **run)
    with pytest.raises(Killed):
        train(out=tmp_path / "k", callbacks=[KillAt(350)], **run)
    assert (
        json.loads((tmp_path / "k" / "checkpoint" / "checkpoint.json").read_text())["steps"] == 300
    )
    resumed = train(out=tmp_path / "k", resume=True, **run)
    a = load_from_zip_file(ref, device="cpu")
    b = load_from_zip_file(resumed, device="cpu")
    assert _equal(a[1], b[1]) and _equal(a[2], b[2])  # state dicts, log_ent_coef
