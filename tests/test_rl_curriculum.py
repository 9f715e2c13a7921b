"""The pre-placed-part curriculum (baselines.rl.curriculum): needs gymnasium only."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import parts_env  # noqa: F401  (registers the env)
from baselines.rl.curriculum import PrePlacedCurriculum
from parts_env.arrangement import validate_layout


def make(prob: float) -> PrePlacedCurriculum:
    return PrePlacedCurriculum(gym.make("PartsRearrange-v2", n_parts=3, noise="none"), prob)


def test_every_episode_starts_with_a_part_on_its_goal_at_prob_one():
    env = make(1.0)
    placed = []
    for seed in range(20):
        _, info = env.reset(seed=seed)
        j = info["preplaced"]
        truth = env.unwrapped.true_state()
        goals = env.unwrapped.task.goals_array
        if j >= 0:
            np.testing.assert_allclose(truth.parts[j], goals[j], atol=1e-9)
            placed.append(j)
        # the arrangement is valid (no overlaps, inside the workspace)
        validate_layout(env.unwrapped.task, {"robot": truth.robot, "parts": truth.parts})
    assert len(placed) >= 15 and len(set(placed)) == 3  # a random part, not always the same


def test_prob_zero_is_the_bare_env_and_seeds_repeat():
    env, bare = make(0.0), gym.make("PartsRearrange-v2", n_parts=3, noise="none")
    a, info = env.reset(seed=4)
    b, _ = bare.reset(seed=4)
    assert np.array_equal(a["observation"], b["observation"]) and info["preplaced"] == -1
    cur = make(0.5)
    first = [cur.reset(seed=s)[0]["observation"] for s in range(6)]
    again = [cur.reset(seed=s)[0]["observation"] for s in range(6)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))


def test_explicit_layout_passes_through_and_prob_is_validated():
    env = make(1.0)
    bare = gym.make("PartsRearrange-v2", n_parts=3, noise="none")
    bare.reset(seed=1)
    t = bare.unwrapped.true_state()
    layout = {"robot": t.robot, "parts": t.parts, "goals": bare.unwrapped.task.goals_array}
    _, info = env.reset(seed=2, options={"layout": layout})
    assert info["preplaced"] == -1
    np.testing.assert_allclose(env.unwrapped.true_state().parts, t.parts)
    with pytest.raises(ValueError, match=r"prob must be in \[0, 1\]"):
        make(1.5)
