"""Per-episode metrics from recorded truth and ``info`` dicts (docs/MODEL.md §7).

* :func:`episode_collisions`: collision count and counts by kind from the step ``info`` dicts.
* :func:`normalized_path` (``dry``, eq. 7) and :func:`positional_error` (``kh``, eq. 8) from
  the true trajectory (``env.unwrapped.true_state()``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["COLLISION_KINDS", "episode_collisions", "normalized_path", "positional_error"]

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


def normalized_path(
    robot_path: ArrayLike,
    initial_parts: ArrayLike,
    goals: ArrayLike,
    radii: ArrayLike,
    robot_radius: float,
) -> float:
    """``dry`` (seed eq. 7): true robot path length over a task-size normaliser.

    ``dry = Σ_k ||r_{k+1} − r_k|| / D`` with
    ``D = Σ_i (||r(0) − b_i(0)|| − (ρ_i + ρ_r)) + Σ_{i<j} ||g_i − g_j||``.

    Parameters
    ----------
    robot_path : (T, 2) or (T, 3) array_like
        True robot positions (a pose's heading is ignored), ``T >= 1``.
    initial_parts : (p, 2) array_like
        True part centres at the start.
    goals : (p, 2) array_like
    radii : (p,) array_like
    robot_radius : float

    Examples
    --------
    >>> normalized_path([[0, 0], [3, 4]], [[7, 0]], [[0, 0]], [1.0], 1.0)
    1.0
    """
    path = np.asarray(robot_path, dtype=float)[:, :2]
    b0 = np.asarray(initial_parts, dtype=float)
    g = np.asarray(goals, dtype=float)
    r = np.asarray(radii, dtype=float)
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    engage = float(np.sum(np.linalg.norm(path[0] - b0, axis=1) - (r + robot_radius)))
    iu, ju = np.triu_indices(len(g), k=1)
    spread = float(np.sum(np.linalg.norm(g[iu] - g[ju], axis=1)))
    denom = engage + spread
    if denom <= 0:
        raise ValueError(f"dry normaliser must be > 0, got {denom}")
    return length / denom


def positional_error(final_parts: ArrayLike, goals: ArrayLike, radii: ArrayLike) -> float:
    """``kh`` (seed eq. 8): ``(1/p) Σ_i ||b_i(t_f) − g_i|| / ρ_i`` on the true final state.

    Examples
    --------
    >>> positional_error([[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]], [1.0, 1.0])
    0.5
    """
    b = np.asarray(final_parts, dtype=float)
    g = np.asarray(goals, dtype=float)
    r = np.asarray(radii, dtype=float)
    return float(np.mean(np.linalg.norm(b - g, axis=1) / r))
