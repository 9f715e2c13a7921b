"""The task model: presets, derived constants and validation errors."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from parts_env.env import PartsRearrangeEnv
from parts_env.task import (
    DIFFICULTY_LEVELS,
    MOVED_FIELDS,
    NOISE_LEVELS,
    Task,
    make_task,
    resolve_difficulty,
)


@pytest.mark.parametrize("level,var", [("none", 0.0), ("low", 0.2), ("medium", 1.0), ("high", 5.0)])
def test_noise_presets(level: str, var: float) -> None:
    task = make_task(6, noise=level)
    assert task.meas_var == var
    assert task.proc_var == (0.0 if level == "none" else 0.06)
    # heading variances scale with the contact distance d̄ = 2 (docs/MODEL.md §4.4)
    assert task.meas_var_heading == pytest.approx(var / 4.0)
    assert task.proc_var_heading == pytest.approx(task.proc_var / 4.0)
    np.testing.assert_allclose(np.diag(task.meas_cov), [var, var, var / 4.0])
    assert task.noise_free == (level == "none")


def test_task_has_at_most_20_fields() -> None:
    """Issue 12: the Task holds what the robot knows a priori and the simulator needs."""
    names = [f.name for f in dataclasses.fields(Task)]
    assert len(names) <= 20, names
    assert not set(names) & set(MOVED_FIELDS)


@pytest.mark.parametrize("name", sorted(MOVED_FIELDS))
def test_moved_fields_name_their_new_home(name: str) -> None:
    """The law's parameters and the variance floor are no longer Task fields: every way of
    setting them on a task says where they live now."""
    home = "LawParams" if name != "variance_floor" else "VARIANCE_FLOOR"
    value = 1e-6 if name == "variance_floor" else 5.0
    with pytest.raises(TypeError, match=rf"no longer Task fields: {name} is .*{home}"):
        make_task(3, **{name: value})
    with pytest.raises(TypeError, match=rf"no longer Task fields: {name} is .*{home}"):
        make_task(3).replace(**{name: value})
    with pytest.raises(TypeError, match=rf"no longer Task fields: {name} is .*{home}"):
        Task.from_dict({**make_task(3).to_dict(), name: value})
    with pytest.raises(TypeError, match=rf"no longer Task fields: {name} is .*{home}"):
        PartsRearrangeEnv(n_parts=3, **{name: value})


def test_moved_and_unknown_fields_are_both_named() -> None:
    with pytest.raises(TypeError, match=r"k2 is .*LawParams.*unknown Task field\(s\) \['speed'\]"):
        make_task(3, k2=5.0, speed=1.0)


def test_difficulty_presets_and_p1() -> None:
    for name, value in DIFFICULTY_LEVELS.items():
        assert make_task(6, difficulty=name).difficulty == value
    assert make_task(6).difficulty == 26.0  # None -> medium for p >= 2
    assert make_task(1).difficulty is None  # free goals for one part
    assert make_task(3, difficulty=27.5).difficulty == 27.5
    with pytest.raises(ValueError, match="undefined for n_parts=1"):
        make_task(1, difficulty="easy")
    with pytest.raises(ValueError, match="difficulty must be one of"):
        resolve_difficulty("extreme", 3)
    with pytest.raises(ValueError, match="> 0"):
        make_task(3, difficulty=-1.0)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"noise": -0.1}, "noise variance must be finite and >= 0, got -0.1"),
        ({"noise": "loud"}, "noise must be one of"),
        ({"proc_var": -1.0}, "proc_var must be a finite variance >= 0, got -1.0"),
        ({"tau": 0.0}, "tau must be a finite float > 0"),
        ({"part_radii": (1.0, 1.0)}, "part_radii must have n_parts=3 entries, got 2"),
        ({"workspace": (0, 0, -1, 5)}, "workspace must be"),
        ({"noise_model": "cauchy"}, "noise_model must be one of"),
        ({"student_t_dof": 2.0}, "student_t_dof must be a finite float > 2"),
        ({"student_t_dof": float("inf")}, "student_t_dof must be a finite.*got inf.*gaussian"),
        ({"sensor_margin": float("inf")}, "sensor_margin must be a finite float >= 0.*got inf"),
        ({"sensor_margin": -1.0}, "sensor_margin must be a finite float >= 0.*got -1.0"),
        ({"outlier_prob": 1.5}, "outlier_prob must be in"),
    ],
)
def test_invalid_values_name_value_and_range(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_task(3, **kwargs)


def test_unknown_field_is_a_type_error_with_the_valid_names() -> None:
    with pytest.raises(TypeError, match="unknown Task field"):
        make_task(3, goal_tolerance=0.1)
    with pytest.raises(TypeError, match="unknown Task field"):
        make_task(3).replace(speed=1.0)


def test_goals_validation() -> None:
    task = make_task(2)
    ok = task.replace(goals=((10.0, 10.0), (14.0, 10.0)))
    np.testing.assert_array_equal(ok.goals_array, [[10, 10], [14, 10]])
    assert not ok.goals_array.flags.writeable
    with pytest.raises(ValueError, match=r"goals 0 and 1 overlap: centre distance 1.5 < 2"):
        task.replace(goals=((10.0, 10.0), (11.5, 10.0)))
    with pytest.raises(ValueError, match="outside the workspace"):
        task.replace(goals=((0.5, 10.0), (14.0, 10.0)))
    with pytest.raises(ValueError, match=r"shape \(n_parts, 2\) = \(2, 2\)"):
        task.replace(goals=((10.0, 10.0),))
    with pytest.raises(ValueError, match="no goals yet"):
        task.goals_array  # noqa: B018


def test_round_trip_and_pickle() -> None:
    task = make_task(3, noise="low", difficulty="hard").replace(
        goals=((10.0, 10.0), (14.0, 10.0), (12.0, 14.0))
    )
    assert Task.from_dict(task.to_dict()) == task
    assert pickle.loads(pickle.dumps(task)) == task
    assert hash(task) == hash(Task.from_dict(task.to_dict()))


def test_step_length_matches_spec_range() -> None:
    # docs/MODEL.md §4.2: a full-speed step of about 0.5-1 unit, several times the process noise
    task = make_task(6)
    assert 0.5 <= task.step_length <= 1.0
    assert task.step_length >= 2 * math.sqrt(task.proc_var)
    assert set(NOISE_LEVELS) == {"none", "low", "medium", "high"}
