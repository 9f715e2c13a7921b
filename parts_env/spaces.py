"""Observation and action spaces and the observation layout (docs/MODEL.md §4.1, §4.5).

``observation`` = ``[x, y, θ, gripper_closed, held one-hot (p,), x1, y1, ..., xp, yp]``;
``achieved_goal`` = the perceived part positions ``(2p,)``; ``desired_goal`` = the goals
``(2p,)``. All float32, in workspace units; position bounds are the sensor range.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from parts_env.task import Task

__all__ = [
    "ObservationParts",
    "action_space",
    "action_velocity",
    "gripper_state",
    "make_observation_space",
    "observation_size",
    "split_observation",
    "velocity",
    "velocity_scalar",
]


def observation_size(n_parts: int) -> int:
    """Length of the flat ``observation`` vector: ``4 + 3 p``."""
    return 4 + 3 * n_parts


class ObservationParts(NamedTuple):
    """The fields of one flat ``observation`` vector."""

    robot: NDArray[np.float64]  #: (3,) noisy robot pose x, y, θ
    gripper_closed: bool  #: exact
    held: int | None  #: exact index of the held part, or None
    parts: NDArray[np.float64]  #: (p, 2) noisy part positions


def gripper_state(observation: NDArray[np.floating], n_parts: int) -> tuple[bool, int | None]:
    """The exact fields of a flat ``observation`` vector: ``(gripper_closed, held)``, as
    :func:`split_observation` has them, without converting the noisy readings.

    Parameters
    ----------
    observation : (4 + 3p,) ndarray
        ``obs["observation"]``.
    n_parts : int
        ``p``.

    Returns
    -------
    gripper_closed : bool
        ``observation[3] > 0.5``.
    held : int or None
        The argmax of the one-hot ``observation[4 : 4 + p]`` if its largest entry exceeds 0.5
        (and none is NaN), else None.

    Raises
    ------
    ValueError
        If the vector does not have length ``4 + 3p``.
    """
    o = np.asarray(observation)
    n = observation_size(n_parts)
    if o.shape != (n,):
        raise ValueError(
            f"observation must have shape ({n},) for n_parts={n_parts} (4 + 3p), got {o.shape}"
        )
    # held: argmax of the one-hot if its max (with initial 0, NaN-propagating) exceeds 0.5; on
    # Python floats (exact for any float dtype): the first largest entry, none when an entry is
    # NaN
    hot = o[4 : 4 + n_parts].tolist()
    top = max(hot, default=0.0)
    held = hot.index(top) if top > 0.5 and not any(map(math.isnan, hot)) else None
    return bool(o[3] > 0.5), held


def split_observation(observation: NDArray[np.floating], n_parts: int) -> ObservationParts:
    """Split a flat ``observation`` vector into its fields.

    Parameters
    ----------
    observation : (4 + 3p,) ndarray
        ``obs["observation"]``.
    n_parts : int
        ``p``.

    Raises
    ------
    ValueError
        If the vector does not have length ``4 + 3p``.
    """
    o = np.asarray(observation, dtype=float)
    closed, held = gripper_state(o, n_parts)
    return ObservationParts(
        robot=o[0:3].copy(),
        gripper_closed=closed,
        held=held,
        parts=o[4 + n_parts :].reshape(n_parts, 2).copy(),
    )


def action_space() -> spaces.Box:
    """``Box(-1, 1, (4,), float32)``: ``vx, vy`` (scaled into the unit disk), ``ω``, ``grip``."""
    return spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)


def action_velocity(action: ArrayLike, task: Task) -> NDArray[np.float64]:
    """The commanded velocity ``u = [vx, vy, ω]`` of an action: the one decoder of actions.

    ``(vx, vy)`` is scaled into the unit disk (divided by its norm when that exceeds 1) and
    times ``task.max_speed``; ``ω`` times ``task.max_turn_rate``; ``grip`` is not part of it.
    The env moves the robot by ``τ u`` (plus the actuation noise) and the filters predict
    with the same ``τ u`` (:func:`estimators.model.command_displacement`).

    Parameters
    ----------
    action : (..., 4) array_like
        ``[vx, vy, ω, grip]``, any leading shape; finite (the env also checks ``[-1, 1]``).
    task : Task
        Supplies ``max_speed`` and ``max_turn_rate``.

    Returns
    -------
    (..., 3) ndarray
        ``[vx, vy, ω]`` in workspace units per second and radians per second.

    Raises
    ------
    ValueError
        On a trailing axis other than 4, or a non-finite action.

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> action_velocity([1.0, 1.0, -0.5, 1.0], make_task(2)).round(6).tolist()
    [4.242641, 4.242641, -1.5]
    """
    a = np.asarray(action, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != 4:
        raise ValueError(f"action must have shape (..., 4) [vx, vy, ω, grip], got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a}")
    return np.stack(velocity(a[..., 0], a[..., 1], a[..., 2], task), axis=-1)


def velocity(vx: Any, vy: Any, omega: Any, task: Task) -> tuple[Any, Any, Any]:
    """The decoding formula of :func:`action_velocity`, on its three components: floats (the
    env's per-step call) or arrays of one shape.

    Returns
    -------
    tuple
        ``(vx, vy, ω)`` scaled: ``(vx, vy) / max(||(vx, vy)||, 1) · max_speed`` and
        ``ω · max_turn_rate``; NumPy scalars for float inputs.
    """
    norm = np.fmax(np.hypot(vx, vy), 1.0)
    return vx / norm * task.max_speed, vy / norm * task.max_speed, omega * task.max_turn_rate


def velocity_scalar(
    vx: float, vy: float, omega: float, max_speed: float, max_turn_rate: float
) -> tuple[float, float, float]:
    """:func:`velocity` of one action, in Python floats, to the bit (the env's per-step call).

    Parameters
    ----------
    vx, vy, omega : float
        The action's first three components (finite: the env checks them).
    max_speed, max_turn_rate : float
        ``task.max_speed`` and ``task.max_turn_rate``.

    Returns
    -------
    tuple of float
        ``(vx, vy) / max(||(vx, vy)||, 1) · max_speed`` and ``ω · max_turn_rate``.

    Notes
    -----
    The norm is ``np.hypot``'s (``math.hypot`` may differ in the last bit), taken only when
    ``vx² + vy²`` is not clearly below 1: below ``1 - 1e-9`` the exact norm is below 1, and so
    is ``np.hypot``'s (accurate to about an ulp), and ``np.fmax(norm, 1.0)`` is 1 either way.
    ``np.fmax(norm, 1.0)`` is ``norm if norm > 1.0 else 1.0`` for a norm that is not NaN.

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> velocity_scalar(1.0, 1.0, -0.5, 6.0, 3.0) == tuple(
    ...     float(v) for v in velocity(1.0, 1.0, -0.5, make_task(2)))
    True
    """
    if vx * vx + vy * vy < 1.0 - 1e-9:
        return vx * max_speed, vy * max_speed, omega * max_turn_rate  # vx / 1.0 is vx
    norm = float(np.hypot(vx, vy))
    if not norm > 1.0:
        norm = 1.0
    return vx / norm * max_speed, vy / norm * max_speed, omega * max_turn_rate


def make_observation_space(task: Task) -> spaces.Dict:
    """The goal-conditioned ``Dict`` observation space for ``task``."""
    p = task.n_parts
    lo_xy, hi_xy = task.sensor_low, task.sensor_high
    pos_lo = np.tile(lo_xy, p).astype(np.float32)
    pos_hi = np.tile(hi_xy, p).astype(np.float32)
    obs_lo = np.concatenate([lo_xy, [-np.pi, 0.0], np.zeros(p), np.tile(lo_xy, p)]).astype(
        np.float32
    )
    obs_hi = np.concatenate([hi_xy, [np.pi, 1.0], np.ones(p), np.tile(hi_xy, p)]).astype(np.float32)
    ws = task.workspace
    goal_lo = np.tile(np.array(ws[:2]), p).astype(np.float32)
    goal_hi = np.tile(np.array(ws[2:]), p).astype(np.float32)
    return spaces.Dict(
        {
            "observation": spaces.Box(obs_lo, obs_hi, dtype=np.float32),
            "achieved_goal": spaces.Box(pos_lo, pos_hi, dtype=np.float32),
            "desired_goal": spaces.Box(goal_lo, goal_hi, dtype=np.float32),
        }
    )
