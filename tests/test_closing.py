"""The controller's closing options (baselines.nav: close_in_gap, straight_reach, idle;
DESIGN.md "Closing the loop under noise"), each against the geometry it states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from baselines.nav import NavigationController
from estimators.base import Estimate
from parts_env.env import PartsRearrangeEnv
from tests.test_placement import _obs_holding as _holding


def _setup(p: int = 2, seed: int = 3):
    env = PartsRearrangeEnv(n_parts=p, noise="none")
    obs, _ = env.reset(seed=seed)
    return env, obs, env.unwrapped.task


def _estimate(task, parts, robot, cov=None):
    p = task.n_parts
    return Estimate(
        robot_mean=np.asarray(robot, dtype=float),
        robot_cov=1e-6 * np.eye(3),
        parts_mean=np.asarray(parts, dtype=float),
        parts_cov=np.zeros((p, 2, 2)) if cov is None else np.asarray(cov, dtype=float),
    )


def _planar(action, task):
    """The commanded planar displacement of an action (the env scales into the unit disk)."""
    return np.asarray(action[:2], dtype=float) * task.step_length


def _free_scene(task):
    """Part 0 in the middle of the workspace, the other parts far in a corner."""
    lo, hi = np.array(task.workspace[:2]), np.array(task.workspace[2:])
    mid = 0.5 * (lo + hi)
    parts = np.array([mid] + [lo + 2.0 + 2.5 * k for k in range(task.n_parts - 1)])
    return parts


@pytest.mark.parametrize("gap", [0.55, 0.7, 0.85])
def test_close_in_is_one_straight_step_to_the_gap(gap):
    """Within one step of close_in_gap (and above grasp_gap) the planar step ends exactly at
    close_in_gap from the part, along the line to it; the law's turn is kept."""
    _env, obs, task = _setup(2)
    parts = _free_scene(task)
    c = float(task.robot_part_contact[0])
    u = np.array([0.6, -0.8])
    robot = np.r_[parts[0] - (c + gap) * u, math.atan2(u[1], u[0]) + 0.2]
    ctrl = NavigationController(close_in_gap=0.3)
    ctrl.reset(obs, task)
    a = ctrl.act(_estimate(task, parts, robot), obs)
    after = robot[:2] + _planar(a, task)
    np.testing.assert_allclose(np.hypot(*(parts[0] - after)) - c, 0.3, atol=1e-6)
    d = _planar(a, task)
    np.testing.assert_allclose(d[0] * u[1] - d[1] * u[0], 0.0, atol=1e-6)  # along u
    assert d @ u > 0
    b = NavigationController(close_in=False)
    b.reset(obs, task)
    a_law = b.act(_estimate(task, parts, robot), obs)
    assert a[2] == pytest.approx(a_law[2])  # the heading rate is the law's
    # the law alone stops short: its clearance cap shortens the step near the part
    assert np.hypot(*(parts[0] - robot[:2] - _planar(a_law, task))) - c > 0.3 + 1e-3


def test_close_in_leaves_the_law_out_of_its_band():
    """Beyond one step of the gap (or within grasp_gap) the close-in step leaves the law's
    step as it is (close_in=False: the law's approach)."""
    _env, obs, task = _setup(2)
    parts = _free_scene(task)
    c = float(task.robot_part_contact[0])
    for gap in (0.3 + task.step_length + 0.05, 0.45):
        robot = np.r_[parts[0] - (c + gap) * np.array([1.0, 0.0]), 0.0]
        acts = []
        for kw in ({"close_in": False}, {"close_in_gap": 0.3}):
            ctrl = NavigationController(**kw)
            ctrl.reset(obs, task)
            acts.append(ctrl.act(_estimate(task, parts, robot), obs))
        np.testing.assert_array_equal(acts[0], acts[1])


def test_straight_carry_translates_towards_the_goal():
    """A carried part whose goal lies within straight_reach (beyond one step) is moved by a
    full-length translation along the line to its goal, no turn; without the option the move
    law carries it (with a turn)."""
    _env, obs, task = _setup(2)
    parts = _free_scene(task)
    goal = task.goals_array[0]
    to = np.array([0.8, 0.6])
    parts[0] = goal - 1.5 * to  # 1.5 from its goal: beyond one step, within 1.8
    c = float(task.robot_part_contact[0])
    robot = np.r_[parts[0] - (c + 0.2) * np.array([0.0, 1.0]), math.pi / 2]
    held = _holding(obs, task, 0)
    ctrl = NavigationController(straight_reach=1.8)
    ctrl.reset(obs, task)
    a = ctrl.act(_estimate(task, parts, robot), held)
    np.testing.assert_allclose(_planar(a, task), task.step_length * to, atol=1e-6)
    assert a[2] == 0.0 and a[3] > 0  # no turn, still holding
    far = NavigationController(straight_reach=1.4)  # the goal beyond its reach: the law
    far.reset(obs, task)
    a_far = far.act(_estimate(task, parts, robot), held)
    law = NavigationController(straight_reach=0.0)
    law.reset(obs, task)
    np.testing.assert_array_equal(a_far, law.act(_estimate(task, parts, robot), held))


def test_idle_correct_takes_the_least_likely_pending_part():
    """With only pending parts left, idle="wait" holds still; idle="correct" engages the
    pending part of the smallest P(within goal_tol)."""
    _env, obs, task = _setup(3)
    goals = task.goals_array
    off = np.array([[0.0, 0.0], [0.12, 0.0], [0.05, 0.0]])
    cov = np.broadcast_to(0.15**2 * np.eye(2), (3, 2, 2)).copy()
    robot = np.r_[np.array(task.workspace[:2]) + 2.0, 0.0]
    est = _estimate(task, goals + off, robot, cov)
    wait = NavigationController(idle="wait")
    wait.reset(obs, task)
    wait.act(est, obs)
    probs = wait.place_probs
    assert probs is not None and np.all((probs > 0.05) & (probs < 0.95))  # all pending
    assert wait.phase == "wait" and wait.target is None
    ctrl = NavigationController()  # idle="correct", the default
    ctrl.reset(obs, task)
    ctrl.act(est, obs)
    assert ctrl.phase == "engage" and ctrl.target == int(np.argmin(probs)) == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"close_in_gap": 0.5},  # not below grasp_gap
        {"close_in_gap": None},  # off is close_in=False
        {"close_in": 1},
        {"close_in_gap": -0.1},
        {"close_in_gap": float("nan")},
        {"straight_reach": -1.0},
        {"idle": "nap"},
    ],
)
def test_bad_closing_arguments_name_the_value(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        NavigationController(**kwargs)


def test_noise_free_episode_succeeds_with_the_closing_options():
    """Fed the truth of a noise-free world, the defaults (the closing options) place every
    part without a collision (the straight steps keep STRAIGHT_CLEARANCE)."""
    from leaderboard.episode import run_episode

    env = PartsRearrangeEnv(n_parts=4, noise="none")
    ctrl = NavigationController()
    res = run_episode(env, ctrl, None, seed=11)
    assert res.outcome == "success"
    assert res.summary["collisions_by_kind"]["robot_part"] == 0
