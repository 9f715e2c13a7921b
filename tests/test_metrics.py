"""Episode metrics (parts_env.metrics) against plain-Python loops over the definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from parts_env.metrics import dry, dry_denominator, kh, path_length, success
from parts_env.task import Task


def _task() -> Task:
    return Task(
        n_parts=3,
        part_radii=(1.0, 0.8, 1.2),
        goals=((10.0, 10.0), (14.0, 10.0), (12.0, 14.0)),
    )


def test_dry_and_kh_equal_the_definitions_written_as_loops() -> None:
    task = _task()
    rng = np.random.default_rng(5)
    robot = np.cumsum(rng.normal(size=(40, 2)), axis=0) + 5.0
    parts0 = np.array([[20.0, 20.0], [25.0, 5.0], [5.0, 25.0]])
    final = np.array(task.goals_array) + rng.normal(scale=0.3, size=(3, 2))
    pts = robot.tolist()
    length = sum(math.dist(pts[k], pts[k + 1]) for k in range(len(pts) - 1))
    contact = [task.robot_radius + r for r in task.radii]
    b0 = parts0.tolist()
    approach = sum(math.dist(pts[0], b0[i]) - contact[i] for i in range(3))
    g = task.goals_array.tolist()
    spread = sum(math.dist(g[i], g[j]) for i in range(3) for j in range(i + 1, 3))
    assert path_length(robot) == pytest.approx(length, rel=1e-12)
    assert dry_denominator(robot[0], parts0, task) == pytest.approx(approach + spread, rel=1e-12)
    assert dry(robot, parts0, task) == pytest.approx(length / (approach + spread), rel=1e-12)
    rows = zip(final.tolist(), g, task.radii, strict=True)
    ref_kh = sum(math.dist(b, gi) / r for b, gi, r in rows) / 3
    assert kh(final, task) == pytest.approx(ref_kh, rel=1e-12)


def test_success_is_every_part_within_goal_tol_inclusive() -> None:
    task = _task()
    goals = task.goals_array
    at = goals + np.array([[task.goal_tol, 0.0], [0.0, 0.0], [0.0, -0.1]])
    assert success(at, task)  # exactly on the tolerance counts
    out = at.copy()
    out[1, 1] += task.goal_tol * 1.001
    assert not success(out, task)


def test_bad_inputs_say_what_was_expected() -> None:
    with pytest.raises(ValueError, match=r"shape \(K\+1, 2\)"):
        path_length(np.zeros((4, 3)))
    # the robot touching every part at the start and one part: the denominator is 0
    one = Task(n_parts=1, goals=((10.0, 10.0),))
    with pytest.raises(ValueError, match="denominator must be > 0"):
        dry_denominator([10.0, 12.0], [[10.0, 10.0]], one)
