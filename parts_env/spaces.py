"""Observation and action spaces and the observation layout (docs/MODEL.md §4.1, §4.5).

``observation`` = ``[x, y, θ, gripper_closed, held one-hot (p,), x1, y1, ..., xp, yp]``;
``achieved_goal`` = the perceived part positions ``(2p,)``; ``desired_goal`` = the goals
``(2p,)``. All float32, in workspace units; position bounds are the sensor range.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from parts_env.task import Task

__all__ = [
    "ObservationParts",
    "action_space",
    "make_observation_space",
    "observation_size",
    "split_observation",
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
    n = observation_size(n_parts)
    if o.shape != (n,):
        raise ValueError(
            f"observation must have shape ({n},) for n_parts={n_parts} (4 + 3p), got {o.shape}"
        )
    onehot = o[4 : 4 + n_parts]
    held = int(np.argmax(onehot)) if onehot.max(initial=0.0) > 0.5 else None
    return ObservationParts(
        robot=o[0:3].copy(),
        gripper_closed=bool(o[3] > 0.5),
        held=held,
        parts=o[4 + n_parts :].reshape(n_parts, 2).copy(),
    )


def action_space() -> spaces.Box:
    """``Box(-1, 1, (4,), float32)``: ``vx, vy`` (scaled into the unit disk), ``ω``, ``grip``."""
    return spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)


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
