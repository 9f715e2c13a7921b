"""Tests of parts_env.potentials against independent references.

References: a plain-Python evaluation of ``log(γ^k / Πβ)`` (``math.log``, ``np.prod``), central
finite differences of the value (gradients, Hessians), and a brute-force argmax of a
finite-difference gradient of ``log ϕ`` for ``next_part``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from parts_env.law import LAW_FIELDS, LawParams
from parts_env.potentials import (
    CHUNK,
    EPS_GAP,
    engage_log_potential,
    global_log_potential,
    move_log_potential,
    next_part,
    unfinished_mask,
)
from parts_env.task import Task, make_task

# Explicit layouts (workspace [0, 30]², unit radii): parts and goals per p.
LAYOUTS: dict[int, tuple[list[list[float]], list[list[float]]]] = {
    1: ([[8.0, 9.0]], [[15.0, 15.0]]),
    2: ([[8.0, 9.0], [22.0, 10.0]], [[12.0, 15.0], [18.0, 15.0]]),
    3: ([[6.0, 6.0], [22.0, 8.0], [14.0, 25.0]], [[12.0, 15.0], [18.0, 15.0], [15.0, 20.0]]),
    5: (
        [[5.0, 5.0], [25.0, 5.0], [15.0, 26.0], [4.0, 22.0], [26.0, 20.0]],
        [[11.0, 13.0], [19.0, 13.0], [15.0, 20.0], [10.0, 19.0], [20.0, 19.0]],
    ),
}


def make(p: int, **kw: object) -> tuple[Task, LawParams, np.ndarray]:
    """The seed's potentials (no boundary term) unless ``workspace_boundary=True``; keywords
    that are :class:`LawParams` fields go to the law, the others to the task."""
    parts, goals = LAYOUTS[p]
    kw.setdefault("workspace_boundary", False)
    law_kw = {k: v for k, v in kw.items() if k in LAW_FIELDS}
    task_kw = {k: v for k, v in kw.items() if k not in LAW_FIELDS}
    task = make_task(p, noise="none").replace(goals=tuple(tuple(g) for g in goals), **task_kw)
    return task, LawParams.for_task(task, **law_kw), np.array(parts, dtype=float)


# ------------------------------------------------------------------ independent references
def ref_engage(r: np.ndarray, parts: np.ndarray, i: int, task: Task, law: LawParams) -> float:
    """log(γ^k / Π_j β_rj), written plainly (valid where every β > 0)."""
    k = float(law.k2)  # type: ignore[arg-type]
    gamma = (r[0] - parts[i][0]) ** 2 + (r[1] - parts[i][1]) ** 2
    betas = []
    for j in range(task.n_parts):
        c = task.robot_radius + task.part_radii[j]  # type: ignore[index]
        betas.append((r[0] - parts[j][0]) ** 2 + (r[1] - parts[j][1]) ** 2 - c**2)
    return math.log(gamma**k / float(np.prod(betas)))


def ref_move(
    x: np.ndarray, parts: np.ndarray, i: int, d: float, task: Task, law: LawParams
) -> float:
    k = float(law.k3)  # type: ignore[arg-type]
    rad = task.part_radii
    goals = task.goals
    assert goals is not None and isinstance(rad, tuple)
    q = (x[0] + d * math.cos(x[2]), x[1] + d * math.sin(x[2]))
    offset = 0.0
    if law.move_gamma_offset:
        for j in range(task.n_parts):
            if j != i:
                offset += (parts[j][0] - goals[j][0]) ** 2 + (parts[j][1] - goals[j][1]) ** 2
    gamma = (q[0] - goals[i][0]) ** 2 + (q[1] - goals[i][1]) ** 2 + offset
    betas = []
    for j in range(task.n_parts):
        if j == i:
            continue
        crj = task.robot_radius + rad[j]
        cij = rad[i] + rad[j]
        betas.append((x[0] - parts[j][0]) ** 2 + (x[1] - parts[j][1]) ** 2 - crj**2)
        betas.append((q[0] - parts[j][0]) ** 2 + (q[1] - parts[j][1]) ** 2 - cij**2)
    return math.log(gamma**k / float(np.prod(betas)))


def ref_global(parts: np.ndarray, task: Task, law: LawParams) -> float:
    goals = task.goals
    rad = task.part_radii
    assert goals is not None and isinstance(rad, tuple)
    gamma = sum(
        (parts[j][0] - goals[j][0]) ** 2 + (parts[j][1] - goals[j][1]) ** 2
        for j in range(task.n_parts)
    )
    betas = [1.0]
    for a in range(task.n_parts):
        for b in range(a + 1, task.n_parts):
            dist2 = (parts[a][0] - parts[b][0]) ** 2 + (parts[a][1] - parts[b][1]) ** 2
            betas.append(dist2 - (rad[a] + rad[b]) ** 2)
    return math.log(gamma**law.k1 / float(np.prod(betas)))


def fd_grad(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(x)
    for a in range(x.size):
        e = np.zeros_like(x)
        e[a] = h
        g[a] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def fd_hess(f, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    n = x.size
    hm = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            ea = np.zeros(n)
            eb = np.zeros(n)
            ea[a] = h
            eb[b] = h
            hm[a, b] = (f(x + ea + eb) - f(x + ea - eb) - f(x - ea + eb) + f(x - ea - eb)) / (
                4 * h * h
            )
    return hm


def free_points(
    rng: np.random.Generator, parts: np.ndarray, task: Task, n: int, margin: float = 0.4
) -> np.ndarray:
    """Robot centres at least ``margin`` clear of every part, inside a slightly grown workspace."""
    out: list[np.ndarray] = []
    c = task.robot_part_contact
    while len(out) < n:
        r = rng.uniform(-3.0, 33.0, 2)
        if np.all(np.linalg.norm(parts - r, axis=1) - c > margin):
            out.append(r)
    return np.array(out)


def free_poses(
    rng: np.random.Generator,
    parts: np.ndarray,
    task: Task,
    i: int,
    d: float,
    n: int,
    margin: float = 0.4,
) -> np.ndarray:
    """Poses where both the robot and the carried part (at r + d u(θ)) are clear of j ≠ i."""
    others = [j for j in range(task.n_parts) if j != i]
    crj = task.robot_part_contact[others]
    cij = task.part_part_contact[i, others]
    out: list[np.ndarray] = []
    while len(out) < n:
        x = np.array([*rng.uniform(-3.0, 33.0, 2), rng.uniform(-np.pi, np.pi)])
        q = x[:2] + d * np.array([math.cos(x[2]), math.sin(x[2])])
        ok_r = np.all(np.linalg.norm(parts[others] - x[:2], axis=1) - crj > margin)
        ok_q = np.all(np.linalg.norm(parts[others] - q, axis=1) - cij > margin)
        if ok_r and ok_q and np.linalg.norm(q - task.goals_array[i]) > 0.3:
            out.append(x)
    return np.array(out)


# ------------------------------------------------------------------ engage
@pytest.mark.parametrize("p", [1, 2, 3, 5])
def test_engage_value_gradient_hessian(p: int) -> None:
    task, law, parts = make(p)
    rng = np.random.default_rng(10 + p)
    pts = free_points(rng, parts, task, 12)
    for i in range(p):
        logv, grad, hess = engage_log_potential(pts, parts, i, task, law)
        assert grad is not None and hess is not None
        assert logv.shape == (12,) and grad.shape == (12, 2) and hess.shape == (12, 2, 2)

        def f(r: np.ndarray, i: int = i) -> float:
            return float(engage_log_potential(r[None], parts, i, task, law, order=0)[0][0])

        def gfun(r: np.ndarray, i: int = i) -> np.ndarray:
            g = engage_log_potential(r[None], parts, i, task, law, order=1)[1]
            assert g is not None
            return g[0]

        for m, r in enumerate(pts):
            assert logv[m] == pytest.approx(
                ref_engage(r, parts, i, task, law), rel=1e-10, abs=1e-10
            )
            np.testing.assert_allclose(grad[m], fd_grad(f, r), rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(hess[m], fd_hess(f, r), rtol=1e-4, atol=1e-5)
            jac_fd = np.stack([fd_grad(lambda z, a=a: gfun(z)[a], r) for a in range(2)])
            np.testing.assert_allclose(hess[m], jac_fd, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(hess[m], hess[m].T, rtol=0, atol=1e-12)


def test_engage_order_and_batch() -> None:
    task, law, parts = make(3)
    rng = np.random.default_rng(1)
    pts = free_points(rng, parts, task, 20)
    lv2, g2, h2 = engage_log_potential(pts, parts, 1, task, law, order=2)
    _, g1, h1 = engage_log_potential(pts, parts, 1, task, law, order=1)
    lv0, g0, h0 = engage_log_potential(pts, parts, 1, task, law, order=0)
    assert h1 is None and g0 is None and h0 is None
    assert g1 is not None and g2 is not None and h2 is not None
    np.testing.assert_array_equal(lv0, lv2)
    np.testing.assert_array_equal(g1, g2)
    for m in range(len(pts)):
        lv, g, h = engage_log_potential(pts[m : m + 1], parts, 1, task, law)
        assert g is not None and h is not None
        np.testing.assert_allclose(lv[0], lv2[m], rtol=1e-14)
        np.testing.assert_allclose(g[0], g2[m], rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(h[0], h2[m], rtol=1e-13, atol=1e-15)


def test_large_batches_are_blocked_consistently() -> None:
    """M > CHUNK runs in blocks: the result equals small-batch evaluation row for row."""
    task, law, parts = make(3)
    rng = np.random.default_rng(2)
    m = 2 * CHUNK + 17
    poses = np.column_stack([rng.uniform(-5, 35, (m, 2)), rng.uniform(-np.pi, np.pi, m)])
    big = engage_log_potential(poses[:, :2], parts, 2, task, law)
    big_move = move_log_potential(poses, parts, 0, 2.2, task, law)
    for start in range(0, m, 1000):
        sl = slice(start, start + 1000)
        small = engage_log_potential(poses[sl, :2], parts, 2, task, law)
        small_move = move_log_potential(poses[sl], parts, 0, 2.2, task, law)
        for a, b in zip((*big, *big_move), (*small, *small_move), strict=True):
            assert a is not None and b is not None
            np.testing.assert_array_equal(a[sl], b)


def test_input_validation() -> None:
    task, law, parts = make(3)
    with pytest.raises(ValueError, match="shape"):
        engage_log_potential(np.zeros(2), parts, 0, task, law)
    with pytest.raises(ValueError, match="parts"):
        engage_log_potential(np.zeros((1, 2)), parts[:2], 0, task, law)
    with pytest.raises(ValueError, match="part index"):
        engage_log_potential(np.zeros((1, 2)), parts, 3, task, law)
    with pytest.raises(ValueError, match="order"):
        engage_log_potential(np.zeros((1, 2)), parts, 0, task, law, order=3)
    with pytest.raises(ValueError, match="grasp distance"):
        move_log_potential(np.zeros((1, 3)), parts, 0, 0.0, task, law)


def test_no_overflow_large_k_far_points() -> None:
    task, law, parts = make(5, k2=40.0, k3=40.0, k1=40.0)
    pts = np.array([[1e6, -1e6], [-5e5, 3e5], [1e4, 1e4], [15.0, 15.0]])
    for i in range(5):
        logv, grad, hess = engage_log_potential(pts, parts, i, task, law)
        assert np.all(np.isfinite(logv)) and np.all(np.isfinite(grad)) and np.all(np.isfinite(hess))
        poses = np.column_stack([pts, np.array([0.3, -2.0, 3.1, 1.0])])
        lv, g, h = move_log_potential(poses, parts, i, 2.2, task, law)
        assert np.all(np.isfinite(lv)) and np.all(np.isfinite(g)) and np.all(np.isfinite(h))
    # moderately far point: the log value still matches the plain formula at k = 40
    r = np.array([60.0, -40.0])
    k = 40.0
    gamma = float(np.sum((r - parts[0]) ** 2))
    betas = np.sum((r - parts) ** 2, axis=1) - task.robot_part_contact**2
    expected = k * math.log(gamma) - float(np.sum(np.log(betas)))
    got = engage_log_potential(r[None], parts, 0, task, law, order=0)[0][0]
    assert got == pytest.approx(expected, rel=1e-12)
    lv, blocks = global_log_potential(parts * 100.0, task, law)
    assert math.isfinite(lv) and np.all(np.isfinite(blocks))


def test_clamped_inside_obstacle() -> None:
    """Inside an obstacle: finite, continuous at the floor, gradient pointing outwards."""
    task, law, parts = make(3)
    i, j = 0, 2  # target part 0 at (6, 6); obstacle part 2 at (14, 25), far from it
    c = task.robot_part_contact[j]
    rng = np.random.default_rng(5)
    ang = rng.uniform(-np.pi, np.pi, 50)
    gap = rng.uniform(-1.0, -0.01, 50)  # strictly inside contact (overlap up to 1 unit)
    pts = parts[j] + (c + gap)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    logv, grad, hess = engage_log_potential(pts, parts, i, task, law)
    assert grad is not None and hess is not None
    assert np.all(np.isfinite(logv)) and np.all(np.isfinite(grad)) and np.all(np.isfinite(hess))
    outward = pts - parts[j]
    # −∇ log φ points out of the obstacle
    assert np.all(np.einsum("md,md->m", -grad, outward) > 0)

    # value continuous across the floor surface (gap = EPS_GAP) and the gradient too (C¹)
    u = np.array([math.cos(0.7), math.sin(0.7)])
    for s in (1e-9, 1e-10):
        a = parts[j] + (c + EPS_GAP + s) * u
        b = parts[j] + (c + EPS_GAP - s) * u
        la, ga, _ = engage_log_potential(np.stack([a, b]), parts, i, task, law, order=1)
        assert ga is not None
        assert abs(la[0] - la[1]) < 10.0 / EPS_GAP * s  # Lipschitz: |∇L| ≈ 2|e|/β_floor
        np.testing.assert_allclose(ga[0], ga[1], rtol=1e-5)

    # inside the floor the returned derivatives are those of the returned value
    def f(r: np.ndarray) -> float:
        return float(engage_log_potential(r[None], parts, i, task, law, order=0)[0][0])

    for r in pts[:10]:
        lv, g, h = engage_log_potential(r[None], parts, i, task, law)
        assert g is not None and h is not None
        np.testing.assert_allclose(g[0], fd_grad(f, r), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(h[0], fd_hess(f, r), rtol=1e-4, atol=1e-4)

    # at the target's own centre γ is floored: finite
    lv, g, h = engage_log_potential(parts[i][None], parts, i, task, law)
    assert np.isfinite(lv).all() and np.isfinite(g).all() and np.isfinite(h).all()


# ------------------------------------------------------------------ move
@pytest.mark.parametrize("p", [1, 2, 3, 5])
@pytest.mark.parametrize("offset", [False, True])
def test_move_value_gradient_hessian(p: int, offset: bool) -> None:
    task, law, parts = make(p, move_gamma_offset=offset)
    rng = np.random.default_rng(100 * p + offset)
    for i in range(p):
        d = float(rng.uniform(2.05, 2.6))
        poses = free_poses(rng, parts, task, i, d, 6)
        # parts[i] is ignored: perturbing it must not change anything
        moved = parts.copy()
        moved[i] += 3.7
        logv, grad, hess = move_log_potential(poses, parts, i, d, task, law)
        lv_b, g_b, h_b = move_log_potential(poses, moved, i, d, task, law)
        np.testing.assert_array_equal(logv, lv_b)
        np.testing.assert_array_equal(grad, g_b)
        np.testing.assert_array_equal(hess, h_b)
        assert grad is not None and hess is not None

        def f(x: np.ndarray, i: int = i, d: float = d) -> float:
            return float(move_log_potential(x[None], parts, i, d, task, law, order=0)[0][0])

        def gfun(x: np.ndarray, i: int = i, d: float = d) -> np.ndarray:
            g = move_log_potential(x[None], parts, i, d, task, law, order=1)[1]
            assert g is not None
            return g[0]

        for m, x in enumerate(poses):
            ref = ref_move(x, parts, i, d, task, law)
            assert logv[m] == pytest.approx(ref, rel=1e-10, abs=1e-10)
            np.testing.assert_allclose(grad[m], fd_grad(f, x), rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(hess[m], fd_hess(f, x), rtol=1e-4, atol=1e-5)
            jac_fd = np.stack([fd_grad(lambda z, a=a: gfun(z)[a], x) for a in range(3)])
            np.testing.assert_allclose(hess[m], jac_fd, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(hess[m], hess[m].T, rtol=0, atol=1e-12)
        # batched result equals per-row evaluation
        for m in range(len(poses)):
            lv1, g1, h1 = move_log_potential(poses[m : m + 1], parts, i, d, task, law)
            assert g1 is not None and h1 is not None
            np.testing.assert_allclose(lv1[0], logv[m], rtol=1e-14)
            np.testing.assert_allclose(g1[0], grad[m], rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(h1[0], hess[m], rtol=1e-13, atol=1e-15)


def test_move_orders() -> None:
    task, law, parts = make(3)
    rng = np.random.default_rng(3)
    poses = free_poses(rng, parts, task, 1, 2.3, 10)
    lv0, g0, h0 = move_log_potential(poses, parts, 1, 2.3, task, law, order=0)
    _, g1, h1 = move_log_potential(poses, parts, 1, 2.3, task, law, order=1)
    lv2, g2, _ = move_log_potential(poses, parts, 1, 2.3, task, law, order=2)
    assert g0 is None and h0 is None and h1 is None
    np.testing.assert_array_equal(lv0, lv2)
    np.testing.assert_array_equal(g1, g2)


def test_move_clamped_is_finite() -> None:
    task, law, parts = make(3)
    # carried part overlapping part 2, robot overlapping part 1
    poses = np.array([[14.0, 23.0, math.pi / 2], [22.5, 8.5, 0.0], [22.0, 8.0, 1.0]])
    lv, g, h = move_log_potential(poses, parts, 0, 2.2, task, law)
    assert np.isfinite(lv).all() and np.isfinite(g).all() and np.isfinite(h).all()


# ------------------------------------------------------------------ global / next part
@pytest.mark.parametrize("p", [1, 2, 3, 5])
def test_global_value_and_blocks(p: int) -> None:
    task, law, parts = make(p)
    rng = np.random.default_rng(7 + p)
    for _ in range(5):
        b = parts + rng.normal(0.0, 1.0, parts.shape)
        logv, blocks = global_log_potential(b, task, law)
        assert logv == pytest.approx(ref_global(b, task, law), rel=1e-10, abs=1e-10)

        def f(flat: np.ndarray) -> float:
            return ref_global(flat.reshape(p, 2), task, law)

        fd = fd_grad(f, b.ravel()).reshape(p, 2)
        np.testing.assert_allclose(blocks, fd, rtol=1e-6, atol=1e-7)


def brute_next_part(
    parts: np.ndarray, task: Task, law: LawParams, exclude: tuple[int, ...] = ()
) -> int | None:
    p = task.n_parts
    goals = task.goals_array

    def f(flat: np.ndarray) -> float:
        return ref_global(flat.reshape(p, 2), task, law)

    fd = fd_grad(f, parts.ravel()).reshape(p, 2)
    best, best_norm = None, -1.0
    for j in range(p):
        if j in exclude:
            continue
        if law.h_skip_finished and math.dist(parts[j], goals[j]) <= task.goal_tol:
            continue
        nrm = math.hypot(*fd[j])
        if nrm > best_norm:
            best, best_norm = j, nrm
    return best


@pytest.mark.parametrize("skip", [True, False])
def test_next_part_matches_brute_force(skip: bool) -> None:
    task, law, parts = make(5, h_skip_finished=skip)
    rng = np.random.default_rng(11)
    goals = task.goals_array
    n_checked = 0
    for trial in range(40):
        b = parts + rng.normal(0.0, 2.0, parts.shape)
        # put some parts at (or near) their goals
        done = rng.random(5) < 0.4
        b[done] = goals[done] + rng.normal(0.0, 0.05, (int(done.sum()), 2))
        _, blocks = global_log_potential(b, task, law)
        norms = np.sort(np.hypot(*blocks.T))
        if norms[-1] - norms[-2] < 1e-6 * norms[-1]:
            continue  # ambiguous argmax
        exclude = (int(trial % 5),) if trial % 3 == 0 else ()
        assert next_part(b, task, law, exclude=exclude) == brute_next_part(b, task, law, exclude)
        n_checked += 1
    assert n_checked > 30


def test_next_part_skips_finished() -> None:
    task, law, parts = make(3)
    goals = task.goals_array
    b = goals.copy()
    b[2] = parts[2]  # only part 2 is unfinished
    assert unfinished_mask(b, task).tolist() == [False, False, True]
    assert next_part(b, task, law) == 2
    assert next_part(b, task, law, exclude=[2]) is None
    b[1] = goals[1] + [0.0, task.goal_tol * 0.99]  # still within tolerance
    assert next_part(b, task, law) == 2
    b[1] = goals[1] + [0.0, task.goal_tol * 1.01]
    assert unfinished_mask(b, task).tolist() == [False, True, True]
    assert next_part(goals, task, law) is None
    # the literal rule ranks finished parts too
    literal = law.replace(h_skip_finished=False)
    assert next_part(goals, task, literal) is not None


# ------------------------------------------------------------------ workspace boundary
def _ref_walls(c: np.ndarray, rho: float, task: Task) -> float:
    """−Σ log(wall gaps) of a disk, written plainly."""
    xmin, ymin, xmax, ymax = task.workspace
    gaps = [c[0] - xmin - rho, xmax - rho - c[0], c[1] - ymin - rho, ymax - rho - c[1]]
    return -sum(math.log(g) for g in gaps)


@pytest.mark.parametrize("p", [2, 3])
def test_boundary_terms_value_gradient_hessian(p: int) -> None:
    task, off, parts = make(p)
    on = off.replace(workspace_boundary=True)
    rng = np.random.default_rng(70 + p)
    pts = free_points(rng, parts, task, 10)
    pts = pts[np.all((pts > 2.5) & (pts < 27.5), axis=1)]  # gaps to the walls > EPS_GAP
    for i in range(p):
        lv_on = engage_log_potential(pts, parts, i, task, on, order=0)[0]
        lv_off = engage_log_potential(pts, parts, i, task, off, order=0)[0]
        ref = np.array([_ref_walls(r, task.robot_radius, task) for r in pts])
        np.testing.assert_allclose(lv_on - lv_off, ref, rtol=1e-10, atol=1e-10)
        _, grad, hess = engage_log_potential(pts, parts, i, task, on)
        assert grad is not None and hess is not None
        for m, r in enumerate(pts):

            def f(z: np.ndarray, i: int = i) -> float:
                return float(engage_log_potential(z[None], parts, i, task, on, order=0)[0][0])

            np.testing.assert_allclose(grad[m], fd_grad(f, r), rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(hess[m], fd_hess(f, r), rtol=1e-4, atol=1e-5)
    d = 2.3
    poses = free_poses(rng, parts, task, 0, d, 10)
    poses = poses[np.all((poses[:, :2] > 4.5) & (poses[:, :2] < 25.5), axis=1)]
    for x in poses:
        q = x[:2] + d * np.array([math.cos(x[2]), math.sin(x[2])])
        lv_on = move_log_potential(x[None], parts, 0, d, task, on, order=0)[0][0]
        lv_off = move_log_potential(x[None], parts, 0, d, task, off, order=0)[0][0]
        ref = _ref_walls(x[:2], task.robot_radius, task) + _ref_walls(q, float(task.radii[0]), task)
        assert lv_on - lv_off == pytest.approx(ref, rel=1e-10, abs=1e-10)

        def fm(z: np.ndarray) -> float:
            return float(move_log_potential(z[None], parts, 0, d, task, on, order=0)[0][0])

        _, g, h = move_log_potential(x[None], parts, 0, d, task, on)
        assert g is not None and h is not None
        np.testing.assert_allclose(g[0], fd_grad(fm, x), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(h[0], fd_hess(fm, x), rtol=1e-4, atol=1e-5)
    # the wall pushes back: near the left wall −∇ points inwards
    near = np.array([[2.05, 15.0]])
    g_wall = engage_log_potential(near, parts, 0, task, on, order=1)[1]
    assert g_wall is not None and -g_wall[0, 0] > 0
