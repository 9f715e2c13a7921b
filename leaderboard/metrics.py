"""Episode metrics of the seed (§5): normalised path ``dry`` (eq. 7), positional error ``kh``
(eq. 8), success, and collisions (counted by :func:`parts_env.metrics.episode_collisions`).

Every metric is a function of the recorded *true* trajectory and the task.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from parts_env.task import Task

__all__ = ["dry", "dry_denominator", "kh", "path_length", "success"]


def path_length(robot_xy: ArrayLike) -> float:
    """``Σ_k ||r_{k+1} − r_k||`` of a ``(K+1, 2)`` true robot trajectory."""
    r = np.asarray(robot_xy, dtype=float)
    if r.ndim != 2 or r.shape[1] != 2:
        raise ValueError(f"robot_xy must have shape (K+1, 2), got {r.shape}")
    return float(np.sum(np.hypot(*np.diff(r, axis=0).T)))


def dry_denominator(robot0: ArrayLike, parts0: ArrayLike, task: Task) -> float:
    """Denominator of eq. 7: ``Σ_i (||r(0) − b_i(0)|| − (ρ_i + ρ_r)) + Σ_{i<j} ||g_i − g_j||``."""
    r0 = np.asarray(robot0, dtype=float)[:2]
    b0 = np.asarray(parts0, dtype=float)
    g = task.goals_array
    approach = np.sum(np.hypot(*(b0 - r0).T) - task.robot_part_contact)
    iu, ju = np.triu_indices(task.n_parts, k=1)
    spread = np.sum(np.hypot(*(g[iu] - g[ju]).T))
    return float(approach + spread)


def dry(robot_xy: ArrayLike, parts0: ArrayLike, task: Task) -> float:
    """Normalised robot path (eq. 7) of a true trajectory ``(K+1, 2)``."""
    r = np.asarray(robot_xy, dtype=float)
    return path_length(r) / dry_denominator(r[0], parts0, task)


def kh(parts_final: ArrayLike, task: Task) -> float:
    """Positional error (eq. 8): ``(1/p) Σ_i ||b_i(t_f) − g_i|| / ρ_i`` on the true final state."""
    b = np.asarray(parts_final, dtype=float)
    return float(np.mean(np.hypot(*(b - task.goals_array).T) / task.radii))


def success(parts_final: ArrayLike, task: Task) -> bool:
    """Every part within ``goal_tol`` of its goal (true state)."""
    b = np.asarray(parts_final, dtype=float)
    return bool(np.all(np.hypot(*(b - task.goals_array).T) <= task.goal_tol))
