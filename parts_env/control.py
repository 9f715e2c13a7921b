r"""The control law: one saturated log-gradient step, its Jacobian and the closed-loop map.

The controller, the particle filters' closed-loop motion model and the Cramér–Rao bounds
all use the functions of this module (docs/MODEL.md §2.6, §4.7, §6), so the three agree by
construction.

The law
-------
For the current :class:`Subtask` with potential ``Φ`` (engage: ``φ_i`` of the robot centre;
move: ``ψ_i`` of the pose, :mod:`parts_env.potentials`) the displacement per control step is
``Δ(x) = τ·u(x)``, the direction of ``−∇ log Φ`` with a capped norm::

    g = ∇ log Φ(x)                            (engage: ∂/∂(x, y); move: ∂/∂(x, y, s))
    S = min( κ·||g||,                          proportional zone (law.gain)
             τ·v_max,                          speed limit (task.step_length)
             f_c·clearance(x),                 clearance cap (law.clearance_fraction)
             f_g·||q − g_i|| )                 move only (law.goal_fraction)
    Δ = −S · g / ||g||                         (Δ = 0 where g = 0)

*Why saturate.* ``|∇φ|`` spans 10⁹–10¹⁹ over the workspace (docs/MODEL.md §2.6): any
fixed Euler step on ``φ`` jumps hundreds of units at some points and stalls at others. The
log-gradient has the same direction (``∇ log φ = ∇φ / φ``) and is well scaled (0.1–4 away
from contact), so only its norm needs shaping.

*Why the caps.* The speed cap is the robot's actuator limit. The clearance cap makes each
step shorter than the free distance around the robot (and around the carried part), so a
step can never jump into or through an obstacle: in engage the robot moves at most
``f_c·clearance``; in move the carried part moves at most
``||Δr|| + d|Δθ| ≤ √2·S ≤ √2 f_c·clearance < clearance`` for ``f_c < 1/√2``. The clearance is
floored at :data:`~parts_env.potentials.EPS_GAP`, so the step never becomes exactly 0 inside
an obstacle and ``−∇ log Φ`` (which keeps pointing outwards there) can get the robot out.

*Proportional zone.* Where ``κ||g||`` is the smallest cap the law is a plain Euler step
``Δ = −κ ∇ log Φ``, which vanishes smoothly at a minimum instead of chattering at constant
speed around it. In move, ``log γ`` is singular at the goal (``||g|| ≈ 2k3/||q − g_i||``), so
the proportional zone there is the goal cap: the carried part covers at most the fraction
``f_g`` of its remaining distance per step and converges geometrically.

*Where the map is not contracting.* Saturated at constant norm towards a point target the
law's ``I + ∂Δ/∂x`` has a cross-track eigenvalue ``1 − v/|e|`` that folds to 0 at ``|e| = v``
(the goal cap keeps a pure translation from it; the move law's rotation does not), and on
the engage stand-off ring the proportional branch is radially unstable when ``κλ > 2``, so
the law chatters across the ring (bounded by the clearance cap) with eigenvalues of modulus
well above 1. Bounds built on ``F̃`` must handle both, and the kinks at switching surfaces
(docs/MODEL.md §2.7, §6.3, with the measured eigenvalues).

Move in metric coordinates
--------------------------
The move pose space mixes units and radians; the law works in ``(x, y, s = d·θ)`` (``s`` is
the arc length the carried part sweeps), so ``g_s = g_θ / d``, the step norm is
``||(Δx, Δy, d·Δθ)||`` and ``Δθ = Δs / d``. Afterwards, if ``|Δθ| > τ·ω_max``, the whole step
is scaled by ``τ·ω_max / |Δθ|`` (direction kept).

Engage heading law
------------------
In engage the gripper turns towards the part:
``Δθ = clip(k_h · wrap(atan2(b_i − r) − θ), ±τ·ω_max)`` (``k_h`` = ``law.heading_gain``); the
potential does not depend on ``θ``, so nothing else enters ``Δθ``.

Jacobian
--------
:func:`nav_displacement_jacobian` differentiates whichever cap is active (``n = g/||g||``,
``P = I − nnᵀ``, ``H`` the Hessian of ``log Φ`` in the law's coordinates)::

    proportional      ∂Δ = −κ H
    other caps        ∂Δ = −n (∇S)ᵀ − (S/||g||) P H,
                      ∇S = 0 (speed), f_c ∇clearance, f_g ∇||q − g_i|| (goal)

then the turn-rate rescale ``Δ ← cΔ`` (``c = τω_max/|Δθ|``), whose derivative is
``c (I − Δ e_θᵀ/Δθ) ∂Δ``, and the heading law. The law is continuous but only piecewise
smooth: on the switching surfaces (two caps equal, two obstacles equally close, the heading
clip, the ``±π`` cut of ``wrap``) the Jacobian is one-sided.

Law parameters
--------------
The exponents, gains and options (``κ``, ``f_c``, ``f_g``, ``k_h``, the walls) are the
:class:`~parts_env.law.LawParams` passed beside the task (``LawParams.for_task(task)`` for
the defaults); the task supplies the geometry, the goals and the limits ``τ``, ``v_max``,
``ω_max``.
"""

from __future__ import annotations

import math
import sys
import typing
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from parts_env.geometry import wrap_angle, wrap_angle_scalar
from parts_env.law import LawParams
from parts_env.potentials import (
    EPS_GAP,
    GAMMA_FLOOR,
    WALL_NORMALS,
    _checked_law,
    _engage_eval,
    _in_chunks,
    _index,
    _move_eval,
    _move_offset,
    _others,
    _parts,
    _points,
    obstacle_floor,
    wall_gaps,
)
from parts_env.task import Task

__all__ = [
    "ACTION_TOLERANCE",
    "Subtask",
    "closed_loop_map",
    "displacement_to_action",
    "nav_displacement",
    "nav_displacement_jacobian",
]

FloatArray = NDArray[np.float64]

#: Largest round-off excess over ``[-1, 1]`` that :func:`displacement_to_action` clips.
ACTION_TOLERANCE: float = 1e-6
_TINY = 1e-300

# Indices of the caps in the stacked candidates (see _law).
_PROP, _SPEED, _CLEAR, _GOAL = 0, 1, 2, 3


@dataclass(frozen=True)
class Subtask:
    """The subtask the control law descends.

    Parameters
    ----------
    phase : {"engage", "move"}
        Engage: drive to part ``part``; move: carry it to its goal.
    part : int
        Target part index.
    grasp_distance : float or None
        ``d = ||r − b_i||`` at the grasp; required (> 0) in move, ignored in engage.
    """

    phase: Literal["engage", "move"]
    part: int
    grasp_distance: float | None = None

    def __post_init__(self) -> None:
        if self.phase not in ("engage", "move"):
            raise ValueError(f"phase must be 'engage' or 'move', got {self.phase!r}")
        if isinstance(self.part, bool) or not isinstance(self.part, (int, np.integer)):
            raise ValueError(f"part must be an int >= 0, got {self.part!r}")
        if self.part < 0:
            raise ValueError(f"part must be an int >= 0, got {self.part!r}")
        object.__setattr__(self, "part", int(self.part))
        d = self.grasp_distance
        if self.phase == "move":
            if d is None or not (math.isfinite(float(d)) and float(d) > 0):
                raise ValueError(
                    f"a move subtask needs grasp_distance = ||r - b_i|| at the grasp, a finite "
                    f"float > 0, got {d!r}"
                )
        if d is not None:
            object.__setattr__(self, "grasp_distance", float(d))


class _Law(NamedTuple):
    delta: FloatArray  # (M, 3)
    jac: FloatArray | None  # (M, 3, 3)


def _caps(task: Task, law: LawParams, ng: FloatArray) -> FloatArray:
    """The ``(4, M)`` step-length caps with the proportional (``gain ||g||``) and the speed
    (``task.step_length``) rows filled; the laws fill the clearance and goal rows."""
    caps = np.empty((4, ng.shape[0]))
    caps[_PROP] = law.gain * ng
    caps[_SPEED] = task.step_length
    return caps


def _step_against(
    s: FloatArray, ng: FloatArray, gx: FloatArray, gy: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The step of length ``s`` against the gradient: ``ngs = max(||g||, tiny)``,
    ``α = s / ngs`` and ``Δ`` ``(M, 3)`` with its planar part ``−α (gx, gy)`` (the heading
    component is the law's)."""
    ngs = np.maximum(ng, _TINY)
    alpha = s / ngs
    delta = np.empty((ng.shape[0], 3))
    delta[:, 0] = -alpha * gx
    delta[:, 1] = -alpha * gy
    return ngs, alpha, delta


def _step_jacobian(
    n: FloatArray,
    grad_s: FloatArray,
    alpha: FloatArray,
    h: FloatArray,
    active: NDArray[np.intp],
    gain: float,
) -> FloatArray:
    """``∂Δ/∂x`` of the saturated step ``Δ = −s n`` (``n = g/||g||``, ``s`` the active cap,
    ``α = s/||g||``) in the gradient's coordinates: ``−n ∇sᵀ − α (I − n nᵀ) H``, and
    ``−gain H`` where the proportional cap ``s = gain ||g||`` is active.

    Parameters
    ----------
    n : (M, k) ndarray
        The gradient's direction.
    grad_s : (M, k) ndarray
        ``∇s`` of the active cap (zero for the speed cap).
    alpha : (M,) ndarray
    h : (M, k, k) ndarray
        The Hessian of the log-potential.
    active : (M,) int ndarray
        The active cap (``_PROP``, ``_SPEED``, ``_CLEAR``, ``_GOAL``).
    gain : float
        ``law.gain``.

    Returns
    -------
    (M, k, k) ndarray
    """
    proj = np.eye(n.shape[1]) - n[:, :, None] * n[:, None, :]
    jac = -n[:, :, None] * grad_s[:, None, :] - alpha[:, None, None] * (proj @ h)
    prop = active == _PROP
    jac[prop] = -gain * h[prop]
    return jac


def _engage_law(
    poses: FloatArray, parts: FloatArray, task: Task, law: LawParams, i: int, jac: bool
) -> _Law:
    m = poses.shape[0]
    r = poses[:, :2]
    ev = _engage_eval(r, parts, i, task, law, order=2 if jac else 1, value=False)
    assert ev.grad is not None
    gx, gy = ev.grad[:, 0], ev.grad[:, 1]
    ng = np.sqrt(gx * gx + gy * gy)
    p = task.n_parts
    gaps = np.sqrt(ev.fac.n2) - task.robot_part_contact[:, None]  # (p, M)
    if law.workspace_boundary:  # then the wall gaps, rows p..p+3
        gaps = np.concatenate([gaps, wall_gaps(r[:, 0], r[:, 1], task.robot_radius, task)])
    gmin = gaps.min(axis=0)
    caps = _caps(task, law, ng)
    caps[_CLEAR] = law.clearance_fraction * np.maximum(gmin, EPS_GAP)
    caps[_GOAL] = np.inf
    s = np.minimum(np.minimum(caps[_PROP], caps[_SPEED]), caps[_CLEAR])
    ngs, alpha, delta = _step_against(s, ng, gx, gy)
    turn = task.max_turn
    vx = parts[i, 0] - r[:, 0]
    vy = parts[i, 1] - r[:, 1]
    raw = law.heading_gain * wrap_angle(np.arctan2(vy, vx) - poses[:, 2])
    delta[:, 2] = np.clip(raw, -turn, turn)
    if not jac:
        return _Law(delta, None)

    assert ev.hess is not None
    h = ev.hess
    active = caps[:3].argmin(axis=0)
    n = ev.grad / ngs[:, None]
    grad_s = np.zeros((m, 2))
    jmin = gaps.argmin(axis=0)
    rows = np.arange(m)
    part = jmin < p
    jp = np.where(part, jmin, 0)
    ejx, ejy = ev.fac.ex[jp, rows], ev.fac.ey[jp, rows]
    dj = np.maximum(np.sqrt(ejx * ejx + ejy * ejy), _TINY)
    nx, ny = ejx / dj, ejy / dj  # ∇ of the gap to the nearest part
    if law.workspace_boundary:
        wall = np.where(part, 0, jmin - p)
        nx = np.where(part, nx, WALL_NORMALS[wall, 0])
        ny = np.where(part, ny, WALL_NORMALS[wall, 1])
    on = (active == _CLEAR) & (gmin > EPS_GAP)
    grad_s[on, 0] = law.clearance_fraction * nx[on]
    grad_s[on, 1] = law.clearance_fraction * ny[on]
    j2 = _step_jacobian(n, grad_s, alpha, h, active, law.gain)
    out = np.zeros((m, 3, 3))
    out[:, :2, :2] = j2
    free = np.abs(raw) < turn
    v2 = np.maximum(vx * vx + vy * vy, _TINY)
    hg = law.heading_gain
    out[:, 2, 0] = np.where(free, hg * vy / v2, 0.0)
    out[:, 2, 1] = np.where(free, -hg * vx / v2, 0.0)
    out[:, 2, 2] = np.where(free, -hg, 0.0)
    return _Law(delta, out)


def _move_law(
    poses: FloatArray,
    parts: FloatArray,
    task: Task,
    law: LawParams,
    i: int,
    d: float,
    jac: bool,
) -> _Law:
    ev = _move_eval(poses, parts, i, d, task, law, order=2 if jac else 1, value=False)
    assert ev.grad is not None
    gx, gy, gs = ev.grad[:, 0], ev.grad[:, 1], ev.grad[:, 2] / d
    ng = np.sqrt(gx * gx + gy * gy + gs * gs)
    dist = np.sqrt(ev.egx * ev.egx + ev.egy * ev.egy)
    caps = _caps(task, law, ng)
    caps[_GOAL] = law.goal_fraction * dist
    k = ev.fr.n2.shape[0]
    others = _others(task.n_parts, i)
    rows_list = []
    if k:
        rows_list += [
            np.sqrt(ev.fr.n2) - task.robot_part_contact[others, None],
            np.sqrt(ev.fq.n2) - task.part_part_contact[i, others, None],
        ]  # (2(p − 1), M): robot gaps, then carried-part gaps
    if law.workspace_boundary:  # then robot wall gaps (4), carried-part wall gaps (4)
        qx, qy = poses[:, 0] + d * ev.cos, poses[:, 1] + d * ev.sin
        rows_list += [
            wall_gaps(poses[:, 0], poses[:, 1], task.robot_radius, task),
            wall_gaps(qx, qy, float(task.radii[i]), task),
        ]
    if rows_list:
        gaps = np.concatenate(rows_list, axis=0)
        gmin = gaps.min(axis=0)
        caps[_CLEAR] = law.clearance_fraction * np.maximum(gmin, EPS_GAP)
    else:
        caps[_CLEAR] = np.inf
    s = np.minimum(np.minimum(caps[0], caps[1]), np.minimum(caps[2], caps[3]))
    ngs, alpha, delta = _step_against(s, ng, gx, gy)
    delta[:, 2] = -alpha * gs / d
    turn = task.max_turn
    adth = np.abs(delta[:, 2])
    over = adth > turn
    scale = turn / np.maximum(adth, turn)
    pre = delta.copy() if jac else delta
    delta = delta * scale[:, None]
    if not jac:
        return _Law(delta, None)
    step = _MoveStep(ev, gx, gy, gs, ngs, dist, caps, alpha, k, gaps if rows_list else None, pre)
    return _Law(delta, _move_jacobian(law, d, step, over, scale))


class _MoveStep(NamedTuple):
    """The move law's intermediate values at each pose, which its Jacobian reuses."""

    ev: Any  # the potential's evaluation (_move_eval, with the Hessian)
    gx: FloatArray  # (M,) gradient of log ψ in metric coordinates (x, y, s = dθ)
    gy: FloatArray
    gs: FloatArray
    ngs: FloatArray  # (M,) its norm, floored
    dist: FloatArray  # (M,) carried part to goal
    caps: FloatArray  # (4, M) the step-length caps
    alpha: FloatArray  # (M,) step length over gradient norm
    k: int  # obstacle parts
    gaps: FloatArray | None  # (2k + 8 or 2k, M) clearance gaps, or None without obstacles
    pre: FloatArray  # (M, 3) the step before the turn-rate rescale


def _move_jacobian(
    law: LawParams, d: float, st: _MoveStep, over: NDArray[np.bool_], scale: FloatArray
) -> FloatArray:
    """``∂Δ/∂x`` of the move law (module docstring, "Jacobian"), shape ``(M, 3, 3)``."""
    ev, gx, gy, gs, ngs, dist, caps, alpha, k = (
        st.ev, st.gx, st.gy, st.gs, st.ngs, st.dist, st.caps, st.alpha, st.k
    )  # fmt: skip
    m = gx.shape[0]
    pre = st.pre
    assert ev.hess is not None
    # Hessian in metric coordinates (x, y, s = dθ): D⁻¹ H D⁻¹, D = diag(1, 1, d).
    hm = ev.hess.copy()
    hm[:, :2, 2] /= d
    hm[:, 2, :2] /= d
    hm[:, 2, 2] /= d * d
    gm = np.stack([gx, gy, gs], axis=1)
    n = gm / ngs[:, None]
    active = caps.argmin(axis=0)
    grad_s = np.zeros((m, 3))
    rows = np.arange(m)
    ux, uy = -ev.sin, ev.cos  # u'(θ) = ∂q/∂s
    if st.gaps is not None:
        gaps = st.gaps
        jmin = gaps.argmin(axis=0)
        on = (active == _CLEAR) & (gaps.min(axis=0) > EPS_GAP)
        nx = np.zeros(m)
        ny = np.zeros(m)
        on_part = np.zeros(m, dtype=bool)  # the nearest obstacle is the carried part's
        if k:
            obst = jmin < 2 * k
            robot = jmin < k
            jj = np.where(robot, jmin, jmin - k) % k
            ex = np.where(robot, ev.fr.ex[jj, rows], ev.fq.ex[jj, rows])
            ey = np.where(robot, ev.fr.ey[jj, rows], ev.fq.ey[jj, rows])
            dj = np.maximum(np.sqrt(ex * ex + ey * ey), _TINY)
            nx = np.where(obst, ex / dj, 0.0)
            ny = np.where(obst, ey / dj, 0.0)
            on_part = obst & ~robot
        if law.workspace_boundary:
            w = jmin - 2 * k  # 0..3 robot walls, 4..7 carried-part walls
            is_wall = w >= 0
            wn = WALL_NORMALS[np.where(is_wall, w % 4, 0)]
            nx = np.where(is_wall, wn[:, 0], nx)
            ny = np.where(is_wall, wn[:, 1], ny)
            on_part = on_part | (w >= 4)
        fc = law.clearance_fraction
        grad_s[on, 0] = fc * nx[on]
        grad_s[on, 1] = fc * ny[on]
        carried = on & on_part
        grad_s[carried, 2] = fc * (nx * ux + ny * uy)[carried]
    goal = active == _GOAL
    dg = np.maximum(dist, _TINY)
    fg = law.goal_fraction
    grad_s[goal, 0] = fg * ev.egx[goal] / dg[goal]
    grad_s[goal, 1] = fg * ev.egy[goal] / dg[goal]
    grad_s[goal, 2] = fg * (ev.egx * ux + ev.egy * uy)[goal] / dg[goal]
    jm = _step_jacobian(n, grad_s, alpha, hm, active, law.gain)
    # Back to pose coordinates: ∂Δ/∂x = D⁻¹ Jm D.
    jm[:, 2, :] /= d
    jm[:, :, 2] *= d
    if np.any(over):
        jo = jm[over]
        po = pre[over]
        corr = jo - po[:, :, None] * (jo[:, 2, :] / po[:, 2, None])[:, None, :]
        jm[over] = scale[over, None, None] * corr
    return jm


def _law(
    poses: ArrayLike, parts: ArrayLike, task: Task, law: LawParams, subtask: Subtask, jac: bool
) -> _Law:
    x = _points(poses, 3, "poses")
    b = _parts(parts, task)
    i = _index(subtask.part, task)
    if subtask.phase == "engage":
        delta, jm = _in_chunks(lambda z: _engage_law(z, b, task, law, i, jac), x)
    else:
        d = subtask.grasp_distance
        assert d is not None
        delta, jm = _in_chunks(lambda z: _move_law(z, b, task, law, i, d, jac), x)
    assert delta is not None
    return _Law(delta, jm)


# --------------------------------------------------------------------------- compiled path
#: Batches up to this many poses run the displacement (no Jacobian) in one compiled numba
#: loop when numba is installed: at small M the numpy path is mostly the per-call overhead of
#: ~150 small array operations, and at large M the loop still beats numpy's blocked
#: evaluation (``benchmarks/bench_filters.py``, "numpy law" columns), so by default every
#: batch size uses it (one path for all M also keeps a batch bit-identical to its slices).
#: Set to 0 to always use numpy (the reference; the two agree to ~1e-15,
#: tests/test_perf_control.py).
NUMBA_MAX_M: int = sys.maxsize
_NUMBA: Any = None  # None: not tried yet; False: numba unavailable; else the two kernels


# wrap_angle of one float (numba compiles it into the scalar kernels below)
_wrap1 = wrap_angle_scalar


def _wall_push(x: float, y: float, wall: Any) -> tuple[float, float, float]:
    """The workspace boundary term at ``(x, y)`` for the walls ``wall`` = ``[x_min, x_max,
    y_min, y_max]`` (already moved in by the body's radius): what it adds to the gradient,
    ``(1/w₁ − 1/w₀, 1/w₃ − 1/w₂)`` with each gap floored at ``EPS_GAP``, and the smallest
    gap (for the clearance cap)."""
    w0 = x - wall[0]
    w1 = wall[1] - x
    w2 = y - wall[2]
    w3 = wall[3] - y
    return (
        1.0 / max(w1, EPS_GAP) - 1.0 / max(w0, EPS_GAP),
        1.0 / max(w3, EPS_GAP) - 1.0 / max(w2, EPS_GAP),
        min(w0, w1, w2, w3),
    )


def _offset(x: float, y: float, bx: float, by: float) -> tuple[float, float, float]:
    """``e = p − b`` and ``||e||²`` for the point ``p = (x, y)`` and a part centre ``b``."""
    ex = x - bx
    ey = y - by
    n2 = ex * ex
    n2 += ey * ey
    return ex, ey, n2


def _attract(
    gam: float, k: float, ex: float, ey: float, ox: float, oy: float
) -> tuple[float, float]:
    """The log-gradient ``(2k/γ) e + o``: the attractive factor ``γ^k``'s term (0 where ``γ``
    is at the floor :data:`GAMMA_FLOOR`) added to the repulsive part ``o``."""
    gc = max(gam, GAMMA_FLOOR)
    ig = (1.0 if gam > GAMMA_FLOOR else 0.0) / gc
    a = 2.0 * k * ig
    return a * ex + ox, a * ey + oy


def _engage_rows(poses: Any, parts: Any, c: Any, prm: Any, add: bool, out: Any) -> None:
    """:func:`_engage_law` (``jac=False``) one pose at a time; ``out = x + Δ`` if ``add``.

    ``c``: (2, p) contact distances and obstacle floors; ``prm``: the one-record array of an
    :class:`EngageKernelParams` (:func:`_record`), read by field name.
    """
    q = prm[0]
    i = q.part
    k, gain, speed, fc = q.k2, q.gain, q.step_length, q.clearance_fraction
    hg, turn = q.heading_gain, q.max_turn
    boundary = q.workspace_boundary
    wall = q.walls
    contact = c[0]
    floor = c[1]
    m = poses.shape[0]
    for r in range(m):
        x = poses[r, 0]
        y = poses[r, 1]
        th = poses[r, 2]
        ox, oy, gmin = _repulsion(x, y, parts, contact, floor, boundary, wall)
        exi, eyi, gam = _offset(x, y, parts[i, 0], parts[i, 1])
        gx, gy = _attract(gam, k, exi, eyi, ox, oy)
        ng = math.sqrt(gx * gx + gy * gy)
        s = min(min(gain * ng, speed), fc * max(gmin, EPS_GAP))
        alpha = s / max(ng, _TINY)
        vx = parts[i, 0] - x
        vy = parts[i, 1] - y
        raw = hg * _wrap1(math.atan2(vy, vx) - th)
        dth = min(max(raw, -turn), turn)
        if add:
            out[r, 0] = x + -alpha * gx
            out[r, 1] = y + -alpha * gy
            out[r, 2] = _wrap1(th + dth)
        else:
            out[r, 0] = -alpha * gx
            out[r, 1] = -alpha * gy
            out[r, 2] = dth


def _obstacle_sum(x: float, y: float, bo: Any, c: Any, floor: Any) -> tuple[float, float, float]:
    """``Σ_j w_j (p − b_j)`` with ``w_j = 1 / max(||p − b_j||² − c_j², floor_j)`` for a disk at
    ``p = (x, y)`` among the parts ``bo``, and its smallest gap ``min_j ||p − b_j|| − c_j``."""
    sx = 0.0
    sy = 0.0
    gmin = math.inf
    for j in range(bo.shape[0]):
        ex, ey, n2 = _offset(x, y, bo[j, 0], bo[j, 1])
        cj = c[j]
        w = 1.0 / max(n2 - cj * cj, floor[j])
        sx += w * ex
        sy += w * ey
        gmin = min(gmin, math.sqrt(n2) - cj)
    return sx, sy, gmin


def _repulsion(
    x: float, y: float, bo: Any, c: Any, floor: Any, boundary: bool, wall: Any
) -> tuple[float, float, float]:
    """The repulsive part of the log-gradient of a disk at ``(x, y)``: ``−2`` times
    :func:`_obstacle_sum` (the parts ``bo``), plus :func:`_wall_push` if ``boundary``; and the
    smallest gap to them (and to the walls)."""
    sx, sy, gmin = _obstacle_sum(x, y, bo, c, floor)
    gx = -2.0 * sx
    gy = -2.0 * sy
    if boundary:
        px, py, m = _wall_push(x, y, wall)
        gx = gx + px
        gy = gy + py
        gmin = min(gmin, m)
    return gx, gy, gmin


def _move_rows(poses: Any, bo: Any, c: Any, prm: Any, offset: float, add: bool, out: Any) -> None:
    """:func:`_move_law` (``jac=False``) one pose at a time; ``out = x + Δ`` if ``add``.

    ``bo``: (p − 1, 2) the other parts; ``c``: (4, p − 1) robot contacts and floors, carried
    part contacts and floors; ``prm``: the one-record array of a :class:`MoveKernelParams`
    (:func:`_record`), read by field name; ``offset``: the move ``γ``'s ``C_i``.
    """
    q = prm[0]
    goal_x, goal_y, d = q.goal_x, q.goal_y, q.grasp_distance
    k, gain, speed = q.k3, q.gain, q.step_length
    fc, fg, turn = q.clearance_fraction, q.goal_fraction, q.max_turn
    boundary = q.workspace_boundary
    wall_r = q.robot_walls
    wall_q = q.part_walls
    cr, fr, cq, fq = c[0], c[1], c[2], c[3]
    m = poses.shape[0]
    has_clear = bo.shape[0] > 0 or boundary
    for r in range(m):
        x = poses[r, 0]
        y = poses[r, 1]
        th = poses[r, 2]
        ct = math.cos(th)
        st = math.sin(th)
        qx = x + d * ct
        qy = y + d * st
        egx = qx - goal_x
        egy = qy - goal_y
        gam = egx * egx + egy * egy + offset
        rx, ry, gr = _repulsion(x, y, bo, cr, fr, boundary, wall_r)
        qgx, qgy, gq = _repulsion(qx, qy, bo, cq, fq, boundary, wall_q)
        gmin = min(gr, gq)
        gqx, gqy = _attract(gam, k, egx, egy, qgx, qgy)
        gx = gqx + rx
        gy = gqy + ry
        gs = d * (ct * gqy - st * gqx) / d
        ng = math.sqrt(gx * gx + gy * gy + gs * gs)
        dist = math.sqrt(egx * egx + egy * egy)
        clear = fc * max(gmin, EPS_GAP) if has_clear else math.inf
        s = min(min(gain * ng, speed), min(clear, fg * dist))
        alpha = s / max(ng, _TINY)
        dx = -alpha * gx
        dy = -alpha * gy
        dth = -alpha * gs / d
        scale = turn / max(abs(dth), turn)
        dx *= scale
        dy *= scale
        dth *= scale
        if add:
            out[r, 0] = x + dx
            out[r, 1] = y + dy
            out[r, 2] = _wrap1(th + dth)
        else:
            out[r, 0] = dx
            out[r, 1] = dy
            out[r, 2] = dth


def _numba_kernels() -> Any:
    """The compiled ``(_engage_rows, _move_rows)``, or None without numba (lazy: importing
    this module never imports numba; the first call compiles or loads numba's disk cache)."""
    global _NUMBA
    if _NUMBA is None:
        try:
            import numba
        except ImportError:
            _NUMBA = False
        else:
            jit = numba.njit(cache=True)
            global _wrap1, _wall_push, _offset, _attract, _obstacle_sum, _repulsion
            inline = numba.njit(cache=True, inline="always")
            _wrap1 = inline(_wrap1)
            _wall_push = inline(_wall_push)
            _offset = inline(_offset)
            _attract = inline(_attract)
            _obstacle_sum = inline(_obstacle_sum)
            _repulsion = inline(_repulsion)
            _NUMBA = (jit(_engage_rows), jit(_move_rows))
    return _NUMBA or None


Walls: TypeAlias = tuple[float, float, float, float]


class EngageKernelParams(NamedTuple):
    """The scalars of the engage kernel (:func:`_engage_rows`), by name (docs/MODEL.md §2.6).

    Built from the task and the law by :func:`_engage_params`; the kernel receives them as
    one numpy record (:func:`_record`) and reads each field by its name.
    """

    #: ``i``, the index of the part to engage.
    part: int
    #: ``k2``, the engage potential's exponent (``law.k2``, doubled by the escape rule).
    k2: float
    #: ``κ``, the proportional gain of ``u = sat(−κ ∇ log Φ)`` (``law.gain``).
    gain: float
    #: ``τ·v_max``, the speed cap per step (``task.step_length``).
    step_length: float
    #: ``f_c``, the clearance cap's fraction (``law.clearance_fraction``).
    clearance_fraction: float
    #: ``k_h``, the heading law's gain (``law.heading_gain``).
    heading_gain: float
    #: ``τ·ω_max``, the turn cap per step (``task.max_turn``).
    max_turn: float
    #: Whether the robot's four wall gaps enter ``β`` (``law.workspace_boundary``).
    workspace_boundary: bool
    #: ``(x_min, x_max, y_min, y_max)`` of the robot centre: ``task.workspace`` moved in by
    #: ``task.robot_radius``.
    walls: Walls


class MoveKernelParams(NamedTuple):
    """The scalars of the move kernel (:func:`_move_rows`), by name (docs/MODEL.md §2.6).

    Built from the task and the law by :func:`_move_params`; the kernel receives them as one
    numpy record (:func:`_record`) and reads each field by its name.
    """

    #: ``g_i``, the carried part's goal (``task.goals_array[i]``).
    goal_x: float
    goal_y: float
    #: ``d = ||r − b_i||`` at the grasp (``subtask.grasp_distance``).
    grasp_distance: float
    #: ``k3``, the move potential's exponent (``law.k3``, doubled by the escape rule).
    k3: float
    #: ``κ``, the proportional gain (``law.gain``).
    gain: float
    #: ``τ·v_max``, the speed cap per step (``task.step_length``).
    step_length: float
    #: ``f_c``, the clearance cap's fraction (``law.clearance_fraction``).
    clearance_fraction: float
    #: ``f_g``, the goal cap's fraction (``law.goal_fraction``).
    goal_fraction: float
    #: ``τ·ω_max``, the turn cap per step (``task.max_turn``).
    max_turn: float
    #: Whether the wall gaps of the robot and of the carried part enter ``β``
    #: (``law.workspace_boundary``).
    workspace_boundary: bool
    #: ``(x_min, x_max, y_min, y_max)`` of the robot centre (``task.workspace`` moved in by
    #: ``task.robot_radius``).
    robot_walls: Walls
    #: The same for the carried part's centre (moved in by ``task.radii[i]``).
    part_walls: Walls


#: numpy's type of each field type of the kernel parameters (:func:`_record_dtype`).
_FIELD_DTYPES: dict[Any, Any] = {int: np.int64, float: np.float64, bool: np.bool_}


def _record_dtype(cls: type) -> np.dtype[np.void]:
    """The numpy record type of the NamedTuple ``cls``: one field per field, of the same
    name (``int``: int64, ``float``: float64, ``bool``: bool, :data:`Walls`: four float64)."""
    fields: list[Any] = []
    for name, hint in typing.get_type_hints(cls).items():
        if hint == Walls:
            fields.append((name, np.float64, (4,)))
        else:
            fields.append((name, _FIELD_DTYPES[hint]))
    return np.dtype(fields)


#: The record type of each parameter set (:func:`_record_dtype`).
_RECORD_DTYPES: dict[type, np.dtype[np.void]] = {
    cls: _record_dtype(cls) for cls in (EngageKernelParams, MoveKernelParams)
}


def _record(params: EngageKernelParams | MoveKernelParams) -> NDArray[np.void]:
    """``params`` as a one-element numpy record array, the kernels' argument: numba reads its
    fields by name (``prm[0].gain``) and types it at each call ~0.2 µs slower than a plain
    float vector, where a (named) tuple argument costs ~2 µs; every value is stored exactly
    (float64, int64, bool)."""
    return np.array([tuple(params)], dtype=_RECORD_DTYPES[type(params)])


#: The kernels' constants of one (task, law, subtask): ``(consts, prm)``, the contact
#: distances and floors of :func:`_engage_params` or :func:`_move_params` and the
#: :func:`_record` of their :class:`EngageKernelParams` or :class:`MoveKernelParams`.
_Packed: TypeAlias = tuple[FloatArray, NDArray[np.void]]


def _walls_bounds(task: Task, radius: float) -> Walls:
    xmin, ymin, xmax, ymax = task.workspace
    return (xmin + radius, xmax - radius, ymin + radius, ymax - radius)


def _engage_params(task: Task, law: LawParams, i: int) -> tuple[FloatArray, EngageKernelParams]:
    """The engage kernel's contacts and floors ``(2, p)`` and its scalars, for part ``i``."""
    c = task.robot_part_contact
    consts = np.ascontiguousarray(np.stack([c, obstacle_floor(c)]), dtype=np.float64)
    assert law.k2 is not None  # resolved (_checked_law)
    params = EngageKernelParams(
        part=i,
        k2=float(law.k2),
        gain=law.gain,
        step_length=task.step_length,
        clearance_fraction=law.clearance_fraction,
        heading_gain=law.heading_gain,
        max_turn=task.max_turn,
        workspace_boundary=law.workspace_boundary,
        walls=_walls_bounds(task, task.robot_radius),
    )
    return consts, params


def _move_params(
    task: Task, law: LawParams, i: int, d: float
) -> tuple[FloatArray, MoveKernelParams]:
    """The move kernel's contacts and floors ``(4, p − 1)`` and its scalars, for carrying
    part ``i`` at grasp distance ``d``."""
    others = _others(task.n_parts, i)
    cr = task.robot_part_contact[others]
    cq = task.part_part_contact[i, others]
    consts = np.ascontiguousarray(
        np.stack([cr, obstacle_floor(cr), cq, obstacle_floor(cq)]), dtype=np.float64
    )
    goal = task.goals_array[i]
    assert law.k3 is not None  # resolved (_checked_law)
    params = MoveKernelParams(
        goal_x=float(goal[0]),
        goal_y=float(goal[1]),
        grasp_distance=float(d),
        k3=float(law.k3),
        gain=law.gain,
        step_length=task.step_length,
        clearance_fraction=law.clearance_fraction,
        goal_fraction=law.goal_fraction,
        max_turn=task.max_turn,
        workspace_boundary=law.workspace_boundary,
        robot_walls=_walls_bounds(task, task.robot_radius),
        part_walls=_walls_bounds(task, float(task.radii[i])),
    )
    return consts, params


def _kernel_params(
    task: Task, law: LawParams, subtask: Subtask
) -> tuple[FloatArray, EngageKernelParams | MoveKernelParams]:
    """The kernels' contacts and floors and named scalars for ``(task, law, subtask)``."""
    i = _index(subtask.part, task)
    if subtask.phase == "engage":
        return _engage_params(task, law, i)
    assert subtask.grasp_distance is not None
    return _move_params(task, law, i, subtask.grasp_distance)


#: Packed constants per ``(id(task), id(law), subtask)``; each entry holds its task and law,
#: so an id is never reused while its entry lives, and the hit is checked by identity
#: (hashing a Task field by field would cost more than the packing saves).
_PACKED: dict[tuple[int, int, Subtask], tuple[Task, LawParams, _Packed]] = {}
#: Entries before :data:`_PACKED` is cleared (one per grasp distance of each task and law).
_PACKED_MAX: int = 256
#: The last ``(task, law, subtask, packed)`` of :func:`_packed`: a controller or a filter
#: calls the law with the same three objects step after step, and checking them by identity
#: skips hashing the key (~0.3 µs of a ~3 µs call at M = 1).
_LAST: tuple[Any, ...] = (None, None, None, None)


def _packed(task: Task, law: LawParams, subtask: Subtask) -> _Packed:
    """The kernels' constants of ``(task, law, subtask)``, packed once (:data:`_PACKED`)."""
    global _LAST
    last = _LAST
    if last[0] is task and last[1] is law and last[2] is subtask:
        return last[3]
    key = (id(task), id(law), subtask)
    hit = _PACKED.get(key)
    if hit is not None and hit[0] is task and hit[1] is law:
        packed = hit[2]
    else:
        if len(_PACKED) >= _PACKED_MAX:  # keep the cache bounded
            _PACKED.clear()
        consts, params = _kernel_params(task, law, subtask)
        packed = (consts, _record(params))
        _PACKED[key] = (task, law, packed)
    _LAST = (task, law, subtask, packed)
    return packed


def _law_compiled(
    x: FloatArray, parts: ArrayLike, task: Task, law: LawParams, subtask: Subtask, add: bool
) -> FloatArray | None:
    """``Δ`` (or ``x + Δ`` wrapped, with ``add``) from the numba kernels; None when they do
    not apply (numba missing, or a batch longer than :data:`NUMBA_MAX_M`). The constants are
    packed once per (task, law, subtask) (:func:`_packed`)."""
    if x.shape[0] > NUMBA_MAX_M:
        return None
    kern = _numba_kernels()
    if kern is None:
        return None
    b = _parts(parts, task)
    if not b.flags.c_contiguous:
        b = np.ascontiguousarray(b)
    if not x.flags.c_contiguous:
        x = np.ascontiguousarray(x)
    out = np.empty((x.shape[0], 3))
    packed = _packed(task, law, subtask)
    if subtask.phase == "engage":
        kern[0](x, b, packed[0], packed[1], add, out)
        return out
    i = subtask.part
    bo = b[_others(task.n_parts, i)]
    kern[1](x, bo, packed[0], packed[1], _move_offset(b, i, task, law), add, out)
    return out


def nav_displacement(
    poses: ArrayLike, parts: ArrayLike, task: Task, law: LawParams, subtask: Subtask
) -> FloatArray:
    """Displacement per control step ``Δ = τ·u(x)`` of the saturated log-gradient law.

    Parameters
    ----------
    poses : (M, 3) array_like
        Robot poses ``(x, y, θ)`` (estimates or particles).
    parts : (p, 2) array_like
        Part centres (estimates); in move, row ``subtask.part`` is ignored.
    task : Task
    law : LawParams
        The law's exponents, gains and options, resolved for the task
        (``LawParams.for_task(task)``).
    subtask : Subtask

    Returns
    -------
    (M, 3) ndarray
        ``(Δx, Δy, Δθ)`` with ``||(Δx, Δy)|| ≤ task.step_length`` and
        ``|Δθ| ≤ τ · max_turn_rate``.
    """
    x = _points(poses, 3, "poses")
    law = _checked_law(law, task)
    fast = _law_compiled(x, parts, task, law, subtask, add=False)
    if fast is not None:
        return fast
    return _law(x, parts, task, law, subtask, jac=False).delta


def nav_displacement_jacobian(
    poses: ArrayLike, parts: ArrayLike, task: Task, law: LawParams, subtask: Subtask
) -> FloatArray:
    """Analytic Jacobian ``∂Δ/∂x`` of :func:`nav_displacement` (module docstring).

    The closed-loop map's Jacobian (the bounds' ``F̃``) is ``I + ∂Δ/∂x``.

    Returns
    -------
    (M, 3, 3) ndarray
        ``J[m, a, b] = ∂Δ_a / ∂x_b`` with rows and columns in ``(x, y, θ)`` order.
    """
    jac = _law(poses, parts, task, _checked_law(law, task), subtask, jac=True).jac
    assert jac is not None
    return jac


def closed_loop_map(
    poses: ArrayLike, parts: ArrayLike, task: Task, law: LawParams, subtask: Subtask
) -> FloatArray:
    """``f(x) = x + Δ(x)`` with the heading wrapped to ``(−π, π]``; ``(M, 3)``."""
    x = _points(poses, 3, "poses")
    law = _checked_law(law, task)
    fast = _law_compiled(x, parts, task, law, subtask, add=True)
    if fast is not None:
        return fast
    out = x + _law(x, parts, task, law, subtask, jac=False).delta
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def displacement_to_action(delta: ArrayLike, task: Task, grip: bool) -> NDArray[np.float32]:
    """Turn one displacement ``(Δx, Δy, Δθ)`` into the env's action ``(vx, vy, ω, grip)``.

    ``(vx, vy) = Δxy / (τ·max_speed)``, ``ω = Δθ / (τ·max_turn_rate)``, ``grip = ±1``. A
    displacement from :func:`nav_displacement` lies inside the action box (and the planar
    part inside the unit disk) up to round-off; excesses up to :data:`ACTION_TOLERANCE` are
    clipped, larger ones raise.

    Parameters
    ----------
    delta : (3,) array_like
    task : Task
    grip : bool
        Gripper closed (+1) or open (−1).

    Returns
    -------
    (4,) float32 ndarray

    Raises
    ------
    ValueError
        If ``delta`` has the wrong shape, is not finite, or exceeds the limits by more than
        round-off.

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> task = make_task(2, noise="none")
    >>> displacement_to_action([0.3, 0.0, -0.15], task, grip=True).tolist()
    [0.5, 0.0, -0.5, 1.0]
    """
    # Python floats: the same IEEE divisions, hypot and comparisons as on numpy's float64
    # scalars, without a small array per operation
    dl = np.asarray(delta, dtype=float)
    if dl.shape != (3,):
        raise ValueError(f"delta must be a finite (3,) array (dx, dy, dtheta), got {dl!r}")
    d0, d1, d2 = dl.tolist()
    if not (math.isfinite(d0) and math.isfinite(d1) and math.isfinite(d2)):
        raise ValueError(f"delta must be a finite (3,) array (dx, dy, dtheta), got {dl!r}")
    step, turn = float(task.step_length), float(task.max_turn)
    a0, a1, a2 = d0 / step, d1 / step, d2 / turn
    planar = math.hypot(a0, a1)
    excess = max(planar, abs(a2)) - 1.0
    if excess > ACTION_TOLERANCE:
        raise ValueError(
            f"displacement {dl.tolist()} exceeds the step limits (step_length "
            f"{task.step_length}, turn {task.max_turn} rad) by a factor "
            f"{1.0 + excess:.6g}; only nav_displacement outputs (or smaller) are valid"
        )
    if planar > 1.0:
        a0, a1 = a0 / planar, a1 / planar
    a2 = min(max(a2, -1.0), 1.0)
    # the clip to [-1, 1] before the cast to float32 rather than after: the cast rounds
    # monotonically and ±1 are float32s, so it commutes with the clip (bounds ±1, finite
    # values: no NaN or signed-zero case)
    a0 = min(max(a0, -1.0), 1.0)
    a1 = min(max(a1, -1.0), 1.0)
    return np.array((a0, a1, a2, 1.0 if grip else -1.0), dtype=np.float32)
