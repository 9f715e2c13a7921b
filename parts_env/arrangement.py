"""Arrangements: task difficulty (seed §5) and the seeded layout generator.

The difficulty of a goal set is ``100·C(p,2) / ln β_g`` with
``β_g = Π_{i<j} (||g_i − g_j||² − (ρ_i + ρ_j)²)`` (natural log; docs/MODEL.md §1.2). It is a
per-pair mean, so comparable across ``p``. Scaling the goals about their centroid by ``s``
makes ``ln β_g(s) = Σ ln(s² d_ij² − c_ij²)`` strictly increasing, so the generator draws a
random goal *shape*, solves ``ln β_g(s) = 100·C(p,2)/D`` for ``s`` by bisection (to machine
precision, far inside the ±0.05 tolerance), and accepts the shape if the scaled goals keep a
minimum gap and fit in the central part of the workspace.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = [
    "MAX_TARGETED_PARTS",
    "Layout",
    "LayoutSettings",
    "difficulty",
    "difficulty_range",
    "sample_goals",
    "sample_layout",
    "validate_layout",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LayoutSettings:
    """Clearances used by the generator (workspace units).

    Attributes
    ----------
    min_goal_gap : float
        Minimum gap between two goal disks.
    goal_region : float
        Goals lie within this fraction of the workspace, centred (0.8: the central 80 %).
    part_gap : float
        Minimum gap between two initial part disks, and between a part and any goal disk.
    wall_gap : float
        Minimum gap between an initial part and the wall (room for the robot to pass).
    robot_gap : float
        Minimum gap between the initial robot and any part or wall.
    max_tries : int
        Rejection-sampling attempts before giving up with a ``ValueError``.
    """

    min_goal_gap: float = 0.5
    goal_region: float = 0.8
    part_gap: float = 0.5
    wall_gap: float = 2.5
    robot_gap: float = 0.5
    max_tries: int = 2000


DEFAULT_SETTINGS = LayoutSettings()
#: Failed goal draws after which :func:`sample_goals` checks that the target is reachable.
EARLY_CHECK = 100
#: Most parts for which :func:`sample_goals` draws goals that hit a difficulty target. Goal
#: shapes are rejection-sampled (no pair much closer than typical); the acceptance rate
#: falls about tenfold per extra part (0.16 at p = 6, 2.5e-4 at p = 11), so p = 12 takes
#: seconds and p = 13 would take hours. Beyond it, pass fixed goals or ``difficulty=None``.
MAX_TARGETED_PARTS = 12
#: Draws after which :func:`_random_shape` gives up (a safety net below the limit above).
MAX_SHAPE_DRAWS = 2_000_000


@dataclass(frozen=True, eq=False)
class Layout:
    """One arrangement: the robot pose, the initial part centres and the goals.

    Attributes
    ----------
    robot : (3,) ndarray
        ``[x, y, θ]``.
    parts : (p, 2) ndarray
        Initial part centres.
    goals : (p, 2) ndarray
        Goal centres, same order.
    """

    robot: FloatArray
    parts: FloatArray
    goals: FloatArray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (lists), accepted back by :func:`validate_layout`."""
        return {
            "robot": self.robot.tolist(),
            "parts": self.parts.tolist(),
            "goals": self.goals.tolist(),
        }


def _pair_terms(goals: FloatArray, radii: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Squared centre distances and squared contact distances over pairs i < j."""
    iu, ju = np.triu_indices(len(goals), k=1)
    d2 = np.sum((goals[iu] - goals[ju]) ** 2, axis=1)
    c2 = (radii[iu] + radii[ju]) ** 2
    return d2, c2


def difficulty(goals: ArrayLike, radii: ArrayLike) -> float | None:
    """Task difficulty of a goal set (seed §5, plus reading; natural log).

    Parameters
    ----------
    goals : (p, 2) array_like
        Goal centres.
    radii : (p,) array_like
        Part radii.

    Returns
    -------
    float or None
        ``100·C(p,2)/ln β_g``; ``None`` for one part (undefined); ``inf`` when some pair of
        goal disks overlaps or ``ln β_g <= 0`` (packed tighter than the formula can rate).

    Examples
    --------
    >>> round(difficulty([[0.0, 0.0], [7.1, 0.0]], [1.0, 1.0]), 2)  # 100 / ln(7.1² − 2²)
    26.06
    """
    g = np.asarray(goals, dtype=float)
    r = np.broadcast_to(np.asarray(radii, dtype=float), (len(g),))
    if len(g) < 2:
        return None
    d2, c2 = _pair_terms(g, r)
    t = d2 - c2
    if np.any(t <= 0):
        return math.inf
    log_beta = float(np.sum(np.log(t)))
    if log_beta <= 0:
        return math.inf
    return 100.0 * len(t) / log_beta


def _scale_for(shape: FloatArray, radii: FloatArray, target: float) -> float | None:
    """Scale ``s`` such that ``difficulty(s · shape) == target``; None if unreachable."""
    d2, c2 = _pair_terms(shape, radii)
    need = 100.0 * len(d2) / target  # required ln β
    d = np.sqrt(d2)
    lo = float(np.max(np.sqrt(c2) / d)) * (1 + 1e-12)
    hi = max(lo * 2.0, 1.0)

    def g(s: float) -> float:
        t = s * s * d2 - c2
        return float(np.sum(np.log(np.maximum(t, 1e-300)))) - need

    while g(hi) < 0:
        hi *= 2.0
        if hi > 1e6:
            return None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid) < 0:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return hi


def _random_shape(p: int, rng: np.random.Generator) -> FloatArray:
    """``p`` points in the unit disk, centred, with no pair much closer than typical.

    Raises
    ------
    ValueError
        After :data:`MAX_SHAPE_DRAWS` rejected draws.
    """
    for _ in range(MAX_SHAPE_DRAWS):
        rad = np.sqrt(rng.random(p))
        ang = rng.random(p) * 2 * np.pi
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        pts -= pts.mean(axis=0)
        if p < 3:
            return pts
        d = np.sqrt(_pair_terms(pts, np.zeros(p))[0])
        if d.min() >= 0.4 * np.median(d):
            return pts
    raise ValueError(
        f"no goal shape for n_parts={p} passed the spacing test in {MAX_SHAPE_DRAWS} draws; "
        "pass fixed goals (goals=...)"
    )


def _goal_box(task: Task, settings: LayoutSettings) -> tuple[FloatArray, FloatArray]:
    xmin, ymin, xmax, ymax = task.workspace
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    hx, hy = 0.5 * settings.goal_region * (xmax - xmin), 0.5 * settings.goal_region * (ymax - ymin)
    return np.array([cx - hx, cy - hy]), np.array([cx + hx, cy + hy])


def _goals_fit(goals: FloatArray, task: Task, settings: LayoutSettings) -> bool:
    lo, hi = _goal_box(task, settings)
    r = task.radii[:, None]
    if np.any(goals - r < lo) or np.any(goals + r > hi):
        return False
    d2, c2 = _pair_terms(goals, task.radii)
    return bool(np.all(np.sqrt(d2) - np.sqrt(c2) >= settings.min_goal_gap))


def sample_goals(
    task: Task, rng: np.random.Generator, settings: LayoutSettings = DEFAULT_SETTINGS
) -> FloatArray:
    """Draw goals that hit ``task.difficulty`` (free goals when it is None).

    Parameters
    ----------
    task : Task
        Supplies ``n_parts``, radii, workspace and the difficulty target.
    rng : numpy.random.Generator
        The layout stream.
    settings : LayoutSettings
        Clearances.

    Returns
    -------
    (p, 2) ndarray
        Goal centres; their centroid is the workspace centre up to a small jitter.

    Raises
    ------
    ValueError
        If the target cannot be reached for this ``p`` and workspace (the message gives the
        reachable range estimated by :func:`difficulty_range`), or ``p`` exceeds
        :data:`MAX_TARGETED_PARTS`.
    """
    p = task.n_parts
    lo, hi = _goal_box(task, settings)
    centre = 0.5 * (lo + hi)
    target = task.difficulty
    if target is not None and p > MAX_TARGETED_PARTS:
        raise ValueError(
            f"goals that hit a difficulty target can be drawn for at most "
            f"{MAX_TARGETED_PARTS} parts (MAX_TARGETED_PARTS), got n_parts={p}; pass fixed "
            "goals for more parts (PartsRearrangeEnv(n_parts=p, goals=...) or Task(goals=...))"
        )
    for attempt in range(settings.max_tries):
        if target is not None and attempt == EARLY_CHECK:
            # many misses: give up early if the target lies outside the reachable range
            lo_d, hi_d = difficulty_range(task, settings, n_shapes=60)
            if not lo_d <= target <= hi_d:
                break
        if target is None:
            # free goals: uniform in the goal region with the minimum gap
            margin = task.radii[:, None]
            goals = lo + margin + rng.random((p, 2)) * (hi - lo - 2 * margin)
            if p == 1 or _goals_fit(goals, task, settings):
                return goals
            continue
        shape = _random_shape(p, rng)
        s = _scale_for(shape, task.radii, target)
        if s is None:
            continue
        jitter = (rng.random(2) - 0.5) * 0.1 * (hi - lo)
        goals = centre + jitter + s * shape
        if _goals_fit(goals, task, settings):
            return goals
    lo_d, hi_d = difficulty_range(task, settings)
    raise ValueError(
        f"difficulty {target} cannot be reached for n_parts={p} in workspace {task.workspace} "
        f"(min goal gap {settings.min_goal_gap}, goals in the central "
        f"{settings.goal_region:.0%}); reachable range is about [{lo_d:.1f}, {hi_d:.1f}]. "
        "Use a value in that range or a larger workspace."
    )


def difficulty_range(
    task: Task, settings: LayoutSettings = DEFAULT_SETTINGS, n_shapes: int = 200
) -> tuple[float, float]:
    """Estimate the reachable difficulty range for ``task``'s ``p`` and workspace.

    For random shapes (fixed internal seed), the difficulty at the largest scale that fits the
    goal region and at the smallest scale that keeps the minimum gap bound the range.
    """
    p = task.n_parts
    if p < 2:
        raise ValueError("difficulty is undefined for n_parts=1")
    rng = np.random.default_rng(12345)
    lo, hi = _goal_box(task, settings)
    half = 0.5 * (hi - lo)
    r = task.radii
    best_lo, best_hi = math.inf, 0.0
    for _ in range(n_shapes):
        shape = _random_shape(p, rng)
        d2, c2 = _pair_terms(shape, r)
        d, c = np.sqrt(d2), np.sqrt(c2)
        s_small = float(np.max((c + settings.min_goal_gap) / d))
        ext = np.max((np.abs(shape) * 1.0), axis=0)
        s_big = float(np.min((half - r.max()) / np.maximum(ext, 1e-12)))
        if s_big < s_small:
            continue
        d_small = difficulty(s_small * shape, r)
        d_big = difficulty(s_big * shape, r)
        if d_small is not None and math.isfinite(d_small):
            best_hi = max(best_hi, d_small)
        if d_big is not None and math.isfinite(d_big):
            best_lo = min(best_lo, d_big)
    return best_lo, best_hi


def _min_gap_ok(
    pts: FloatArray, radii: FloatArray, new: FloatArray, new_r: float, gap: float
) -> bool:
    if len(pts) == 0:
        return True
    dist = np.sqrt(np.sum((pts - new) ** 2, axis=1))
    return bool(np.all(dist - radii - new_r >= gap))


def _uniform_point(task: Task, margin: float, rng: np.random.Generator) -> FloatArray:
    """A point uniform in the workspace shrunk by ``margin`` on every side (two draws, ``x``
    then ``y``)."""
    xmin, ymin, xmax, ymax = task.workspace
    return np.array(
        [
            xmin + margin + rng.random() * (xmax - xmin - 2 * margin),
            ymin + margin + rng.random() * (ymax - ymin - 2 * margin),
        ]
    )


def sample_layout(
    task: Task,
    rng: np.random.Generator,
    settings: LayoutSettings = DEFAULT_SETTINGS,
    goals: ArrayLike | None = None,
) -> Layout:
    """Draw a random arrangement with no overlaps that hits the task's difficulty.

    Parameters
    ----------
    task : Task
        Geometry and the difficulty target (``task.difficulty``).
    rng : numpy.random.Generator
        The layout stream (never the measurement or actuation stream).
    settings : LayoutSettings
        Clearances.
    goals : (p, 2) array_like, optional
        Fixed goals (e.g. one goal set per suite cell); drawn when omitted.

    Returns
    -------
    Layout
    """
    p = task.n_parts
    g = sample_goals(task, rng, settings) if goals is None else np.asarray(goals, dtype=float)
    r = task.radii
    for _ in range(settings.max_tries):
        parts = np.empty((0, 2))
        ok = True
        for j in range(p):
            m = r[j] + settings.wall_gap
            for _try in range(200):
                cand = _uniform_point(task, m, rng)
                if _min_gap_ok(parts, r[: len(parts)], cand, r[j], settings.part_gap) and (
                    _min_gap_ok(g, r, cand, r[j], settings.part_gap)
                ):
                    parts = np.vstack([parts, cand])
                    break
            else:
                ok = False
                break
        if not ok:
            continue
        rr = task.robot_radius
        m = rr + settings.robot_gap
        for _try in range(500):
            cand = _uniform_point(task, m, rng)
            if _min_gap_ok(parts, r, cand, rr, settings.robot_gap):
                theta = float(wrap_angle(rng.uniform(-np.pi, np.pi)))
                return Layout(robot=np.array([cand[0], cand[1], theta]), parts=parts, goals=g)
    raise ValueError(
        f"could not place {p} parts and the robot without overlaps in workspace "
        f"{task.workspace} after {settings.max_tries} tries; use fewer parts or a larger "
        "workspace"
    )


def validate_layout(task: Task, layout: Layout | Mapping[str, Any]) -> Layout:
    """Check a user-given arrangement and return it as a :class:`Layout`.

    ``layout`` may be a :class:`Layout` or a mapping with ``robot`` (``[x, y]`` or
    ``[x, y, θ]``), ``parts`` (``(p, 2)``) and optionally ``goals`` (``(p, 2)``; defaults to
    ``task.goals``).

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite value, a body outside the workspace, or overlapping
        bodies; the message names the bodies and the numbers.
    """
    if isinstance(layout, Layout):
        robot, parts, goals = layout.robot, layout.parts, layout.goals
    elif isinstance(layout, Mapping):
        unknown = sorted(set(layout) - {"robot", "parts", "goals"})
        if unknown:
            raise ValueError(f"unknown layout key(s) {unknown}; expected robot, parts, goals")
        if "robot" not in layout or "parts" not in layout:
            raise ValueError("a layout needs 'robot' and 'parts' (and 'goals' unless task has)")
        robot = np.asarray(layout["robot"], dtype=float)
        parts = np.asarray(layout["parts"], dtype=float)
        if layout.get("goals") is not None:
            goals = np.asarray(layout["goals"], dtype=float)
        elif task.goals is not None:
            goals = task.goals_array
        else:
            raise ValueError("layout has no 'goals' and the task has none either")
    else:
        raise ValueError(f"layout must be a Layout or a mapping, got {type(layout).__name__}")
    p = task.n_parts
    robot = np.asarray(robot, dtype=float).copy()
    if robot.shape == (2,):
        robot = np.append(robot, 0.0)
    if robot.shape != (3,):
        raise ValueError(f"layout robot must have shape (2,) or (3,), got {robot.shape}")
    parts = np.asarray(parts, dtype=float).copy()
    goals = np.asarray(goals, dtype=float).copy()
    for name, arr in (("parts", parts), ("goals", goals)):
        if arr.shape != (p, 2):
            raise ValueError(f"layout {name} must have shape ({p}, 2), got {arr.shape}")
    for name, arr in (("robot", robot), ("parts", parts), ("goals", goals)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"layout {name} must be finite, got {arr.tolist()}")
    robot[2] = float(wrap_angle(robot[2]))
    task.replace(goals=tuple(map(tuple, goals)))  # validates goals (inside, no overlap)
    xmin, ymin, xmax, ymax = task.workspace
    bodies = [("robot", robot[:2], task.robot_radius)] + [
        (f"part {j}", parts[j], float(task.radii[j])) for j in range(p)
    ]
    for name, c, rad in bodies:
        if c[0] - rad < xmin or c[0] + rad > xmax or c[1] - rad < ymin or c[1] + rad > ymax:
            raise ValueError(
                f"layout {name} at {tuple(np.round(c, 4))} with radius {rad} is outside the "
                f"workspace {task.workspace}"
            )
    for a in range(len(bodies)):
        for b in range(a + 1, len(bodies)):
            na, ca, ra = bodies[a]
            nb, cb, rb = bodies[b]
            dist = float(np.hypot(*(ca - cb)))
            if dist < ra + rb:
                raise ValueError(
                    f"layout {na} and {nb} overlap: centre distance {dist:.4g} < {ra + rb:.4g}"
                )
    return Layout(robot=robot, parts=parts, goals=goals)
