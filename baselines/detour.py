"""Grid paths round the spurious minima of the navigation potentials (the controller's detour).

The potentials of docs/MODEL.md §2 are navigation functions only for large enough exponents
and clearance; with the clearance cap and the exponents the controller runs, a robot (or a
carried part) can settle behind a cluster of placed parts, where the escape rule's boosted
exponents and straight steps do not always get it out. :class:`~baselines.nav.
NavigationController` (``detour=True``) then plans a path on a grid of the free space, by a
wavefront (Dijkstra by repeated relaxation) over the cells, and follows it in straight steps:

* :func:`plan_engage` plans the robot's centre (a disk of ``robot_radius``) from where it is
  to a cell within :data:`REACH_GAP` of contact with the part to engage;
* :func:`plan_move` plans the carried part's centre and the gripper's direction ``ψ`` (the
  robot at ``q − d u(ψ)``, ``d`` the grasp distance), a rigid pair, to the part's goal.

A cell is free when every disk keeps ``clearance`` from the other parts and the walls (on the
estimate); its cost grows as the clearance shrinks, so paths keep away from obstacles where
they can. No path (the goal pocketed, or the start cut off) gives ``None``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from parts_env.task import Task

__all__ = [
    "DETOUR_CLEARANCES",
    "ENGAGE_RESOLUTION",
    "N_HEADINGS",
    "REACH_GAP",
    "RESOLUTION",
    "plan_engage",
    "plan_move",
]

#: Grid spacing of the planner (length units; a step is ``task.step_length`` = 0.6).
RESOLUTION = 0.5
#: Directions ``ψ`` of the gripper on the move planner's grid (15° apart).
N_HEADINGS = 24
#: Grid spacing of the engage planner (the robot's centre only: a finer grid is cheap).
ENGAGE_RESOLUTION = 0.25
#: Least gaps from a planned disk to every obstacle and wall, tried in turn.
DETOUR_CLEARANCES = (0.15, 0.05)
#: The engage path ends within this gap of contact with the part.
REACH_GAP = 1.0
#: The cost of a cell is ``1 + PROXIMITY_WEIGHT / max(gap, 0.05)`` per unit of length.
PROXIMITY_WEIGHT = 0.5

FloatArray = NDArray[np.float64]
#: Grid moves ``(offset in cells, length)``.
Moves = list[tuple[tuple[int, ...], float]]
_STEPS_2D = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]


def _axes(task: Task, resolution: float) -> tuple[FloatArray, FloatArray]:
    """Cell centres along x and y of the workspace."""
    x0, y0, x1, y1 = task.workspace
    nx = max(math.floor((x1 - x0) / resolution), 1)
    ny = max(math.floor((y1 - y0) / resolution), 1)
    xs = x0 + resolution * (np.arange(nx, dtype=np.float64) + 0.5)
    ys = y0 + resolution * (np.arange(ny, dtype=np.float64) + 0.5)
    return np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)


def _gaps(
    px: FloatArray,
    py: FloatArray,
    radius: float,
    centres: FloatArray,
    radii: FloatArray,
    task: Task,
) -> FloatArray:
    """Smallest gap from a disk of ``radius`` at ``(px, py)`` (any shape) to the disks
    ``(centres, radii)`` and to the walls."""
    x0, y0, x1, y1 = task.workspace
    out = np.minimum.reduce([px - x0, x1 - px, py - y0, y1 - py]) - radius
    for (cx, cy), rj in zip(centres, radii, strict=True):
        out = np.minimum(out, np.hypot(px - cx, py - cy) - radius - rj)
    return np.asarray(out, dtype=float)


def _cost(gap: FloatArray, clearance: FloatArray | float) -> FloatArray:
    """Cost per unit length of each cell (``inf`` where the gap is below ``clearance``)."""
    cost = 1.0 + PROXIMITY_WEIGHT / np.maximum(gap, 0.05)
    return np.where(gap >= clearance, cost, np.inf)


def _shifted(field: FloatArray, offset: tuple[int, ...], periodic: int | None) -> FloatArray:
    """``out[x] = field[x + offset]``: ``inf`` past the grid's edges, wrapped along the
    axis ``periodic``."""
    out = field
    for axis, k in enumerate(offset):
        if k == 0:
            continue
        out = np.roll(out, -k, axis=axis)
        if axis != periodic:
            edge = [slice(None)] * field.ndim
            edge[axis] = slice(-k, None) if k > 0 else slice(None, -k)
            out[tuple(edge)] = np.inf
    return out


def _distance_field(
    cost: FloatArray,
    goal: NDArray[np.bool_],
    moves: Moves,
    periodic: int | None = None,
) -> FloatArray:
    """Cost-to-go from every cell to ``goal`` over the moves ``(offset, length)`` (a move's
    cost is its length times the cost of the cell it leaves), by relaxation to convergence."""
    dist = np.where(goal & np.isfinite(cost), 0.0, np.inf)
    for _ in range(cost.size):
        before = dist.copy()
        for offset, length in moves:
            np.minimum(dist, _shifted(dist, offset, periodic) + length * cost, out=dist)
        if np.array_equal(before, dist):
            break
    return dist


def _descend(
    dist: FloatArray,
    start: tuple[int, ...],
    moves: Moves,
    periodic: int | None = None,
) -> list[tuple[int, ...]] | None:
    """The cells from ``start`` down the cost-to-go ``dist`` to a goal cell (None when
    ``start`` cannot reach one)."""
    if not math.isfinite(dist[start]):
        return None
    path = [start]
    here = start
    for _ in range(dist.size):
        if dist[here] == 0.0:
            return path
        best, best_d = here, dist[here]
        for offset, _length in moves:
            cell = _neighbour(here, offset, dist.shape, periodic)
            if cell is not None and dist[cell] < best_d:
                best, best_d = cell, dist[cell]
        if best == here:
            return None
        here = best
        path.append(here)
    return None


def _start_cell(
    dist: FloatArray,
    near: tuple[int, ...],
    scales: tuple[float, ...],
    periodic: int | None = None,
    spread: int = 2,
) -> tuple[int, ...] | None:
    """The cell with a finite cost-to-go nearest to ``near`` (offsets along each axis weighed
    by ``scales``; ties to the least cost-to-go), within ``spread`` cells along every axis."""
    best: tuple[int, ...] | None = None
    best_key = (math.inf, math.inf)
    for off in np.ndindex(*(2 * spread + 1,) * dist.ndim):
        cell = _neighbour(near, tuple(o - spread for o in off), dist.shape, periodic)
        if cell is None:
            continue
        d = float(dist[cell])
        length = math.hypot(*(s * (o - spread) for s, o in zip(scales, off, strict=True)))
        if math.isfinite(d) and (length, d) < best_key:
            best, best_key = cell, (length, d)
    return best


def _neighbour(
    cell: tuple[int, ...], offset: tuple[int, ...], shape: tuple[int, ...], periodic: int | None
) -> tuple[int, ...] | None:
    """``cell + offset`` on a grid of ``shape`` (wrapped along axis ``periodic``), or None
    when it leaves the grid along another axis."""
    out = []
    for axis, (c, o) in enumerate(zip(cell, offset, strict=True)):
        n = c + o
        if axis == periodic:
            n %= shape[axis]
        elif not 0 <= n < shape[axis]:
            return None
        out.append(n)
    return tuple(out)


def _near(
    shape: tuple[int, ...], cell: tuple[int, ...], spread: int, periodic: int | None
) -> NDArray[np.bool_]:
    """Cells within ``spread`` of ``cell`` along every axis (wrapped along ``periodic``)."""
    out = np.ones(shape, bool)
    for axis, c in enumerate(cell):
        idx = np.arange(shape[axis])
        off = np.abs(idx - c)
        if axis == periodic:
            off = np.minimum(off, shape[axis] - off)
        keep = off <= spread
        out &= keep.reshape([-1 if a == axis else 1 for a in range(len(shape))])
    return out


def _index(xs: FloatArray, v: float) -> int:
    return int(np.clip(np.argmin(np.abs(xs - v)), 0, len(xs) - 1))


def _plan(
    gap: FloatArray,
    goal: NDArray[np.bool_],
    moves: Moves,
    start: tuple[int, ...],
    scales: tuple[float, ...],
    *,
    gap_now: float,
    clearances: tuple[float, ...],
    periodic: int | None = None,
) -> list[tuple[int, ...]] | None:
    """The cells of a least-cost path from ``start`` to ``goal``, trying each clearance in
    turn; next to the start (a wedged robot) the gap need only be half of ``gap_now``."""
    near = _near(gap.shape, start, 2, periodic)
    for clearance in clearances:
        floor = np.where(near, min(clearance, 0.5 * max(gap_now, 0.0)), clearance)
        dist = _distance_field(_cost(gap, floor), goal, moves, periodic)
        cell = _start_cell(dist, start, scales, periodic)
        cells = None if cell is None else _descend(dist, cell, moves, periodic)
        if cells is not None:
            return cells
    return None


def plan_engage(
    robot: FloatArray,
    parts: FloatArray,
    task: Task,
    i: int,
    *,
    resolution: float = ENGAGE_RESOLUTION,
    clearances: tuple[float, ...] = DETOUR_CLEARANCES,
) -> FloatArray | None:
    """A path of the robot's centre from ``robot`` to within :data:`REACH_GAP` of contact
    with part ``i``, clear of every part and wall.

    Parameters
    ----------
    robot : (2,) ndarray
        The robot's centre (estimate).
    parts : (p, 2) ndarray
        The parts' centres (estimates).
    task : Task
    i : int
        The part to engage.
    resolution : float
        Grid spacing.
    clearances : tuple of float
        Least gaps to try, in turn.

    Returns
    -------
    (n, 2) ndarray or None
        Waypoints (cell centres, the first near ``robot``), or None when there is no path.
    """
    xs, ys = _axes(task, resolution)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    radius, radii = task.robot_radius, task.radii
    gap = _gaps(gx, gy, radius, parts, radii, task)
    now = float(_gaps(np.asarray(robot[0]), np.asarray(robot[1]), radius, parts, radii, task))
    reach = np.hypot(gx - parts[i, 0], gy - parts[i, 1]) - float(task.robot_part_contact[i])
    moves: Moves = [(s, resolution * math.hypot(*s)) for s in _STEPS_2D]
    start = (_index(xs, robot[0]), _index(ys, robot[1]))
    scales = (resolution, resolution)
    goal = reach <= REACH_GAP
    cells = _plan(gap, goal, moves, start, scales, gap_now=now, clearances=clearances)
    if cells is None:
        return None
    return np.array([[xs[a], ys[b]] for a, b in cells])


def plan_move(
    gripper: FloatArray,
    grasp_distance: float,
    parts: FloatArray,
    task: Task,
    i: int,
    *,
    resolution: float = RESOLUTION,
    n_headings: int = N_HEADINGS,
    clearances: tuple[float, ...] = DETOUR_CLEARANCES,
) -> FloatArray | None:
    """A path of the gripper pose carrying part ``i`` (held at ``grasp_distance`` along the
    gripper's direction) to the part's goal, robot and part clear of the other parts and the
    walls.

    Parameters
    ----------
    gripper : (3,) ndarray
        The gripper-frame pose ``(x, y, ψ)``: the robot's centre and the direction from it
        to the carried part's centre.
    grasp_distance : float
        ``d``: the carried part is at ``(x, y) + d u(ψ)``.
    parts : (p, 2) ndarray
        The parts' centres (estimates).
    task : Task
    i : int
        The carried part.
    resolution, n_headings : float, int
        Grid spacing of the part's centre, and number of directions.
    clearances : tuple of float
        Least gaps to try, in turn.

    Returns
    -------
    (n, 3) ndarray or None
        Gripper poses ``(x, y, ψ)`` (the first near ``gripper``, the last with the part on
        a cell within ``resolution`` of its goal), or None when there is no path.
    """
    d = float(grasp_distance)
    xs, ys = _axes(task, resolution)
    psi = 2 * math.pi * np.arange(n_headings) / n_headings
    others = np.array([j for j in range(task.n_parts) if j != i], dtype=int)
    centres, radii = parts[others], task.radii[others]

    def gaps(qx: FloatArray, qy: FloatArray, heading: FloatArray) -> FloatArray:
        part = _gaps(qx, qy, float(task.radii[i]), centres, radii, task)
        rx, ry = qx - d * np.cos(heading), qy - d * np.sin(heading)
        return np.minimum(part, _gaps(rx, ry, task.robot_radius, centres, radii, task))

    qx, qy = np.meshgrid(xs, ys, indexing="ij")
    gap = gaps(qx[..., None], qy[..., None], psi)
    q = gripper[:2] + d * np.array([math.cos(gripper[2]), math.sin(gripper[2])])
    now = float(gaps(np.asarray(q[0]), np.asarray(q[1]), np.asarray(gripper[2])))
    goal = task.goals_array[i]
    near_goal = np.hypot(qx - goal[0], qy - goal[1]) <= resolution
    turn = d * 2 * math.pi / n_headings
    moves: Moves = [((*s, 0), resolution * math.hypot(*s)) for s in _STEPS_2D]
    moves += [((0, 0, 1), turn), ((0, 0, -1), turn)]
    k = round(float(gripper[2]) / (2 * math.pi) * n_headings) % n_headings
    start = (_index(xs, q[0]), _index(ys, q[1]), k)
    cells = _plan(
        gap, np.broadcast_to(near_goal[..., None], gap.shape), moves, start,
        (resolution, resolution, turn), gap_now=now, clearances=clearances, periodic=2,
    )  # fmt: skip
    if cells is None:
        return None
    out = np.array([[xs[a], ys[b], psi[c]] for a, b, c in cells])
    out[:, 0] -= d * np.cos(out[:, 2])
    out[:, 1] -= d * np.sin(out[:, 2])
    return out
