"""Shared by the RL tests: a saved policy fed the harness's estimate acts as its model does on
the training wrapper's observation (imported as ``policy_checks``: pytest puts ``tests/`` on
the path)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

import parts_env  # noqa: F401  (registers the env)
from estimators import make_estimator
from parts_env.env import side_stream


def assert_policy_acts_like_its_model(pol: Any, wrapped_env: Any, *, seed: int = 5,
                                      steps: int = 10) -> None:  # fmt: skip
    """Step ``wrapped_env`` (the training stack) and a plain env side by side from ``seed``:
    the adapter ``pol`` (an ``SB3Policy``), fed its own estimator's estimate on the plain
    env's readings, must give ``pol.model``'s deterministic action on the wrapped observation
    at every step. The estimator draws from the stream the wrapper uses (``side_stream``)."""
    wrapped_obs, _ = wrapped_env.reset(seed=seed)
    raw_env = gym.make("PartsRearrange-v2", n_parts=1, noise="medium")
    raw_obs, _ = raw_env.reset(seed=seed)
    est = make_estimator(pol.estimator, **pol.estimator_kwargs)
    rng = np.random.default_rng(side_stream(seed)).spawn(1)[0]
    e = est.reset(raw_obs, raw_env.unwrapped.task, rng=rng)
    pol.reset(raw_obs, raw_env.unwrapped.task)
    for _ in range(steps):
        a = pol.act(e, raw_obs)
        m, _ = pol.model.predict(wrapped_obs, deterministic=True)
        np.testing.assert_allclose(a, np.clip(m, -1, 1), atol=1e-6)
        wrapped_obs, *_ = wrapped_env.step(a)
        raw_obs, *_ = raw_env.step(a)
        e = est.step(a, raw_obs)
    raw_env.close()
