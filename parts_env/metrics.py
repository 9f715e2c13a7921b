"""Per-episode metrics from the recorded truth and the step ``info`` dicts (docs/MODEL.md §7).

Every metric is a function of the *true* trajectory (``env.unwrapped.true_state()``) and the
task, never of an estimate:

* :func:`dry`: the normalised robot path (seed eq. 7), from :func:`path_length` and
  :func:`dry_denominator`;
* :func:`kh`: the positional error (seed eq. 8);
* :func:`success`: every part within ``task.goal_tol`` of its goal (the env's termination);
* :func:`episode_collisions`: the collision count and the counts by kind.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from parts_env.geometry import at_goal, goal_distances

if TYPE_CHECKING:
    from parts_env.task import Task

__all__ = [
    "COLLISION_KINDS",
    "dry",
    "dry_denominator",
    "episode_collisions",
    "kh",
    "path_length",
    "success",
]

#: Contact kinds that are collisions (walls apart, docs/MODEL.md §7.2).
COLLISION_KINDS: tuple[str, ...] = ("robot_part", "held_part", "part_part")


def episode_collisions(infos: Iterable[Mapping[str, Any]]) -> tuple[int, dict[str, int]]:
    """Collisions of an episode from its per-step ``info`` dicts (docs/MODEL.md §7.2).

    A collision is a contact onset robot–part, held-part–part or part–part, counted once per
    onset. A robot–part contact with part ``j`` that ends in grasping ``j`` before the contact
    ends is the *grasp touch*, not a collision: the env reports it as ``info["grasp_touch"]``
    on the step of the grasp, and it is subtracted from ``robot_part``.

    Parameters
    ----------
    infos : iterable of mapping
        The ``info`` dicts of the episode's steps (the reset ``info`` may be included: its
        counts are zero).

    Returns
    -------
    collisions : int
        ``robot_part + held_part + part_part`` after the grasp-touch rule.
    by_kind : dict
        ``robot_part`` (net of grasp touches), ``held_part``, ``part_part``, ``wall`` and
        ``grasp_touch`` (the grasp touches, for reference; not collisions).

    Examples
    --------
    >>> step = lambda rp=0, pp=0, w=0, gt=0: {"contacts": {"robot_part": rp, "held_part": 0,
    ...     "part_part": pp, "wall": w}, "grasp_touch": gt}
    >>> episode_collisions([step(rp=1), step(gt=1), step(pp=1, w=2)])
    (1, {'robot_part': 0, 'held_part': 0, 'part_part': 1, 'wall': 2, 'grasp_touch': 1})
    """
    totals = {"robot_part": 0, "held_part": 0, "part_part": 0, "wall": 0}
    grasp_touch = 0
    for info in infos:
        contacts = info.get("contacts", {})
        for kind in totals:
            totals[kind] += int(contacts.get(kind, 0))
        grasp_touch += int(info.get("grasp_touch", 0))
    totals["robot_part"] -= grasp_touch
    if totals["robot_part"] < 0:
        raise ValueError(
            f"more grasp touches ({grasp_touch}) than robot-part onsets "
            f"({totals['robot_part'] + grasp_touch}): the infos are incomplete or reordered"
        )
    collisions = sum(totals[k] for k in COLLISION_KINDS)
    return collisions, {**totals, "grasp_touch": grasp_touch}


def path_length(robot_xy: ArrayLike) -> float:
    """``Σ_k ||r_{k+1} − r_k||`` of a ``(K+1, 2)`` true robot trajectory."""
    r = np.asarray(robot_xy, dtype=float)
    if r.ndim != 2 or r.shape[1] != 2:
        raise ValueError(f"robot_xy must have shape (K+1, 2), got {r.shape}")
    return float(np.sum(np.hypot(*np.diff(r, axis=0).T)))


def dry_denominator(robot0: ArrayLike, parts0: ArrayLike, task: Task) -> float:
    """Denominator of eq. 7: ``Σ_i (||r(0) − b_i(0)|| − (ρ_i + ρ_r)) + Σ_{i<j} ||g_i − g_j||``.

    Parameters
    ----------
    robot0 : (2,) or (3,) array_like
        The true robot position (a pose's heading is ignored) at the start.
    parts0 : (p, 2) array_like
        The true part centres at the start.
    task : Task
        With goals set.
    """
    r0 = np.asarray(robot0, dtype=float)[:2]
    b0 = np.asarray(parts0, dtype=float)
    g = task.goals_array
    approach = np.sum(np.hypot(*(b0 - r0).T) - task.robot_part_contact)
    iu, ju = np.triu_indices(task.n_parts, k=1)
    spread = np.sum(np.hypot(*(g[iu] - g[ju]).T))
    denom = float(approach + spread)
    if not denom > 0:
        raise ValueError(
            f"dry's denominator must be > 0, got {denom} (the robot starts touching every part "
            "and all goals coincide?)"
        )
    return denom


def dry(robot_xy: ArrayLike, parts0: ArrayLike, task: Task) -> float:
    """Normalised robot path (eq. 7) of a true trajectory.

    Parameters
    ----------
    robot_xy : (K+1, 2) array_like
        True robot positions, the start first.
    parts0 : (p, 2) array_like
        True part centres at the start.
    task : Task

    Examples
    --------
    >>> from parts_env.task import Task
    >>> task = Task(n_parts=1, goals=((20.0, 20.0),))
    >>> dry([[3.0, 3.0], [6.0, 7.0]], [[10.0, 3.0]], task)  # path 5 over approach 7 - 2
    1.0
    """
    r = np.asarray(robot_xy, dtype=float)
    return path_length(r) / dry_denominator(r[0], parts0, task)


def kh(parts_final: ArrayLike, task: Task) -> float:
    """Positional error (eq. 8): ``(1/p) Σ_i ||b_i(t_f) − g_i|| / ρ_i`` on the true final state.

    Parameters
    ----------
    parts_final : (p, 2) array_like
    task : Task
    """
    return float(np.mean(goal_distances(parts_final, task.goals_array) / task.radii))


def success(parts: ArrayLike, task: Task) -> bool:
    """Every part within ``task.goal_tol`` of its goal (the env terminates on it).

    Parameters
    ----------
    parts : (p, 2) array_like
        True part centres.
    task : Task
    """
    return bool(np.all(at_goal(parts, task)))
