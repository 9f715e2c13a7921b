r"""Batched log-space navigation potentials with analytic gradients and Hessians (seed §2).

All potentials are evaluated as logarithms: ``|∇φ|`` spans 10⁹–10¹⁹ over the workspace
(measured) and ``γ^k`` overflows long before ``k = 40``, while ``log φ`` and its
derivatives are well scaled. Every function takes a leading axis ``M`` of robot states
(particles call these every step); batches longer than :data:`CHUNK` rows run in blocks so
the temporaries stay in cache.

Potentials (contact distances ``c_rj = ρ_r + ρ_j``, ``c_ij = ρ_i + ρ_j``, with the seed's
``(ρ_a − ρ_b)²`` typo corrected to ``+``):

Engage part ``i`` (robot centre ``r``; part ``i`` stays in the product, the literal reading,
so the robot settles on a stand-off ring just outside contact)::

    log φ_i(r) = k2 · log γ_i − Σ_{j∈P} log β_rj,   γ_i = ||r − b_i||²,
    β_rj = ||r − b_j||² − c_rj²

Move part ``i`` (pose ``(x, y, θ)``; the part rides at ``q = r + d·u(θ)``,
``u(θ) = (cos θ, sin θ)``)::

    log ψ_i = k3 · log γ − Σ_{j≠i} [ log β_rj(r) + log(||q − b_j||² − c_ij²) ],
    γ = ||q − g_i||² + C_i,   C_i = Σ_{j≠i} ||b_j − g_j||²  (law.move_gamma_offset) or 0

Global (next-part selection, never descended)::

    log ϕ(b) = k1 · log Σ_i ||b_i − g_i||² − Σ_{i<j} log(||b_i − b_j||² − c_ij²)
    h(b) = argmax_i ||∂ log ϕ / ∂b_i||   over unfinished parts (law.h_skip_finished)

Since ``ϕ > 0`` scales every block of ``∇ϕ = ϕ ∇ log ϕ`` equally, the argmax of the block
norms is the same on ``log ϕ``.

Inside an obstacle
------------------
Where an obstacle factor ``β`` falls below ``β_floor = (c + EPS_GAP)² − c²`` (the value at the
gap ``EPS_GAP``), the formula is meaningless (``β ≤ 0`` inside contact). Each factor's
logarithm is then replaced by its first-order expansion in ``β`` about the floor::

    L(β) = log β                                   for β > β_floor
    L(β) = log β_floor + (β − β_floor) / β_floor   for β ≤ β_floor

``L`` is continuous and continuously differentiable at the floor and finite everywhere
(``β ≥ −c²``), its gradient ``∇L = 2e/β_floor`` (``e`` = the vector from the obstacle's
centre) keeps ``−∇ log Φ`` pointing *out of* the obstacle with the strength it has at the
floor, and the Hessian returned (``2I/β_floor`` for that factor) is the exact Hessian of this
extended value, so values, gradients and Hessians stay mutually consistent everywhere. The
attractive ``γ`` is floored at :data:`GAMMA_FLOOR` (``1e-12``) so ``log`` never sees 0; below
the floor the ``γ`` term is constant (zero gradient and Hessian).

Law parameters
--------------
Every potential takes the :class:`~parts_env.task.Task` (geometry, goals) and, beside it, the
navigation law's :class:`~parts_env.law.LawParams` (the exponents ``k1, k2, k3`` and the
options ``move_gamma_offset``, ``h_skip_finished``, ``workspace_boundary``), resolved for the
task's number of parts (``LawParams.for_task(task)``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from parts_env.geometry import at_goal
from parts_env.law import LawParams
from parts_env.task import Task

__all__ = [
    "EPS_GAP",
    "GAMMA_FLOOR",
    "engage_log_potential",
    "global_log_potential",
    "move_log_potential",
    "next_part",
    "obstacle_floor",
    "unfinished_mask",
    "wall_gaps",
]

FloatArray = NDArray[np.float64]

#: Gap (workspace units) at which an obstacle factor is floored: ``β_floor = (c+ε)² − c²``.
EPS_GAP: float = 1e-3
#: Floor of the attractive ``γ`` so that ``log γ`` stays finite.
GAMMA_FLOOR: float = 1e-12
#: Rows per block in batched evaluations: the ``(p, block)`` temporaries then stay in cache
#: (faster than one pass at large M: ``benchmarks/bench_filters.py``, the closed-loop table).
CHUNK: int = 4096


def obstacle_floor(contact: ArrayLike) -> FloatArray:
    """``β_floor = (c + EPS_GAP)² − c² = 2 c EPS_GAP + EPS_GAP²`` for contact distances ``c``."""
    c = np.asarray(contact, dtype=float)
    return np.asarray(2.0 * c * EPS_GAP + EPS_GAP * EPS_GAP)


# --------------------------------------------------------------------------- validation
def _points(x: ArrayLike, width: int, name: str) -> FloatArray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(
            f"{name} must have shape (M, {width}) (a batch of M states), got {a.shape}; "
            f"for a single state pass {name}[None]"
        )
    return a


def _parts(parts: ArrayLike, task: Task) -> FloatArray:
    b = np.asarray(parts, dtype=float)
    if b.shape != (task.n_parts, 2):
        raise ValueError(f"parts must have shape (n_parts, 2) = ({task.n_parts}, 2), got {b.shape}")
    return b


def _index(i: int, task: Task) -> int:
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < task.n_parts:
        raise ValueError(f"part index must be an int in [0, {task.n_parts}), got {i!r}")
    return int(i)


def _checked_law(law: LawParams, task: Task) -> LawParams:
    """``law`` if it is a :class:`LawParams` resolved for ``task``, else raise naming the fix."""
    if not isinstance(law, LawParams):
        raise TypeError(
            f"law must be a parts_env.law.LawParams (the navigation law's parameters, passed "
            f"beside the task: LawParams.for_task(task)), got {type(law).__name__}"
        )
    return law.check(task)


def _order(order: int) -> int:
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0 (value), 1 (+gradient) or 2 (+Hessian), got {order!r}")
    return int(order)


def _in_chunks(
    fn: Callable[[FloatArray], tuple[FloatArray | None, ...]], x: FloatArray
) -> tuple[FloatArray | None, ...]:
    """``fn`` over blocks of :data:`CHUNK` rows of ``x``, results stacked along axis 0."""
    m = x.shape[0]
    if m <= CHUNK:
        return fn(x)
    first = fn(x[:CHUNK])
    outs = [None if a is None else np.empty((m, *a.shape[1:])) for a in first]
    for out, a in zip(outs, first, strict=True):
        if out is not None:
            out[:CHUNK] = a
    for start in range(CHUNK, m, CHUNK):
        part = fn(x[start : start + CHUNK])
        for out, a in zip(outs, part, strict=True):
            if out is not None:
                out[start : start + CHUNK] = a
    return tuple(outs)


@lru_cache(maxsize=1024)
def _others(n_parts: int, i: int) -> NDArray[np.intp]:
    """``(p − 1,)`` the part indices other than ``i`` (read-only; cached per ``(p, i)``)."""
    idx = np.array([j for j in range(n_parts) if j != i], dtype=np.intp)
    idx.setflags(write=False)
    return idx


def _move_offset(parts: FloatArray, i: int, task: Task, law: LawParams) -> float:
    """The move ``γ``'s offset ``C_i = Σ_{j≠i} ||b_j − g_j||²`` (``law.move_gamma_offset``;
    0 without it or without other parts), for :func:`_move_eval` and the compiled move law."""
    others = _others(task.n_parts, i)
    if not (law.move_gamma_offset and others.size):
        return 0.0
    return float(np.sum((parts[others] - task.goals_array[others]) ** 2))


# --------------------------------------------------------------------------- obstacle factors
class _Factors(NamedTuple):
    """One set of obstacle factors ``β = ||e||² − c²`` for ``K`` obstacles and ``M`` points.

    Arrays are ``(K, M)`` (obstacle-major): reductions over the few obstacles then run over
    contiguous rows, several times faster than over a short trailing axis.
    """

    ex: FloatArray  # (K, M) x of e = point − obstacle centre
    ey: FloatArray  # (K, M)
    n2: FloatArray  # (K, M) ||e||²
    beta: FloatArray  # (K, M) β (unclamped)
    bc: FloatArray  # (K, M) max(β, β_floor)
    w: FloatArray  # (K, M) L'(β) = 1 / max(β, β_floor)


def _factors(px: FloatArray, py: FloatArray, centres: FloatArray, contact: FloatArray) -> _Factors:
    ex = px - centres[:, 0, None]
    ey = py - centres[:, 1, None]
    n2 = ex * ex
    n2 += ey * ey
    beta = n2 - (contact * contact)[:, None]
    bc = np.maximum(beta, obstacle_floor(contact)[:, None])
    return _Factors(ex, ey, n2, beta, bc, 1.0 / bc)


def _sum_log(f: _Factors) -> FloatArray:
    """``Σ_K L(β)`` (M,): ``log`` above the floor, its linear extension below."""
    return np.asarray(np.log(f.bc).sum(axis=0) + np.einsum("km,km->m", f.beta - f.bc, f.w))


def _neg_log_grad(f: _Factors) -> tuple[FloatArray, FloatArray]:
    """Gradient of ``−Σ L(β)``: ``−2 Σ w e``."""
    return -2.0 * np.einsum("km,km->m", f.w, f.ex), -2.0 * np.einsum("km,km->m", f.w, f.ey)


def _neg_log_hess(f: _Factors) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Hessian of ``−Σ L(β)``: ``−2 Σ w I + 4 Σ v e eᵀ``, ``v = −L'' = 1/β²`` above the floor."""
    v = np.where(f.beta >= f.bc, f.w * f.w, 0.0)  # β >= bc exactly where β >= β_floor
    diag = -2.0 * f.w.sum(axis=0)
    vx = v * f.ex
    hxx = diag + 4.0 * np.einsum("km,km->m", vx, f.ex)
    hxy = 4.0 * np.einsum("km,km->m", vx, f.ey)
    hyy = diag + 4.0 * np.einsum("km,km->m", v * f.ey, f.ey)
    return hxx, hxy, hyy


#: Outward normals of the four walls as (∂w/∂x, ∂w/∂y) of the gap ``w``: left, right, bottom,
#: top. The gap of a disk of radius ρ at p to the left wall is ``p_x − xmin − ρ``, etc.
WALL_NORMALS: FloatArray = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def wall_gaps(px: FloatArray, py: FloatArray, radius: float, task: Task) -> FloatArray:
    """Gaps ``(4, M)`` from disks of ``radius`` centred at ``(px, py)`` to the four walls."""
    xmin, ymin, xmax, ymax = task.workspace
    out = np.empty((4, px.shape[0]))
    out[0] = px - (xmin + radius)
    out[1] = (xmax - radius) - px
    out[2] = py - (ymin + radius)
    out[3] = (ymax - radius) - py
    return out


class _Walls(NamedTuple):
    """``−Σ_walls L(w)`` of one disk with its gradient and (diagonal) Hessian."""

    value: FloatArray  # (M,)
    gx: FloatArray  # (M,)
    gy: FloatArray
    hxx: FloatArray
    hyy: FloatArray


def _walls(px: FloatArray, py: FloatArray, radius: float, task: Task) -> _Walls:
    """Boundary factors (``law.workspace_boundary``): each wall gap ``w`` enters as a factor
    of ``β``, with the same linear extension ``L`` below :data:`EPS_GAP` as the obstacles."""
    w = wall_gaps(px, py, radius, task)
    wc = np.maximum(w, EPS_GAP)
    inv = 1.0 / wc
    value = -(np.log(wc).sum(axis=0) + np.einsum("km,km->m", w - wc, inv))
    v = np.where(w >= wc, inv * inv, 0.0)
    return _Walls(value, inv[1] - inv[0], inv[3] - inv[2], v[0] + v[1], v[2] + v[3])


def _repulsion_grad(f: _Factors, walls: _Walls | None) -> tuple[FloatArray, FloatArray]:
    """Gradient ``(x, y)`` of one disk's repulsive terms: the obstacles'
    (:func:`_neg_log_grad`) plus the walls' (``law.workspace_boundary``; None without)."""
    gx, gy = _neg_log_grad(f)
    if walls is not None:
        gx, gy = gx + walls.gx, gy + walls.gy
    return gx, gy


def _repulsion_hess(f: _Factors, walls: _Walls | None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Hessian ``(xx, xy, yy)`` of one disk's repulsive terms: the obstacles'
    (:func:`_neg_log_hess`) plus the walls' diagonal (None without walls)."""
    hxx, hxy, hyy = _neg_log_hess(f)
    if walls is not None:
        hxx, hyy = hxx + walls.hxx, hyy + walls.hyy
    return hxx, hxy, hyy


def _disk_hess(
    a: FloatArray,
    b4: FloatArray,
    ex: FloatArray,
    ey: FloatArray,
    f: _Factors,
    walls: _Walls | None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Hessian ``(xx, xy, yy)`` of ``k log γ`` (``γ = ||e||²`` plus a constant: ``a I − b4 e
    eᵀ``, ``a = 2k/γ``, ``b4 = 4k/γ²``) plus :func:`_repulsion_hess`, for the disk that the
    attraction pulls (the robot when engaging, the carried part when moving)."""
    hxx, hxy, hyy = _repulsion_hess(f, walls)
    return a - b4 * ex * ex + hxx, -b4 * ex * ey + hxy, a - b4 * ey * ey + hyy


class _EngageEval(NamedTuple):
    logv: FloatArray | None
    grad: FloatArray | None  # (M, 2)
    hess: FloatArray | None  # (M, 2, 2)
    fac: _Factors  # all p parts


def _engage_eval(
    r: FloatArray,
    parts: FloatArray,
    i: int,
    task: Task,
    law: LawParams,
    order: int,
    value: bool = True,
) -> _EngageEval:
    k = float(law.k2)  # type: ignore[arg-type]
    fac = _factors(r[:, 0], r[:, 1], parts, task.robot_part_contact)
    gam = fac.n2[i]
    gc = np.maximum(gam, GAMMA_FLOOR)
    walls = _walls(r[:, 0], r[:, 1], task.robot_radius, task) if law.workspace_boundary else None
    logv = k * np.log(gc) - _sum_log(fac) if value else None
    if logv is not None and walls is not None:
        logv = logv + walls.value
    if order == 0:
        return _EngageEval(logv, None, None, fac)
    ig = (gam > GAMMA_FLOOR) / gc  # 1/γ, 0 where γ is floored
    exi, eyi = fac.ex[i], fac.ey[i]
    a = 2.0 * k * ig
    ox, oy = _repulsion_grad(fac, walls)
    grad = np.empty((r.shape[0], 2))
    grad[:, 0] = a * exi + ox
    grad[:, 1] = a * eyi + oy
    if order == 1:
        return _EngageEval(logv, grad, None, fac)
    b4 = 4.0 * k * ig * ig
    hxx, hxy, hyy = _disk_hess(a, b4, exi, eyi, fac, walls)
    hess = np.empty((r.shape[0], 2, 2))
    hess[:, 0, 0] = hxx
    hess[:, 0, 1] = hess[:, 1, 0] = hxy
    hess[:, 1, 1] = hyy
    return _EngageEval(logv, grad, hess, fac)


def engage_log_potential(
    r: ArrayLike, parts: ArrayLike, i: int, task: Task, law: LawParams, order: int = 2
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Engage potential ``log φ_i`` of the robot centre, with gradient and Hessian.

    ``log φ_i = k2 log ||r − b_i||² − Σ_{j∈P} L(||r − b_j||² − c_rj²)`` (module docstring
    for ``L``, the log with its linear extension below the gap floor).

    Parameters
    ----------
    r : (M, 2) array_like
        Robot centres.
    parts : (p, 2) array_like
        Part centres ``b_j`` (estimates).
    i : int
        Target part.
    task : Task
        Supplies the contact distances (and the walls).
    law : LawParams
        Supplies ``k2`` and ``workspace_boundary`` (resolved for the task).
    order : {0, 1, 2}
        0: value only; 1: and the gradient; 2: and the Hessian.

    Returns
    -------
    logv : (M,) ndarray
    grad : (M, 2) ndarray or None
        ``∇_r log φ_i``.
    hess : (M, 2, 2) ndarray or None
        ``∇²_r log φ_i``.

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> task = make_task(1, noise="none")
    >>> law = LawParams.for_task(task, workspace_boundary=False)  # the seed's form
    >>> lv, g, _ = engage_log_potential([[3.0, 0.0]], [[0.0, 0.0]], 0, task, law, order=1)
    >>> round(float(lv[0]), 6), g.round(6).tolist()  # 2·log 9 − log 5; 4·3/9 − 2·3/5
    (2.785011, [[0.133333, 0.0]])
    """
    order = _order(order)
    rr = _points(r, 2, "r")
    b = _parts(parts, task)
    i = _index(i, task)
    law = _checked_law(law, task)
    logv, grad, hess = _in_chunks(lambda x: _engage_eval(x, b, i, task, law, order)[:3], rr)
    assert logv is not None
    return logv, grad, hess


class _MoveEval(NamedTuple):
    logv: FloatArray | None
    grad: FloatArray | None  # (M, 3)
    hess: FloatArray | None  # (M, 3, 3)
    fr: _Factors  # robot vs parts j ≠ i
    fq: _Factors  # carried part vs parts j ≠ i
    egx: FloatArray  # (M,) x of q − g_i
    egy: FloatArray
    cos: FloatArray  # (M,) cos θ
    sin: FloatArray


def _move_eval(
    pose: FloatArray,
    parts: FloatArray,
    i: int,
    d: float,
    task: Task,
    law: LawParams,
    order: int,
    value: bool = True,
) -> _MoveEval:
    k = float(law.k3)  # type: ignore[arg-type]
    others = _others(task.n_parts, i)
    bo = parts[others]
    x, y = pose[:, 0], pose[:, 1]
    ct, st = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    qx = x + d * ct
    qy = y + d * st
    goal = task.goals_array[i]
    egx, egy = qx - goal[0], qy - goal[1]
    gam = egx * egx + egy * egy + _move_offset(parts, i, task, law)
    gc = np.maximum(gam, GAMMA_FLOOR)
    fr = _factors(x, y, bo, task.robot_part_contact[others])
    fq = _factors(qx, qy, bo, task.part_part_contact[i, others])
    wr = wq = None
    if law.workspace_boundary:
        wr = _walls(x, y, task.robot_radius, task)
        wq = _walls(qx, qy, float(task.radii[i]), task)
    logv = k * np.log(gc) - _sum_log(fr) - _sum_log(fq) if value else None
    if logv is not None and wr is not None and wq is not None:
        logv = logv + wr.value + wq.value
    if order == 0:
        return _MoveEval(logv, None, None, fr, fq, egx, egy, ct, st)
    ig = (gam > GAMMA_FLOOR) / gc
    a = 2.0 * k * ig
    rx, ry = _repulsion_grad(fr, wr)
    qgx, qgy = _repulsion_grad(fq, wq)
    gqx = a * egx + qgx  # ∂/∂q of the q-terms
    gqy = a * egy + qgy
    grad = np.empty((pose.shape[0], 3))
    grad[:, 0] = gqx + rx
    grad[:, 1] = gqy + ry
    grad[:, 2] = d * (ct * gqy - st * gqx)  # ∂q/∂θ = d u'(θ)
    if order == 1:
        return _MoveEval(logv, grad, None, fr, fq, egx, egy, ct, st)
    b4 = 4.0 * k * ig * ig
    hqxx, hqxy, hqyy = _disk_hess(a, b4, egx, egy, fq, wq)
    rxx, rxy, ryy = _repulsion_hess(fr, wr)
    # H_q u'(θ), u' = (−sin θ, cos θ)
    hux = -st * hqxx + ct * hqxy
    huy = -st * hqxy + ct * hqyy
    hess = np.empty((pose.shape[0], 3, 3))
    hess[:, 0, 0] = hqxx + rxx
    hess[:, 0, 1] = hess[:, 1, 0] = hqxy + rxy
    hess[:, 1, 1] = hqyy + ryy
    hess[:, 0, 2] = hess[:, 2, 0] = d * hux
    hess[:, 1, 2] = hess[:, 2, 1] = d * huy
    # d² u'ᵀ H_q u' + G_q · ∂²q/∂θ², ∂²q/∂θ² = −d u(θ)
    hess[:, 2, 2] = d * d * (-st * hux + ct * huy) - d * (ct * gqx + st * gqy)
    return _MoveEval(logv, grad, hess, fr, fq, egx, egy, ct, st)


def move_log_potential(
    pose: ArrayLike,
    parts: ArrayLike,
    i: int,
    d: float,
    task: Task,
    law: LawParams,
    order: int = 2,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Move potential ``log ψ_i`` of the robot pose while it carries part ``i``.

    ``log ψ_i = k3 log γ − Σ_{j≠i} [L(β_rj(r)) + L(||q − b_j||² − c_ij²)]`` with
    ``q = r + d u(θ)`` and ``γ = ||q − g_i||² + C_i`` (module docstring). ``parts[i]`` is
    ignored: the carried part rides at ``q``.

    Parameters
    ----------
    pose : (M, 3) array_like
        Robot poses ``(x, y, θ)``.
    parts : (p, 2) array_like
        Part centres (estimates); row ``i`` is ignored.
    i : int
        Carried part.
    d : float
        Grasp distance ``||r − b_i||`` at the grasp (> 0).
    task : Task
        Supplies the goals and the contact distances (and the walls).
    law : LawParams
        Supplies ``k3``, ``move_gamma_offset`` and ``workspace_boundary`` (resolved for the
        task).
    order : {0, 1, 2}
        0: value only; 1: and the gradient; 2: and the Hessian.

    Returns
    -------
    logv : (M,) ndarray
    grad : (M, 3) ndarray or None
        ``∂ log ψ_i / ∂(x, y, θ)``.
    hess : (M, 3, 3) ndarray or None
        Second derivatives in ``(x, y, θ)``, including ``∂²q/∂θ² = −d u(θ)``.
    """
    order = _order(order)
    pp = _points(pose, 3, "pose")
    b = _parts(parts, task)
    i = _index(i, task)
    d = float(d)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"grasp distance d must be a finite float > 0, got {d!r}")
    law = _checked_law(law, task)
    logv, grad, hess = _in_chunks(lambda x: _move_eval(x, b, i, d, task, law, order)[:3], pp)
    assert logv is not None
    return logv, grad, hess


def global_log_potential(parts: ArrayLike, task: Task, law: LawParams) -> tuple[float, FloatArray]:
    """Global potential ``log ϕ`` of the part configuration and its per-part gradient blocks.

    ``log ϕ = k1 log Σ_i ||b_i − g_i||² − Σ_{i<j} L(||b_i − b_j||² − c_ij²)``.

    Parameters
    ----------
    parts : (p, 2) array_like
        Part centres (estimates).
    task : Task
        Supplies the goals and the contact distances.
    law : LawParams
        Supplies ``k1``.

    Returns
    -------
    logv : float
    blocks : (p, 2) ndarray
        ``blocks[i] = ∂ log ϕ / ∂b_i``.
    """
    b = _parts(parts, task)
    law = _checked_law(law, task)
    p = task.n_parts
    k = float(law.k1)
    e = b - task.goals_array
    gam = float(np.sum(e * e))
    gc = max(gam, GAMMA_FLOOR)
    ig = 1.0 / gc if gam > GAMMA_FLOOR else 0.0
    blocks = 2.0 * k * ig * e
    logv = k * float(np.log(gc))
    if p > 1:
        cij = task.part_part_contact
        dx = b[:, 0, None] - b[None, :, 0]
        dy = b[:, 1, None] - b[None, :, 1]
        beta = dx * dx + dy * dy - cij * cij
        bc = np.maximum(beta, obstacle_floor(cij))
        w = 1.0 / bc
        np.fill_diagonal(w, 0.0)
        iu = np.triu_indices(p, 1)
        logv -= float(np.sum(np.log(bc[iu]) + (beta[iu] - bc[iu]) * w[iu]))
        blocks[:, 0] -= 2.0 * np.sum(w * dx, axis=1)
        blocks[:, 1] -= 2.0 * np.sum(w * dy, axis=1)
    return logv, blocks


def unfinished_mask(parts: ArrayLike, task: Task) -> NDArray[np.bool_]:
    """``(p,)`` True for parts farther than ``task.goal_tol`` from their goals."""
    return ~at_goal(_parts(parts, task), task)


def next_part(
    parts: ArrayLike,
    task: Task,
    law: LawParams,
    exclude: Iterable[int] = (),
    candidates: Iterable[int] | None = None,
) -> int | None:
    """Next part to work on: ``h(b) = argmax_i ||∂ log ϕ / ∂b_i||`` (seed §2.3).

    Candidates are the parts not in ``exclude`` and, with ``law.h_skip_finished`` (the
    default), not within ``task.goal_tol`` of their goals (the literal argmax over
    all parts re-selects finished parts and livelocks). Ties go to the lowest index.

    Parameters
    ----------
    parts : (p, 2) array_like
        Part centres (estimates).
    task : Task
    law : LawParams
        Supplies ``k1`` (of ``log ϕ``) and ``h_skip_finished``.
    exclude : iterable of int
        Parts never to select (e.g. one that just stalled).
    candidates : iterable of int, optional
        The parts to choose among (then ``law.h_skip_finished`` is not applied: the caller
        has decided which parts are unfinished, e.g. from its belief); ``exclude`` still
        applies.

    Returns
    -------
    int or None
        The selected part, or None when no candidate is left.
    """
    b = _parts(parts, task)
    _, blocks = global_log_potential(b, task, law)
    norms = np.hypot(blocks[:, 0], blocks[:, 1])
    if candidates is not None:
        cand = np.zeros(task.n_parts, bool)
        for j in candidates:
            cand[_index(j, task)] = True
    elif law.h_skip_finished:
        cand = unfinished_mask(b, task)
    else:
        cand = np.ones(task.n_parts, bool)
    for j in exclude:
        cand[_index(j, task)] = False
    if not cand.any():
        return None
    return int(np.argmax(np.where(cand, norms, -np.inf)))
