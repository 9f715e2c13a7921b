"""The compiled (numba) control law agrees with the numpy reference (issue 3, acceptance 5)."""

from __future__ import annotations

import numpy as np
import pytest

from parts_env import control
from parts_env.control import Subtask, _law
from parts_env.law import LawParams
from parts_env.task import Task, make_task

pytest.importorskip("numba")

GOALS = ((6.0, 24.0), (12.0, 24.0), (18.0, 24.0), (24.0, 24.0), (6.0, 6.0), (24.0, 6.0))


def _task(boundary: bool, offset: bool = False) -> tuple[Task, LawParams]:
    t = make_task(6, noise="medium").replace(goals=GOALS)
    return t, LawParams.for_task(t, workspace_boundary=boundary, move_gamma_offset=offset)


def _poses(rng: np.random.Generator, parts: np.ndarray, task, i: int, d: float) -> np.ndarray:
    """Uniform poses plus poses near (and inside) parts, near and beyond walls, at the
    engage target and with the carried part near its goal."""
    n = 400
    x = np.c_[rng.uniform(-1.0, 31.0, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    blocks = [x]
    for j in range(task.n_parts):  # within ±0.3 of contact, some inside
        ang = rng.uniform(-np.pi, np.pi, 40)
        rad = task.robot_part_contact[j] + rng.uniform(-0.3, 0.3, 40)
        c = parts[j] + rad[:, None] * np.c_[np.cos(ang), np.sin(ang)]
        blocks.append(np.c_[c, rng.uniform(-np.pi, np.pi, 40)])
    for lo, hi in ((0.5, 2.5), (27.5, 29.5)):  # near walls
        w = rng.uniform(lo, hi, (40, 2))
        blocks.append(np.c_[w, rng.uniform(-np.pi, np.pi, 40)])
    th = rng.uniform(-np.pi, np.pi, 40)  # carried part q = r + d u(θ) near its goal
    q = task.goals_array[i] + rng.normal(scale=0.3, size=(40, 2))
    blocks.append(np.c_[q - d * np.c_[np.cos(th), np.sin(th)], th])
    blocks.append(np.c_[parts[i] + rng.normal(scale=1e-3, size=(5, 2)), np.zeros(5)])
    return np.concatenate(blocks)


@pytest.mark.parametrize("boundary", [True, False])
@pytest.mark.parametrize("phase", ["engage", "move"])
@pytest.mark.parametrize("offset", [False, True])
def test_compiled_law_matches_numpy(boundary: bool, phase: str, offset: bool) -> None:
    rng = np.random.default_rng(hash((boundary, phase, offset)) % 2**32)
    task, law = _task(boundary, offset)
    parts = rng.uniform(3.0, 27.0, size=(6, 2))
    i = 2
    d = float(task.robot_part_contact[i]) + 0.1
    sub = Subtask(phase, i, grasp_distance=d if phase == "move" else None)  # type: ignore[arg-type]
    x = _poses(rng, parts, task, i, d)
    assert x.shape[0] <= control.NUMBA_MAX_M
    ref = _law(x, parts, task, law, sub, jac=False).delta
    fast = control.nav_displacement(x, parts, task, law, sub)
    assert control._NUMBA  # the compiled path ran
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)
    mapped = control.closed_loop_map(x, parts, task, law, sub)
    want = x + ref
    want[:, 2] = control.wrap_angle(want[:, 2])
    dth = (mapped[:, 2] - want[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(mapped[:, :2], want[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dth, 0.0, atol=1e-12)
    assert np.all(mapped[:, 2] <= np.pi) and np.all(mapped[:, 2] > -np.pi)


def test_threshold_falls_back_to_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    task, law = _task(True)
    rng = np.random.default_rng(1)
    parts = rng.uniform(3.0, 27.0, size=(6, 2))
    x = np.c_[rng.uniform(1, 29, (50, 2)), rng.uniform(-3, 3, 50)]
    sub = Subtask("engage", 0)
    monkeypatch.setattr(control, "NUMBA_MAX_M", 0)
    ref = _law(x, parts, task, law, sub, jac=False).delta
    assert np.array_equal(control.nav_displacement(x, parts, task, law, sub), ref)


@pytest.mark.parametrize("boost", [0, 2])
def test_kernel_params_are_named_and_equal_their_sources(boost: int) -> None:
    """The kernels get the law's scalars by name (issue 12): each field of the parameter set
    equals the LawParams / Task value it is built from, and the record the kernels read holds
    the same names and values."""
    task, base = _task(True)
    assert base.k2 is not None and base.k3 is not None
    law = base.replace(k2=base.k2 * 2**boost, k3=base.k3 * 2**boost)  # the escape rule's boost
    xmin, ymin, xmax, ymax = task.workspace
    r, turn = task.robot_radius, task.tau * task.max_turn_rate
    robot_walls = (xmin + r, xmax - r, ymin + r, ymax - r)

    _, eng = control._kernel_params(task, law, Subtask("engage", 3))
    assert isinstance(eng, control.EngageKernelParams)
    assert eng._asdict() == {
        "part": 3,
        "k2": law.k2,
        "gain": law.gain,
        "step_length": task.step_length,
        "clearance_fraction": law.clearance_fraction,
        "heading_gain": law.heading_gain,
        "max_turn": turn,
        "workspace_boundary": law.workspace_boundary,
        "walls": robot_walls,
    }

    d = float(task.robot_part_contact[2]) + 0.1
    _, mov = control._kernel_params(task, law, Subtask("move", 2, grasp_distance=d))
    assert isinstance(mov, control.MoveKernelParams)
    ri = float(task.radii[2])
    assert mov._asdict() == {
        "goal_x": GOALS[2][0],
        "goal_y": GOALS[2][1],
        "grasp_distance": d,
        "k3": law.k3,
        "gain": law.gain,
        "step_length": task.step_length,
        "clearance_fraction": law.clearance_fraction,
        "goal_fraction": law.goal_fraction,
        "max_turn": turn,
        "workspace_boundary": law.workspace_boundary,
        "robot_walls": robot_walls,
        "part_walls": (xmin + ri, xmax - ri, ymin + ri, ymax - ri),
    }

    for params in (eng, mov):  # the record passed to the kernels: same names, same values
        rec = control._record(params)[0]
        assert rec.dtype.names == params._fields
        for name, value in params._asdict().items():
            assert np.array_equal(rec[name], value), name
