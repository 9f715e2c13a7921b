"""The detour planner (baselines.detour): grid paths round the obstacles, or None."""

from __future__ import annotations

import numpy as np

from baselines.detour import REACH_GAP, RESOLUTION, plan_engage, plan_move
from parts_env.task import Task, make_task

#: A cup of parts open to the left round (15, 15), and a far part to engage / carry.
CUP = [(17.3, 15.0), (15.0, 17.3), (15.0, 12.7), (25.0, 25.0)]


def _task(goals: list[tuple[float, float]]) -> Task:
    return make_task(len(goals), noise="none").replace(goals=tuple(goals))


def _clear(points: np.ndarray, radius: float, parts: np.ndarray, radii: np.ndarray) -> bool:
    gaps = np.hypot(*(points[:, None, :] - parts[None]).transpose(2, 0, 1)) - radius - radii
    return bool(np.all(gaps > 0.0))


def test_engage_path_leaves_the_cup_and_reaches_the_part() -> None:
    parts = np.array(CUP)
    task = _task([(5.0, 5.0), (5.0, 25.0), (25.0, 5.0), (25.0, 15.0)])
    path = plan_engage(np.array([15.0, 15.0]), parts, task, 3)
    assert path is not None and path.shape[1] == 2
    assert np.hypot(*(path[0] - [15.0, 15.0])) <= 2 * RESOLUTION
    end = np.hypot(*(path[-1] - parts[3])) - task.robot_part_contact[3]
    assert 0.0 < end <= REACH_GAP
    assert path[:, 0].min() < 14.0  # out through the open side
    assert _clear(path, task.robot_radius, parts, task.radii)
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert np.all(steps <= RESOLUTION * np.sqrt(2) + 1e-9)


def test_move_path_carries_the_part_to_its_goal() -> None:
    parts = np.array(CUP)
    goals = [*CUP[:3], (15.0, 15.0)]  # part 3 into the cup
    task = _task(goals)
    d = task.robot_part_contact[3] + 0.2
    robot = parts[3] - [d, 0.0]
    path = plan_move(np.array([*robot, 0.0]), d, parts, task, 3)
    assert path is not None and path.shape[1] == 3
    carried = path[:, :2] + d * np.c_[np.cos(path[:, 2]), np.sin(path[:, 2])]
    assert np.hypot(*(carried[-1] - goals[3])) <= RESOLUTION
    others = parts[:3]
    assert _clear(carried, task.radii[3], others, task.radii[:3])
    assert _clear(path[:, :2], task.robot_radius, others, task.radii[:3])


def test_no_path_into_a_closed_pocket() -> None:
    ring = [(15.0 + 2.05 * np.cos(a), 15.0 + 2.05 * np.sin(a)) for a in np.arange(6) * np.pi / 3]
    parts = np.array([*ring, (25.0, 25.0)])
    task = _task([*ring, (15.0, 15.0)])
    d = task.robot_part_contact[6] + 0.2
    assert plan_move(np.array([25.0 - d, 25.0, 0.0]), d, parts, task, 6) is None
