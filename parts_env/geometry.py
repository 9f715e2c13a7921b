"""Small geometry helpers shared by the simulator, the potentials and the filters."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from parts_env.task import Task

__all__ = [
    "at_goal",
    "goal_distances",
    "heading_normal",
    "heading_vector",
    "wrap_angle",
    "wrap_angle_scalar",
]


def wrap_angle(theta: ArrayLike, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Wrap angles to the half-open interval (-π, π]: ``π − mod(π − θ, 2π)``.

    ``-π`` comes out only by round-off (when ``mod`` rounds up to ``2π``, for ``θ`` within
    an ulp of ``-π`` modulo ``2π``); it is the same angle.

    The one definition of the wrap: :func:`wrap_angle_scalar` (plain floats) and the particle
    filters' numba kernel (``estimators._kernels._wrap``) compute the same formula to the bit
    (tests check).

    Parameters
    ----------
    theta : array_like
        Angles in radians, any shape.
    out : ndarray of float64, optional
        Where to write the result (may be ``theta`` itself: wrapped in place, no allocation;
        the same bits as without ``out``).

    Returns
    -------
    ndarray
        Same shape, wrapped (``out`` when given).

    Examples
    --------
    >>> float(wrap_angle(np.pi)), float(wrap_angle(-np.pi)), float(wrap_angle(3 * np.pi / 2))
    (3.141592653589793, 3.141592653589793, -1.5707963267948966)
    >>> a = np.array([4.0, -4.0]); _ = wrap_angle(a, out=a); a.round(6).tolist()
    [-2.283185, 2.283185]
    """
    if out is None:
        t = np.asarray(theta, dtype=float)
        return np.asarray(np.pi - np.mod(np.pi - t, 2.0 * np.pi))
    np.subtract(np.pi, theta, out=out)
    np.mod(out, 2.0 * np.pi, out=out)
    np.subtract(np.pi, out, out=out)
    return out


def wrap_angle_scalar(theta: float) -> float:
    """:func:`wrap_angle` of one float, in plain float arithmetic (the same formula,
    ``π − mod(π − θ, 2π)``, and the same bits: Python's float ``%`` is numpy's ``mod``).

    Examples
    --------
    >>> wrap_angle_scalar(math.pi), wrap_angle_scalar(-math.pi)
    (3.141592653589793, 3.141592653589793)
    """
    return math.pi - (math.pi - theta) % (2.0 * math.pi)


def heading_vector(theta: ArrayLike) -> NDArray[np.float64]:
    """``u(θ) = (cos θ, sin θ)``; shape ``theta.shape + (2,)``."""
    t = np.asarray(theta, dtype=float)
    if t.ndim == 0:  # one angle: the same two calls, assembled without np.stack
        return np.array([np.cos(t), np.sin(t)])
    return np.stack([np.cos(t), np.sin(t)], axis=-1)


def heading_normal(theta: ArrayLike) -> NDArray[np.float64]:
    """``u'(θ) = (-sin θ, cos θ)``; shape ``theta.shape + (2,)``."""
    t = np.asarray(theta, dtype=float)
    return np.stack([-np.sin(t), np.cos(t)], axis=-1)


def grasp_candidate(pose: ArrayLike, parts: ArrayLike, task: Task) -> int | None:
    """The part the gripper takes when it closes (docs/MODEL.md §3.1 grasp rule), or None.

    The nearest part whose gap ``||r − b_j|| − c_rj`` is at most ``task.grasp_reach`` and whose
    bearing is within ``±task.grasp_half_angle`` of the heading.

    Parameters
    ----------
    pose : (3,) array_like
        Robot ``[x, y, θ]``.
    parts : (p, 2) array_like
        Part centres.
    task : Task
        Radii, reach and cone.
    """
    x = np.asarray(pose, dtype=float)
    d = np.asarray(parts, dtype=float) - x[:2]
    gap = np.hypot(d[:, 0], d[:, 1]) - task.robot_part_contact
    bearing = np.abs(wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - x[2]))
    ok = (gap <= task.grasp_reach) & (bearing <= task.grasp_half_angle)
    if not np.any(ok):
        return None
    cand = np.flatnonzero(ok)
    return int(cand[np.argmin(gap[cand])])


def goal_distances(parts: ArrayLike, goals: ArrayLike) -> NDArray[np.float64]:
    """Each part's distance to its goal, ``||b_i − g_i||``: the one goal-distance formula.

    The success test (:func:`parts_env.metrics.success`), the env's reward, ``kh`` and the
    controller's choice of unplaced parts all take it from here (:func:`at_goal`).

    Parameters
    ----------
    parts, goals : (..., p, 2) array_like
        Part centres and goals; broadcast against each other.

    Returns
    -------
    (..., p) ndarray

    Examples
    --------
    >>> goal_distances([[3.0, 4.0], [1.0, 1.0]], [[0.0, 0.0], [1.0, 1.0]]).tolist()
    [5.0, 0.0]
    """
    e = np.asarray(parts, dtype=np.float64) - np.asarray(goals, dtype=np.float64)
    return np.asarray(np.hypot(e[..., 0], e[..., 1]))


def at_goal(parts: ArrayLike, task: Task) -> NDArray[np.bool_]:
    """``(p,)`` True for each part within ``task.goal_tol`` of its goal: the one success test.
    The task is done (the env's termination, :func:`parts_env.metrics.success`) when every
    part is; the controller's unplaced parts are the others.

    Parameters
    ----------
    parts : (p, 2) array_like
        Part centres.
    task : Task
        Supplies the goals and ``goal_tol``.

    Examples
    --------
    >>> from parts_env.task import Task
    >>> task = Task(n_parts=2, goals=((10.0, 10.0), (20.0, 20.0)))
    >>> at_goal([[10.25, 10.0], [20.0, 20.26]], task).tolist()
    [True, False]
    """
    return np.asarray(goal_distances(parts, task.goals_array) <= task.goal_tol)
