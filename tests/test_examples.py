"""The documented third-party estimator (docs/examples/gated_kalman.py) loads by path, runs
in the harness, and does what it says: the Kalman filter when nothing is gated, outliers
skipped, a lost track re-initialised."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimators import KalmanEstimator, make_estimator
from parts_env.task import make_task

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "gated_kalman.py"
SPEC = f"{EXAMPLE}:GatedKalman"


def obs(robot, parts, held=None):
    parts = np.asarray(parts, dtype=float)
    p = len(parts)
    onehot = np.zeros(p)
    if held is not None:
        onehot[held] = 1.0
    closed = float(held is not None)
    vec = np.concatenate([robot, [closed], onehot, parts.ravel()]).astype(np.float32)
    return {"observation": vec, "achieved_goal": vec[4 + p :], "desired_goal": vec[4 + p :]}


def test_equals_the_kalman_filter_when_nothing_is_gated():
    task = make_task(2, noise="high")
    rng = np.random.default_rng(0)
    parts = np.array([[5.0, 5.0], [20.0, 22.0]])
    truth = np.array([10.0, 12.0, 0.3])
    sd = np.sqrt(np.diag(task.meas_cov))
    mine = make_estimator(SPEC, gate=1e-4)
    ref = KalmanEstimator()
    o = obs(truth + sd * rng.normal(size=3), parts)
    mine.reset(o, task, rng=np.random.default_rng(1))
    ref.reset(o, task, rng=np.random.default_rng(1))
    action = np.array([0.4, 0.1, 0.2, 0.0])
    for k in range(30):
        truth = truth + np.array([0.24, 0.06, 0.06])
        held = 1 if 10 <= k < 20 else None  # part 1 carried for 10 steps (moves by the command)
        if held is not None:
            parts[1] += [0.24, 0.06]
        o = obs(truth + sd * rng.normal(size=3), parts + rng.normal(size=(2, 2)), held)
        a, b = mine.step(action, o), ref.step(action, o)
        np.testing.assert_allclose(a.robot_mean, b.robot_mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.robot_cov, b.robot_cov, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.parts_mean, b.parts_mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.parts_cov, b.parts_cov, rtol=0, atol=1e-12)


def test_skips_outliers_and_recovers_a_lost_track():
    task = make_task(1, noise="medium", noise_model="outliers")
    sd = np.sqrt(np.diag(task.meas_cov))
    rng = np.random.default_rng(2)
    truth = np.array([15.0, 15.0, 0.0])
    est = make_estimator(SPEC)
    est.reset(obs(truth, [[3.0, 3.0]]), task, rng=np.random.default_rng(0))
    still = np.zeros(4)
    for _ in range(5):
        before = est.step(still, obs(truth + sd * rng.normal(size=3), [[3.0, 3.0]])).robot_mean
    after = est.step(still, obs(np.array([2.0, 28.0, 1.0]), [[3.0, 3.0]])).robot_mean
    np.testing.assert_allclose(after, before)  # gated: predict only (zero command)
    # started from an outlier: lost, then re-initialised on the third agreeing reading
    est.reset(obs(np.array([22.0, 44.8, 0.3]), [[3.0, 3.0]]), task, rng=np.random.default_rng(0))
    means = [est.step(still, obs(truth + sd * rng.normal(size=3), [[3.0, 3.0]])).robot_mean
             for _ in range(3)]  # fmt: skip
    assert np.hypot(*(means[1][:2] - truth[:2])) > 10
    assert np.hypot(*(means[2][:2] - truth[:2])) < 4 * sd[0]


def test_rejects_bad_settings():
    with pytest.raises(ValueError, match="gate must be one of"):
        make_estimator(SPEC, gate=0.05)
    with pytest.raises(ValueError, match="lost_after"):
        make_estimator(SPEC, lost_after=-1)


def test_runs_an_episode_in_the_harness():
    from leaderboard.cli import main

    assert main(["episode", "--parts", "1", "--noise", "high", "--noise-model", "outliers",
                 "--seed", "0", "--estimator", SPEC]) == 0  # fmt: skip


def test_the_estimators_page_skeleton_is_raw(tmp_path: Path) -> None:
    """docs/ESTIMATORS.md's smallest estimator (its first python block) loads by path, runs
    in the harness, and reports what ``raw`` reports."""
    import re

    from estimators import RawEstimator
    from leaderboard.cli import main

    page = (EXAMPLE.parents[1] / "ESTIMATORS.md").read_text(encoding="utf-8")
    block = re.search(r"```python\n(.*?)```", page, re.DOTALL)
    assert block is not None
    path = tmp_path / "my_readings.py"
    path.write_text(block.group(1), encoding="utf-8")
    task = make_task(2, noise="high")
    rng = np.random.default_rng(4)
    mine, ref = make_estimator(f"{path}:Readings"), RawEstimator()
    parts = np.array([[5.0, 5.0], [20.0, 22.0]])
    for k in range(5):
        o = obs(rng.normal(size=3) * 4 + [15.0, 15.0, 0.0], parts + rng.normal(size=(2, 2)))
        if k == 0:
            a = mine.reset(o, task, rng=np.random.default_rng(0))
            b = ref.reset(o, task, rng=np.random.default_rng(0))
        else:
            a, b = mine.step(np.zeros(4), o), ref.step(np.zeros(4), o)
        for field in ("robot_mean", "robot_cov", "parts_mean", "parts_cov"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert main(["episode", "--parts", "1", "--seed", "0", "--estimator",
                 f"{path}:Readings"]) == 0  # fmt: skip
