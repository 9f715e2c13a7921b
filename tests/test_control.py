"""Tests of parts_env.control: caps, heading law, Jacobian, closed-loop descents, actions.

References: clearances, distances and headings recomputed plainly here; central finite
differences of ``nav_displacement`` for the Jacobian; noise-free descents on explicit layouts
checked for arrival and for never touching a part.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from parts_env.control import (
    Subtask,
    closed_loop_map,
    displacement_to_action,
    nav_displacement,
    nav_displacement_jacobian,
)
from parts_env.law import LAW_FIELDS, LawParams
from parts_env.potentials import CHUNK, EPS_GAP, engage_log_potential, move_log_potential
from parts_env.task import Task, make_task

# Explicit p = 3 layouts (workspace [0, 30]², unit radii): (parts, goals).
# A: parts spread out; B: part 0's straight path to its goal is blocked by part 1 (it must be
# carried around it); C: parts 1 and 2 form a narrow gate (centre gap 5, free gap 3) part 0
# must pass, and part 2's goal lies beyond part 0.
LAYOUTS: dict[str, tuple[list[list[float]], list[list[float]]]] = {
    "A": ([[6.0, 6.0], [22.0, 8.0], [14.0, 25.0]], [[12.0, 15.0], [18.0, 15.0], [15.0, 20.0]]),
    "B": ([[8.0, 15.0], [15.0, 15.3], [15.0, 5.0]], [[22.0, 15.0], [10.0, 24.0], [24.0, 6.0]]),
    "C": ([[8.0, 15.0], [15.0, 17.5], [15.0, 12.5]], [[22.0, 15.0], [6.0, 24.0], [5.0, 15.0]]),
}


def make(name: str, **kw: object) -> tuple[Task, LawParams, np.ndarray]:
    """The seed's law (no boundary term) unless ``workspace_boundary=True``; keywords that
    are :class:`LawParams` fields go to the law, the others to the task."""
    parts, goals = LAYOUTS[name]
    kw.setdefault("workspace_boundary", False)
    law_kw = {k: v for k, v in kw.items() if k in LAW_FIELDS}
    task_kw = {k: v for k, v in kw.items() if k not in LAW_FIELDS}
    task = make_task(3, noise="none").replace(goals=tuple(tuple(g) for g in goals), **task_kw)
    return task, LawParams.for_task(task, **law_kw), np.array(parts, dtype=float)


def gaps_robot(poses: np.ndarray, parts: np.ndarray, task: Task) -> np.ndarray:
    """(M, p) robot–part gaps ||r − b_j|| − (ρ_r + ρ_j)."""
    rad = np.asarray(task.part_radii)
    return np.linalg.norm(poses[:, None, :2] - parts[None], axis=2) - (task.robot_radius + rad)


def carried(poses: np.ndarray, d: float) -> np.ndarray:
    return poses[:, :2] + d * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])


def gaps_carried(poses: np.ndarray, parts: np.ndarray, task: Task, i: int, d: float) -> np.ndarray:
    """(M, p−1) carried-part gaps ||q − b_j|| − (ρ_i + ρ_j), j ≠ i."""
    rad = np.asarray(task.part_radii)
    others = [j for j in range(task.n_parts) if j != i]
    q = carried(poses, d)
    return np.linalg.norm(q[:, None] - parts[None, others], axis=2) - (rad[i] + rad[others])


def random_poses(
    rng: np.random.Generator, n: int, lo: float = -2.0, hi: float = 32.0
) -> np.ndarray:
    return np.column_stack(
        [rng.uniform(lo, hi, n), rng.uniform(lo, hi, n), rng.uniform(-np.pi, np.pi, n)]
    )


def grasp_poses(
    rng: np.random.Generator, parts: np.ndarray, task: Task, i: int, d: float, n: int
) -> np.ndarray:
    """Poses holding part i at distance d (its current position), robot clear of the others."""
    th = rng.uniform(-np.pi, np.pi, 4 * n)
    poses = np.column_stack([parts[i] - d * np.column_stack([np.cos(th), np.sin(th)]), th])
    others = [j for j in range(task.n_parts) if j != i]
    ok = np.all(gaps_robot(poses, parts, task)[:, others] > 0.2, axis=1)
    return poses[ok][:n]


# ------------------------------------------------------------------ Subtask
def test_subtask_validation() -> None:
    assert Subtask("engage", 1).grasp_distance is None
    assert Subtask("move", 0, 2).grasp_distance == 2.0
    for bad in ({"phase": "carry", "part": 0}, {"phase": "move", "part": 0},
                {"phase": "move", "part": 0, "grasp_distance": 0.0},
                {"phase": "move", "part": 0, "grasp_distance": float("nan")},
                {"phase": "engage", "part": -1}, {"phase": "engage", "part": 1.5}):  # fmt: skip
        with pytest.raises(ValueError):
            Subtask(**bad)  # type: ignore[arg-type]
    task, law, parts = make("A")
    with pytest.raises(ValueError, match="part index"):
        nav_displacement(np.zeros((1, 3)), parts, task, law, Subtask("engage", 3))
    with pytest.raises(ValueError, match="shape"):
        nav_displacement(np.zeros(3), parts, task, law, Subtask("engage", 0))


# ------------------------------------------------------------------ caps and heading law
@pytest.mark.parametrize("name", ["A", "C"])
def test_engage_caps_direction_and_heading(name: str) -> None:
    task, law, parts = make(name)
    rng = np.random.default_rng(21)
    poses = random_poses(rng, 3000)
    poses[:500, :2] = parts[rng.integers(0, 3, 500)] + rng.normal(0, 2.0, (500, 2))  # near / in
    turn = task.tau * task.max_turn_rate
    for i in range(3):
        delta = nav_displacement(poses, parts, task, law, Subtask("engage", i))
        assert delta.shape == poses.shape and np.all(np.isfinite(delta))
        step = np.linalg.norm(delta[:, :2], axis=1)
        clearance = np.maximum(gaps_robot(poses, parts, task).min(axis=1), EPS_GAP)
        _, g, _ = engage_log_potential(poses[:, :2], parts, i, task, law, order=1)
        assert g is not None
        gn = np.linalg.norm(g, axis=1)
        assert np.all(step <= task.step_length * (1 + 1e-12))
        assert np.all(step <= law.clearance_fraction * clearance * (1 + 1e-12))
        # the norm is the smallest cap, the direction is −∇ log φ
        expected = np.minimum.reduce(
            [
                law.gain * gn,
                np.full(len(gn), task.step_length),
                law.clearance_fraction * clearance,
            ]
        )
        np.testing.assert_allclose(step, expected, rtol=1e-12)
        np.testing.assert_allclose(delta[:, :2], -g / gn[:, None] * step[:, None], atol=1e-12)
        assert np.all(step > 0)  # never exactly 0, even inside an obstacle
        # heading law, computed plainly
        for m in range(0, len(poses), 97):
            bearing = math.atan2(parts[i][1] - poses[m, 1], parts[i][0] - poses[m, 0])
            err = (bearing - poses[m, 2] + math.pi) % (2 * math.pi) - math.pi
            want = min(max(law.heading_gain * err, -turn), turn)
            if abs(abs(err) - math.pi) > 1e-9:
                assert delta[m, 2] == pytest.approx(want, abs=1e-12)
        assert np.all(np.abs(delta[:, 2]) <= turn * (1 + 1e-12))


@pytest.mark.parametrize("name", ["A", "B", "C"])
@pytest.mark.parametrize("turn_rate", [3.0, 1.2])
def test_move_caps(name: str, turn_rate: float) -> None:
    task, law, parts = make(name, max_turn_rate=turn_rate)
    rng = np.random.default_rng(22)
    turn = task.tau * task.max_turn_rate
    for i in range(3):
        d = 2.15
        poses = random_poses(rng, 3000)
        near = rng.integers(0, 3, 800)
        poses[:800, :2] = parts[near] + rng.normal(0, 2.5, (800, 2))
        poses[800:1200, :2] = (
            task.goals_array[i]
            - d * np.column_stack([np.cos(poses[800:1200, 2]), np.sin(poses[800:1200, 2])])
            + rng.normal(0, 0.8, (400, 2))
        )  # carried part near its goal
        delta = nav_displacement(poses, parts, task, law, Subtask("move", i, d))
        assert np.all(np.isfinite(delta))
        metric = np.linalg.norm(delta * [1.0, 1.0, d], axis=1)
        clearance = np.maximum(
            np.minimum(
                np.delete(gaps_robot(poses, parts, task), i, axis=1).min(axis=1),
                gaps_carried(poses, parts, task, i, d).min(axis=1),
            ),
            EPS_GAP,
        )
        dist = np.linalg.norm(carried(poses, d) - task.goals_array[i], axis=1)
        tol = 1 + 1e-12
        assert np.all(metric <= task.step_length * tol)
        assert np.all(np.linalg.norm(delta[:, :2], axis=1) <= task.step_length * tol)
        assert np.all(metric <= law.clearance_fraction * clearance * tol)
        assert np.all(metric <= law.goal_fraction * dist * tol)
        assert np.all(np.abs(delta[:, 2]) <= turn * tol)
        # direction: −∇ in the metric (x, y, dθ), i.e. Δ ∝ −(g_x, g_y, g_θ/d²)
        _, g, _ = move_log_potential(poses, parts, i, d, task, law, order=1)
        assert g is not None
        direction = -g * [1.0, 1.0, 1.0 / d**2]
        cos = np.einsum("md,md->m", delta * [1, 1, d], direction * [1, 1, d]) / (
            metric * np.linalg.norm(direction * [1, 1, d], axis=1)
        )
        np.testing.assert_allclose(cos, 1.0, atol=1e-12)
        if turn_rate < 2.0:
            assert np.any(np.abs(delta[:, 2]) >= turn * (1 - 1e-12))  # rescale exercised


def test_batch_equals_rows_and_map() -> None:
    task, law, parts = make("B")
    rng = np.random.default_rng(23)
    poses = random_poses(rng, 30)
    for sub in (Subtask("engage", 1), Subtask("move", 0, 2.3)):
        delta = nav_displacement(poses, parts, task, law, sub)
        jac = nav_displacement_jacobian(poses, parts, task, law, sub)
        for m in range(len(poses)):
            np.testing.assert_allclose(
                nav_displacement(poses[m : m + 1], parts, task, law, sub)[0], delta[m], rtol=1e-13
            )
            np.testing.assert_allclose(
                nav_displacement_jacobian(poses[m : m + 1], parts, task, law, sub)[0],
                jac[m],
                rtol=1e-12,
                atol=1e-14,
            )
        out = closed_loop_map(poses, parts, task, law, sub)
        np.testing.assert_allclose(out[:, :2], poses[:, :2] + delta[:, :2], rtol=1e-15)
        assert np.all((out[:, 2] > -np.pi) & (out[:, 2] <= np.pi))
        dth = (out[:, 2] - poses[:, 2] - delta[:, 2] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(dth, 0.0, atol=1e-12)


def test_large_batches_are_blocked_consistently() -> None:
    task, law, parts = make("C")
    rng = np.random.default_rng(24)
    m = CHUNK + 333
    poses = random_poses(rng, m)
    for sub in (Subtask("engage", 2), Subtask("move", 1, 2.4)):
        delta = nav_displacement(poses, parts, task, law, sub)
        jac = nav_displacement_jacobian(poses, parts, task, law, sub)
        for start in range(0, m, 700):
            sl = slice(start, start + 700)
            np.testing.assert_array_equal(
                delta[sl], nav_displacement(poses[sl], parts, task, law, sub)
            )
            np.testing.assert_array_equal(
                jac[sl], nav_displacement_jacobian(poses[sl], parts, task, law, sub)
            )


# ------------------------------------------------------------------ Jacobian
def fd_jacobian(
    poses: np.ndarray, parts: np.ndarray, task: Task, law: LawParams, sub: Subtask, h: float
):
    """Central differences of nav_displacement, one column per pose coordinate."""
    cols = []
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        plus = nav_displacement(poses + e, parts, task, law, sub)
        minus = nav_displacement(poses - e, parts, task, law, sub)
        cols.append((plus - minus) / (2 * h))
    return np.stack(cols, axis=2)


def check_jacobian(
    poses: np.ndarray, parts: np.ndarray, task: Task, law: LawParams, sub: Subtask
) -> np.ndarray:
    """Compare at points where the FD is stable (away from switching surfaces); return mask."""
    jac = nav_displacement_jacobian(poses, parts, task, law, sub)
    fd1 = fd_jacobian(poses, parts, task, law, sub, 1e-6)
    fd2 = fd_jacobian(poses, parts, task, law, sub, 4e-6)
    scale = 1.0 + np.abs(fd1).max(axis=(1, 2))
    smooth = np.abs(fd1 - fd2).max(axis=(1, 2)) < 1e-6 * scale
    assert smooth.mean() > 0.8, smooth.mean()
    err = np.abs(jac - fd1).max(axis=(1, 2)) / scale
    assert np.all(err[smooth] < 1e-6), (err[smooth].max(), np.argmax(np.where(smooth, err, 0)))
    return np.asarray(smooth)


def active_cap(
    poses: np.ndarray, parts: np.ndarray, task: Task, law: LawParams, sub: Subtask
) -> np.ndarray:
    """Index of the active norm cap (0 gain, 1 speed, 2 clearance, 3 goal), computed plainly."""
    i = sub.part
    if sub.phase == "engage":
        _, g, _ = engage_log_potential(poses[:, :2], parts, i, task, law, order=1)
        assert g is not None
        gn = np.linalg.norm(g, axis=1)
        clearance = np.maximum(gaps_robot(poses, parts, task).min(axis=1), EPS_GAP)
        goal = np.full(len(gn), np.inf)
    else:
        d = sub.grasp_distance
        assert d is not None
        _, g, _ = move_log_potential(poses, parts, i, d, task, law, order=1)
        assert g is not None
        gn = np.linalg.norm(g * [1.0, 1.0, 1.0 / d], axis=1)
        clearance = np.maximum(
            np.minimum(
                np.delete(gaps_robot(poses, parts, task), i, axis=1).min(axis=1),
                gaps_carried(poses, parts, task, i, d).min(axis=1),
            ),
            EPS_GAP,
        )
        goal = law.goal_fraction * np.linalg.norm(carried(poses, d) - task.goals_array[i], axis=1)
    caps = np.stack(
        [
            law.gain * gn,
            np.full(len(gn), task.step_length),
            law.clearance_fraction * clearance,
            goal,
        ]
    )
    return np.asarray(caps.argmin(axis=0))


@pytest.mark.parametrize("boundary", [False, True])
def test_jacobian_engage(boundary: bool) -> None:
    # a small gain so that the proportional zone is active somewhere too
    task, law, parts = make("C", gain=0.5, workspace_boundary=boundary)
    rng = np.random.default_rng(31)
    poses = random_poses(rng, 600)
    poses[:250, :2] = parts[rng.integers(0, 3, 250)] + rng.normal(0, 2.0, (250, 2))
    for i in range(3):
        sub = Subtask("engage", i)
        smooth = check_jacobian(poses, parts, task, law, sub)
        active = active_cap(poses, parts, task, law, sub)
        for cap in (0, 1, 2):  # every cap of the engage law was checked somewhere
            assert np.any(smooth & (active == cap)), cap
        jac = nav_displacement_jacobian(poses, parts, task, law, sub)
        assert np.all(jac[:, :2, 2] == 0.0)  # the translation ignores the heading


@pytest.mark.parametrize("turn_rate", [3.0, 1.2])
@pytest.mark.parametrize("offset", [False, True])
@pytest.mark.parametrize("boundary", [False, True])
def test_jacobian_move(turn_rate: float, offset: bool, boundary: bool) -> None:
    task, law, parts = make(
        "B",
        max_turn_rate=turn_rate,
        move_gamma_offset=offset,
        gain=0.5,
        workspace_boundary=boundary,
    )
    rng = np.random.default_rng(32)
    d = 2.2
    turn = task.tau * task.max_turn_rate
    for i in range(3):
        sub = Subtask("move", i, d)
        poses = random_poses(rng, 600)
        poses[:200, :2] = parts[rng.integers(0, 3, 200)] + rng.normal(0, 2.5, (200, 2))
        poses[200:350, :2] = (
            task.goals_array[i]
            - d * np.column_stack([np.cos(poses[200:350, 2]), np.sin(poses[200:350, 2])])
            + rng.normal(0, 0.7, (150, 2))
        )
        smooth = check_jacobian(poses, parts, task, law, sub)
        active = active_cap(poses, parts, task, law, sub)
        delta = nav_displacement(poses, parts, task, law, sub)
        rescaled = np.abs(delta[:, 2]) >= turn * (1 - 1e-9)
        caps = (0, 1, 2) if offset else (0, 1, 2, 3)  # with the offset the goal cap is rare
        for cap in caps:
            assert np.any(smooth & (active == cap) & ~rescaled), (i, cap)
        if turn_rate < 2.0:
            assert np.any(smooth & rescaled), i


# ------------------------------------------------------------------ closed-loop descents
#: The controller's default grasp gap (baselines.nav.NavigationController(grasp_gap=0.5)).
GRASP_GAP = 0.5


@pytest.mark.parametrize("name", ["A", "C"])
def test_engage_descent_reaches_part_without_contact(name: str) -> None:
    task, law, parts = make(name)
    rng = np.random.default_rng(41)
    starts = random_poses(rng, 400, 1.0, 29.0)
    starts = starts[gaps_robot(starts, parts, task).min(axis=1) > GRASP_GAP + 0.2][:60]
    for i in range(3):
        sub = Subtask("engage", i)
        x = starts.copy()
        done = np.zeros(len(x), bool)
        for _ in range(4000):
            act = ~done
            if not act.any():
                break
            x[act] = closed_loop_map(x[act], parts, task, law, sub)
            gaps = gaps_robot(x[act], parts, task)
            assert gaps.min() > 0.0, "the robot touched a part"
            done[act] = gaps[:, i] <= GRASP_GAP
        assert done.all(), f"part {i}: {np.count_nonzero(~done)} of {len(x)} starts did not arrive"


@pytest.mark.parametrize(
    ("name", "i"), [("A", 0), ("A", 1), ("A", 2), ("B", 0), ("B", 1), ("B", 2), ("C", 0), ("C", 2)]
)
def test_move_descent_reaches_goal_without_collision(name: str, i: int) -> None:
    task, law, parts = make(name)
    rng = np.random.default_rng(42)
    d = float(task.robot_part_contact[i] + 0.3)  # grasped at the stand-off gap
    x = grasp_poses(rng, parts, task, i, d, 40)
    assert len(x) >= 20
    sub = Subtask("move", i, d)
    others = [j for j in range(3) if j != i]
    done = np.zeros(len(x), bool)
    for _ in range(3000):
        act = ~done
        if not act.any():
            break
        x[act] = closed_loop_map(x[act], parts, task, law, sub)
        assert gaps_robot(x[act], parts, task)[:, others].min() > 0.0, "robot collision"
        assert gaps_carried(x[act], parts, task, i, d).min() > 0.0, "carried-part collision"
        dist = np.linalg.norm(carried(x[act], d) - task.goals_array[i], axis=1)
        done[act] = dist <= task.goal_tol
    assert done.all(), f"{np.count_nonzero(~done)} of {len(x)} carries did not arrive"


# ------------------------------------------------------------------ actions
def test_displacement_to_action_range_and_values() -> None:
    task, law, parts = make("B", max_turn_rate=1.2)
    rng = np.random.default_rng(51)
    poses = random_poses(rng, 2000)
    for sub in (Subtask("engage", 0), Subtask("move", 0, 2.1), Subtask("move", 2, 2.4)):
        deltas = nav_displacement(poses, parts, task, law, sub)
        for m in range(0, len(deltas), 7):
            a = displacement_to_action(deltas[m], task, grip=bool(m % 2))
            assert a.dtype == np.float32 and a.shape == (4,)
            assert np.all(np.abs(a) <= 1.0)
            assert math.hypot(float(a[0]), float(a[1])) <= 1.0 + 1e-6
            assert a[3] == (1.0 if m % 2 else -1.0)
            np.testing.assert_allclose(
                a[:2], deltas[m, :2] / (task.tau * task.max_speed), atol=1e-6
            )
            np.testing.assert_allclose(
                a[2], deltas[m, 2] / (task.tau * task.max_turn_rate), atol=1e-6
            )
    full = np.array([task.step_length, 0.0, -task.tau * task.max_turn_rate])
    np.testing.assert_array_equal(
        displacement_to_action(full * (1 + 5e-7), task, grip=False), [1.0, 0.0, -1.0, -1.0]
    )
    with pytest.raises(ValueError, match="exceeds"):
        displacement_to_action(full * 1.01, task, grip=False)
    with pytest.raises(ValueError, match="exceeds"):
        displacement_to_action([0.5 * task.step_length, 0.9 * task.step_length, 0.0], task, True)
    with pytest.raises(ValueError, match="finite"):
        displacement_to_action([np.nan, 0.0, 0.0], task, True)
    with pytest.raises(ValueError, match="finite"):
        displacement_to_action([0.0, 0.0], task, True)
