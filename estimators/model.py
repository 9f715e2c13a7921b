"""What the filters know of the system: command decoding, floored noise, observation checks.

The command decoding mirrors the environment's documented action meaning (docs/MODEL.md §4.1): the
planar part ``(vx, vy)`` of an action is in units of the speed limit and is scaled into the
unit disk (a vector longer than 1 is shortened to length 1, so ``(1, 1)`` moves at the
limit), the turn command is ``ω = a[2] · max_turn_rate``; the displacement of one control
step is ``τ · (v, ω)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from parts_env.geometry import wrap_angle
from parts_env.spaces import ObservationParts, action_velocity, split_observation
from parts_env.task import Task

__all__ = [
    "FD_STEP",
    "VARIANCE_FLOOR",
    "closed_loop_fd",
    "command_displacement",
    "floored_cov",
    "parse_observation",
]

FloatArray = NDArray[np.float64]

#: Variance the filters use in place of an exactly zero noise variance (noise ``none``): every
#: built-in estimator floors the diagonals of its covariances here (:func:`floored_cov`).
VARIANCE_FLOOR: float = 1e-6


def command_displacement(action: NDArray[np.floating], task: Task) -> FloatArray:
    """The commanded pose displacement ``τ·u_k`` of one control step: ``task.tau`` times
    :func:`parts_env.spaces.action_velocity` (the env's decoder).

    Parameters
    ----------
    action : (..., 4) array_like
        ``[vx, vy, ω, grip]`` in ``[-1, 1]``; any leading shape.
    task : Task
        Supplies ``tau``, ``max_speed``, ``max_turn_rate``.

    Returns
    -------
    (..., 3) ndarray
        ``[dx, dy, dθ]``.

    Raises
    ------
    ValueError
        On a wrong trailing shape or a non-finite action.

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> d = command_displacement([1.0, 1.0, 0.5, 0.0], make_task(2))
    >>> round(float(np.hypot(d[0], d[1])), 6), round(float(d[2]), 6)
    (0.6, 0.15)
    """
    return task.tau * action_velocity(action, task)


#: Central-difference step of :func:`closed_loop_fd`.
FD_STEP = 1e-6


def closed_loop_fd(
    fn: Any, x: NDArray[np.floating], h: float = FD_STEP
) -> tuple[FloatArray, FloatArray]:
    """A closed-loop map and its central-difference Jacobian at one pose, in one call.

    Parameters
    ----------
    fn : callable
        ``poses (M, 3) -> (M, 3)``, row by row (the controller's ``closed_loop_map``).
    x : (3,) array_like
        The pose ``[x, y, θ]``.
    h : float
        The difference step; heading differences are wrapped.

    Returns
    -------
    fx : (3,) ndarray
        ``f(x)`` (heading as the map returns it).
    jac : (3, 3) ndarray
        ``∂f/∂x``, column ``a`` ``(f(x + h e_a) − f(x − h e_a)) / 2h``.
    """
    x = np.asarray(x, dtype=float)
    pts = np.repeat(x[None, :], 7, axis=0)
    for a in range(3):
        pts[1 + 2 * a, a] += h
        pts[2 + 2 * a, a] -= h
    out = np.asarray(fn(pts), dtype=float)
    if out.shape != (7, 3) or not np.all(np.isfinite(out)):
        raise ValueError(f"closed-loop map must return finite poses (7, 3), got {out.shape}")
    jac = np.empty((3, 3))
    for a in range(3):
        col = out[1 + 2 * a] - out[2 + 2 * a]
        col[2] = float(wrap_angle(col[2]))
        jac[:, a] = col / (2.0 * h)
    return out[0].copy(), jac


def floored_cov(cov: NDArray[np.floating], floor: float) -> FloatArray:
    """Raise every diagonal variance below ``floor`` to ``floor`` (keeps filters defined at
    noise ``none``, where the task's covariances are exactly zero).

    Parameters
    ----------
    cov : (..., d, d) array_like
        Covariances, any leading shape; only their diagonals change.
    floor : float
        The smallest variance kept (the built-ins pass :data:`VARIANCE_FLOOR`).

    Returns
    -------
    (..., d, d) ndarray
        A new float array (``cov`` is not modified).

    Examples
    --------
    >>> floored_cov(np.diag([0.0, 2.0]), VARIANCE_FLOOR).tolist()
    [[1e-06, 0.0], [0.0, 2.0]]
    """
    c = np.array(cov, dtype=float)
    d = c.shape[-1]
    idx = np.arange(d)
    c[..., idx, idx] = np.maximum(c[..., idx, idx], floor)
    return c


def parse_observation(obs: dict[str, Any] | NDArray[np.floating], n_parts: int) -> ObservationParts:
    """Split ``obs["observation"]`` into its fields and reject non-finite readings.

    Parameters
    ----------
    obs : dict or (4 + 3p,) ndarray
        A Dict observation (its ``"observation"`` key is used) or the flat vector.
    n_parts : int
        ``p``, the number of parts of the task.

    Returns
    -------
    parts_env.spaces.ObservationParts
        ``robot`` ``(3,)`` float64 (the noisy ``[x, y, θ]``), ``gripper_closed`` (bool,
        exact), ``held`` (the exact index of the held part, or None) and ``parts``
        ``(p, 2)`` float64 (the noisy part positions); new arrays.

    Raises
    ------
    ValueError
        On a wrong length, a missing key, or a NaN / inf reading (naming its index).
    """
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise ValueError(
                f"obs must be the env's Dict observation with key 'observation', got keys "
                f"{sorted(obs)}"
            )
        flat = obs["observation"]
    else:
        flat = obs
    arr = np.asarray(flat, dtype=float)
    if arr.ndim == 1 and not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise ValueError(
            f"observation has non-finite entries at indices {bad} (values {arr[bad].tolist()}); "
            "estimators need finite readings: check the sensor / wrapper upstream"
        )
    return split_observation(arr, n_parts)
