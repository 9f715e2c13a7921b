"""The navigation law's parameters (parts_env.law.LawParams) and their owner, the controller.

Issue 12: the law's exponents and gains left the Task; the controller owns them, and its
escape rule boosts copies of its LawParams instead of copying the Task.
"""

from __future__ import annotations

import dataclasses
from functools import cached_property
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import parts_env  # noqa: F401  (registers the environment)
from baselines.nav import MAX_BOOST, NavigationController
from parts_env import control
from parts_env.control import Subtask, nav_displacement
from parts_env.law import LAW_FIELDS, LawParams
from parts_env.potentials import engage_log_potential, next_part
from parts_env.task import Task, make_task


@pytest.mark.parametrize("p", [1, 2, 3, 6])
def test_exponent_defaults_exceed_factor_counts(p: int) -> None:
    task = make_task(p)
    law = LawParams.for_task(task)
    assert law.k1 == 2.0 and law.k2 == p + 1 and law.k3 == 2 * (p - 1) + 1
    assert LawParams().resolved(p) == law
    assert law.resolved(p) is law  # nothing to fill in
    with pytest.raises(ValueError, match=rf"k2 must be > {p} for n_parts={p} .*got {float(p)}"):
        LawParams.for_task(task, k2=float(p))
    with pytest.raises(ValueError, match=r"LawParams\.k3 must be .*> .*got"):
        LawParams(k3=float(2 * (p - 1))).resolved(p)


def test_defaults_are_the_former_task_defaults() -> None:
    law = LawParams()
    assert (law.k1, law.k2, law.k3) == (2.0, None, None)
    assert (law.move_gamma_offset, law.h_skip_finished, law.workspace_boundary) == (
        False,
        True,
        True,
    )
    assert (law.gain, law.clearance_fraction, law.goal_fraction, law.heading_gain) == (
        5.0,
        0.3,
        0.5,
        0.5,
    )
    assert LAW_FIELDS == tuple(f.name for f in dataclasses.fields(LawParams))
    assert len(LAW_FIELDS) == 10


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"k1": 0.0}, r"LawParams.k1 must be a finite float > 0 .*got 0.0"),
        ({"k2": -1.0}, r"LawParams.k2 must be a finite float > 0 .*got -1.0"),
        ({"k3": float("inf")}, r"LawParams.k3 must be a finite float > 0 .*got inf"),
        ({"gain": 0.0}, r"LawParams.gain must be a finite float > 0, got 0.0"),
        ({"heading_gain": -0.5}, r"LawParams.heading_gain must be a finite float > 0, got -0.5"),
        ({"clearance_fraction": 1.5}, r"LawParams.clearance_fraction must be in \(0, 1\], got 1.5"),
        ({"goal_fraction": 0.0}, r"LawParams.goal_fraction must be in \(0, 1\], got 0.0"),
        ({"workspace_boundary": 1}, r"LawParams.workspace_boundary must be a bool, got 1"),
    ],
)
def test_invalid_values_name_parameter_value_and_range(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LawParams(**kwargs)


def test_replace_validates_and_rejects_unknown_fields() -> None:
    law = LawParams.for_task(make_task(3))
    assert law.replace(gain=0.5).gain == 0.5
    with pytest.raises(ValueError, match="gain"):
        law.replace(gain=-1.0)
    with pytest.raises(TypeError, match="unknown LawParams field"):
        law.replace(goal_tol=0.1)


def test_potentials_and_control_check_the_law_argument() -> None:
    task = make_task(3, noise="none").replace(goals=((8.0, 8.0), (15.0, 15.0), (22.0, 22.0)))
    parts = np.array([[5.0, 5.0], [25.0, 5.0], [15.0, 25.0]])
    poses = np.array([[15.0, 10.0, 0.0]])
    with pytest.raises(TypeError, match=r"law must be a parts_env\.law\.LawParams"):
        sub = Subtask("engage", 0)
        nav_displacement(poses, parts, task, sub, sub)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"must be resolved first; pass LawParams.for_task"):
        nav_displacement(poses, parts, task, LawParams(), Subtask("engage", 0))
    with pytest.raises(ValueError, match=r"k2 must be > 3 for n_parts=3"):
        engage_log_potential(poses[:, :2], parts, 0, task, LawParams(k2=2.5, k3=5.0))
    law = LawParams.for_task(task)
    assert next_part(parts, task, law) in (0, 1, 2)
    # the law is the one passed: a larger gain changes the proportional zone
    weak = law.replace(gain=1e-3)
    a = nav_displacement(poses, parts, task, law, Subtask("engage", 0))
    b = nav_displacement(poses, parts, task, weak, Subtask("engage", 0))
    assert not np.array_equal(a, b)


def test_control_caches_do_not_write_into_the_task() -> None:
    task = make_task(3, noise="none").replace(goals=((8.0, 8.0), (15.0, 15.0), (22.0, 22.0)))
    parts = np.array([[5.0, 5.0], [25.0, 5.0], [15.0, 25.0]])
    law = LawParams.for_task(task)
    before = dict(vars(task))
    poses = np.array([[15.0, 10.0, 0.0], [12.0, 18.0, 1.0]])
    for sub in (Subtask("engage", 1), Subtask("move", 0, 2.2)):
        control.closed_loop_map(poses, parts, task, law, sub)
        control.nav_displacement_jacobian(poses, parts, task, law, sub)
    added = set(vars(task)) - set(before)
    # only the task's own derived constants (its cached properties) may appear
    assert all(isinstance(Task.__dict__.get(name), cached_property) for name in added), added
    assert not hasattr(task, "_cache")


def _episode(p: int = 3, seed: int = 4) -> tuple[Any, dict[str, Any]]:
    env = gym.make("PartsRearrange-v2", n_parts=p, noise="none", difficulty="hard")
    obs, _ = env.reset(seed=seed)
    return env, obs


def test_controller_owns_its_law() -> None:
    env, obs = _episode()
    task = env.unwrapped.task
    ctrl = NavigationController()
    assert ctrl.law is None
    ctrl.reset(obs, task)
    assert ctrl.law == LawParams.for_task(task)
    custom = NavigationController(law={"gain": 0.5, "k2": 40.0})
    assert custom.law == LawParams(gain=0.5, k2=40.0)
    custom.reset(obs, task)
    assert custom.law == LawParams(gain=0.5, k2=40.0, k3=5.0)
    given = LawParams(workspace_boundary=False)
    ctrl = NavigationController(law=given)
    ctrl.reset(obs, task)
    assert ctrl.law is not None and ctrl.law.k2 == 4.0 and not ctrl.law.workspace_boundary
    with pytest.raises(TypeError, match="unknown LawParams field"):
        NavigationController(law={"goal_tol": 0.1})
    with pytest.raises(TypeError, match=r"law must be a parts_env\.law\.LawParams"):
        NavigationController(law=task)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"k2 must be > 3 for n_parts=3"):
        NavigationController(law=LawParams(k2=3.0)).reset(obs, task)
    env.close()


def test_boost_builds_boosted_laws_not_tasks(monkeypatch: pytest.MonkeyPatch) -> None:
    """The escape rule doubles k2, k3 in a copy of the controller's LawParams; the law
    functions always get the episode's own Task object, which is never copied."""
    env, obs = _episode()
    task = env.unwrapped.task
    ctrl = NavigationController()
    ctrl.reset(obs, task)
    base = ctrl.law
    assert base is not None and base.k2 is not None and base.k3 is not None

    def no_copy(*args: Any, **kwargs: Any) -> Task:
        raise AssertionError("the controller copied the Task")

    monkeypatch.setattr(Task, "replace", no_copy)
    seen: list[tuple[Task, LawParams]] = []
    real = control.nav_displacement

    def spy(poses: Any, parts: Any, t: Task, law: LawParams, sub: Subtask) -> Any:
        seen.append((t, law))
        return real(poses, parts, t, law, sub)

    monkeypatch.setattr(control, "nav_displacement", spy)
    ctrl._boost = {i: MAX_BOOST for i in range(task.n_parts)}  # every part stalled 4 times
    for _ in range(5):
        action = ctrl.act(None, obs)
        obs, *_ = env.step(action)
    assert seen
    boosted = LawParams.for_task(task, k2=base.k2 * 2**MAX_BOOST, k3=base.k3 * 2**MAX_BOOST)
    for t, law in seen:
        assert t is task
        assert law == boosted
    assert ctrl.law is base  # the episode's law itself is unchanged
    assert ctrl._law_at(MAX_BOOST) is ctrl._law_at(MAX_BOOST)  # made once per level
    env.close()
