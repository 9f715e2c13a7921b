"""The filterpy adapter example (docs/examples/filterpy_kalman.py) matches ``kalman`` (issue 14).

Acceptance: the example runs in CI and its robot mean and covariance match the built-in
``kalman``'s to 1e-6 on the robot on carry-free stretches. Both filters are fed the same
readings and the same commanded actions: a closed-loop episode of the harness
(:func:`leaderboard.episode.run_episode`, the ``nav`` controller) is driven by ``kalman``,
and the adapter is stepped beside it on every (action, observation) pair, open loop, so the
controller's choices cannot make the two runs diverge. Whether a part is carried is the
exact held flag of each observation.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit

from baselines.nav import NavigationController
from estimators import Estimate, KalmanEstimator, make_estimator
from estimators.model import parse_observation
from leaderboard.episode import run_episode
from parts_env.env import PartsRearrangeEnv
from parts_env.task import Task, make_task

pytest.importorskip("filterpy")

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "filterpy_kalman.py"
SPEC = f"{EXAMPLE}:FilterpyKalman"
#: The acceptance tolerance (absolute) on the robot mean and covariance.
ATOL = 1e-6
#: Steps per episode: each episode below grasps, carries and releases parts within them.
MAX_STEPS = 400


class Beside:
    """An estimator for the harness that returns ``kalman``'s estimates and steps the
    adapter beside it on the same inputs, keeping both estimates and the held flag."""

    def __init__(self) -> None:
        self.ref = KalmanEstimator()
        self.adapter = make_estimator(SPEC)
        self.held: list[bool] = []
        self.pairs: list[tuple[Estimate, Estimate]] = []
        self._n_parts = 0

    def _keep(self, obs: dict[str, Any], ref: Estimate, mine: Estimate) -> Estimate:
        self.held.append(parse_observation(obs, self._n_parts).held is not None)
        self.pairs.append((ref, mine))
        return ref

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        self._n_parts = task.n_parts
        ref = self.ref.reset(obs, task, rng=rng)
        return self._keep(obs, ref, self.adapter.reset(obs, task, rng=rng))

    def step(self, action: Any, obs: dict[str, Any]) -> Estimate:
        ref = self.ref.step(action, obs)
        return self._keep(obs, ref, self.adapter.step(action, obs))


def _run(n_parts: int, noise: str, noise_model: str, seed: int) -> Beside:
    env = TimeLimit(
        PartsRearrangeEnv(n_parts=n_parts, noise=noise, noise_model=noise_model), MAX_STEPS
    )
    both = Beside()
    rng = np.random.default_rng(0)
    run_episode(env, NavigationController(), both, seed=seed, estimator_rng=rng)
    env.close()
    return both


def _max_abs(pairs: list[tuple[Estimate, Estimate]], field: str) -> float:
    return max(float(np.max(np.abs(getattr(a, field) - getattr(b, field)))) for a, b in pairs)


EPISODES = [
    pytest.param(2, "high", "gaussian", 0, id="p2-high"),
    pytest.param(3, "medium", "outliers", 1, id="p3-medium-outliers"),
    pytest.param(2, "none", "gaussian", 2, id="p2-none"),  # the variance floors
]


@pytest.mark.parametrize(("n_parts", "noise", "noise_model", "seed"), EPISODES)
def test_matches_kalman_on_carry_free_stretches(
    n_parts: int, noise: str, noise_model: str, seed: int
) -> None:
    both = _run(n_parts, noise, noise_model, seed)
    held = np.array(both.held)
    free = [pair for pair, h in zip(both.pairs, held, strict=True) if not h]
    carried = [pair for pair, h in zip(both.pairs, held, strict=True) if h]
    assert free and carried, "the episode must have carry-free and carrying steps"
    headings = np.array([ref.robot_mean[2] for ref, _ in both.pairs])
    assert np.any(np.abs(np.diff(headings)) > math.pi), "the heading must cross ±π"
    for ref, mine in free:  # the acceptance: every carry-free step
        np.testing.assert_allclose(mine.robot_mean, ref.robot_mean, rtol=0, atol=ATOL)
        np.testing.assert_allclose(mine.robot_cov, ref.robot_cov, rtol=0, atol=ATOL)
    # the robot filter ignores the carry, so it matches while carrying too; the parts
    # tracker is the built-in one, fed the same robot beliefs
    for field in ("robot_mean", "robot_cov", "parts_mean", "parts_cov"):
        assert _max_abs(carried, field) <= ATOL, field
        assert _max_abs(both.pairs, field) <= ATOL, field


def _obs(robot: np.ndarray, parts: np.ndarray) -> dict[str, np.ndarray]:
    p = len(parts)
    vec = np.concatenate([robot, [0.0], np.zeros(p), parts.ravel()]).astype(np.float32)
    return {"observation": vec, "achieved_goal": vec[4 + p :], "desired_goal": vec[4 + p :]}


def test_wraps_the_heading_like_kalman() -> None:
    """Turning through ±π: readings jump from +π to −π; both filters keep a continuous
    belief and report headings in (−π, π]."""
    task = make_task(1, noise="high")
    rng = np.random.default_rng(3)
    sd = np.sqrt(np.diag(task.meas_cov))
    parts = np.array([[4.0, 4.0]])
    truth = np.array([15.0, 15.0, 2.9])
    mine, ref = make_estimator(SPEC), KalmanEstimator()
    o = _obs(truth + sd * rng.normal(size=3), parts)
    mine.reset(o, task, rng=np.random.default_rng(0))
    ref.reset(o, task, rng=np.random.default_rng(0))
    turn = np.array([0.0, 0.0, 1.0, 0.0])  # full turn rate: 0.3 rad per step
    for _ in range(20):
        truth[2] = (truth[2] + 0.3 + math.pi) % (2 * math.pi) - math.pi
        o = _obs(truth + sd * rng.normal(size=3), parts)
        a, b = mine.step(turn, o), ref.step(turn, o)
        assert -math.pi < a.robot_mean[2] <= math.pi
        np.testing.assert_allclose(a.robot_mean, b.robot_mean, rtol=0, atol=ATOL)
        np.testing.assert_allclose(a.robot_cov, b.robot_cov, rtol=0, atol=ATOL)


def _first_step(est: Any) -> Estimate:
    task = make_task(1, noise="medium")
    o = _obs(np.array([10.0, 10.0, 0.5]), np.array([[4.0, 4.0]]))
    est.reset(o, task, rng=np.random.default_rng(0))
    return est.step(np.array([0.5, 0.0, 0.1, 0.0]), o)


@pytest.mark.parametrize("method", ["predict", "update"])
def test_goes_through_filterpy(monkeypatch: pytest.MonkeyPatch, method: str) -> None:
    """Not the built-in under another name: break filterpy's KalmanFilter and it fails."""
    from filterpy.kalman import KalmanFilter

    def broken(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError(f"filterpy's {method} was called")

    _first_step(make_estimator(SPEC))  # works as it is
    monkeypatch.setattr(KalmanFilter, method, broken)
    with pytest.raises(RuntimeError, match=f"filterpy's {method} was called"):
        _first_step(make_estimator(SPEC))
    _first_step(KalmanEstimator())  # the built-in does not use filterpy


def test_without_filterpy_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "filterpy", None)  # import filterpy raises ImportError
    monkeypatch.setitem(sys.modules, "filterpy.kalman", None)
    with pytest.raises(ImportError, match=r"needs filterpy: pip install 'filterpy>=1\.4'"):
        make_estimator(SPEC)


def test_refuses_a_withheld_command() -> None:
    est = make_estimator(SPEC)
    task = make_task(1, noise="medium")
    o = _obs(np.array([10.0, 10.0, 0.5]), np.array([[4.0, 4.0]]))
    with pytest.raises(RuntimeError, match="call reset"):
        est.step(np.zeros(4), o)
    est.reset(o, task, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="needs the commanded action"):
        est.step(None, o)  # type: ignore[arg-type]


def test_runs_an_episode_in_the_harness() -> None:
    from leaderboard.cli import main

    assert main(["episode", "--parts", "2", "--noise", "high", "--seed", "0",
                 "--estimator", SPEC]) == 0  # fmt: skip
