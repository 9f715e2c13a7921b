"""The grasp outcome as a measurement of the robot's pose (``grasp_update=True``).

When the gripper closes, the environment takes the nearest part whose gap to the robot is
at most ``task.grasp_reach`` and whose bearing is within ``±task.grasp_half_angle`` of the
heading (:func:`parts_env.geometry.grasp_candidate`, docs/MODEL.md §3.1), and the next
observation says exactly which part is held, or that none is. Both outcomes say something
about where the robot was when it closed: a part taken lies in the robot's grasp zone, and a
closing that took nothing had no part in it. At medium noise the robot's position belief has
a standard deviation of about 0.4 per axis, comparable to the zone's depth of 0.5, so a failed
grasp is often the strongest evidence the filter gets that the robot is not where it thinks
relative to the part (docs/ESTIMATORS.md, "The grasp outcome").

The model, for a pose ``r = (x, y, θ)`` and a part belief ``N(m_j, C_j)``:

* ``d = m_j − r_xy``, ``u = d/‖d‖`` and ``v ⊥ u``; the gap ``‖d‖ − c_j`` (``c_j`` the
  robot–part contact distance) is normal with sd ``s_g = √(uᵀ C_j u)``, and the bearing
  ``β = atan2(d) − θ`` (wrapped) with sd ``s_β = √(vᵀ C_j v) / ‖d‖`` (the part's spread
  along and across the line of sight, each to first order);
* ``P_j(r) = Φ((reach − gap)/s_g) · [Φ((h − β)/s_β) − Φ((−h − β)/s_β)]``, the probability
  that part ``j`` is in the zone (exact when ``C_j = 0``: the zone's indicator);
* part ``j`` taken: ``L = P_j``; nothing taken: ``L = Π_j (1 − P_j)``. The nearest-part rule
  is left out (taking ``j`` is read as "``j`` was in the zone").

The likelihood used is ``ε + (1 − ε) L`` with ``ε =`` :data:`GRASP_FLOOR`: the parts'
beliefs can be wrong (a part pushed unseen), and one outcome the model finds impossible must
not empty a particle cloud or collapse a Gaussian. The particle filters multiply each
particle's weight by it (:meth:`estimators.particle.ParticleFilter.reweight`) before the
step's prediction: the grasp is decided at the start of the step, on the pose the particles
hold then. The Kalman filter matches the first two moments of the reweighted Gaussian on a
Gauss–Hermite grid (:func:`grasp_moment_update`). Only the robot's belief is updated; the
parts' beliefs are not.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = [
    "GRASP_FLOOR",
    "GRID_NODES",
    "check_grasp_update",
    "grasp_attempt",
    "grasp_log_likelihood",
    "grasp_moment_update",
    "grasp_zone_probability",
]

FloatArray = NDArray[np.float64]

#: ``ε``: the likelihood of a grasp outcome is ``ε + (1 − ε) L`` (module docstring).
GRASP_FLOOR = 0.02
#: Gauss–Hermite nodes per axis (x, y, θ) of the Kalman filter's moment-matching grid: the
#: grasp zone's edges are sharp next to a position belief's spread, and the moments converge
#: slowly in x and y (an 11-node grid was off by 4 % of the sd; 31 by under 0.5 %).
GRID_NODES = (31, 31, 9)
#: Variance added to the projected part spreads (a point-mass belief divides by zero).
_TINY_VAR = 1e-18

# Abramowitz & Stegun 7.1.26: erf(x) = 1 − (a1 t + … + a5 t⁵) e^{−x²}, t = 1/(1 + p x), x ≥ 0,
# absolute error at most 1.5e-7 (the core install has no scipy; math.erfc per element is
# ~30x slower on the Kalman filter's grid)
_AS_P = 0.3275911
_AS_A = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def _ndtr(x: NDArray[np.floating]) -> FloatArray:
    """The standard normal CDF, elementwise, to 1.5e-7 absolute (``±inf`` exact).

    Parameters
    ----------
    x : array_like

    Returns
    -------
    ndarray
        Same shape as ``x``.
    """
    z = np.asarray(x, dtype=float) / math.sqrt(2.0)
    a = np.abs(z)
    t = 1.0 / (1.0 + _AS_P * a)
    a1, a2, a3, a4, a5 = _AS_A
    poly = t * (a1 + t * (a2 + t * (a3 + t * (a4 + t * a5))))
    with np.errstate(under="ignore"):
        erf_abs = 1.0 - poly * np.exp(-a * a)
    out: FloatArray = 0.5 * (1.0 + np.copysign(erf_abs, z))
    return out


class _SubTask:
    """The fields of ``task`` that the zone reads, for a subset ``idx`` of its parts."""

    def __init__(self, task: Task, idx: NDArray[np.intp]) -> None:
        self.robot_part_contact = np.asarray(task.robot_part_contact, dtype=float)[idx]
        self.grasp_reach = float(task.grasp_reach)
        self.grasp_half_angle = float(task.grasp_half_angle)


def check_grasp_update(value: Any) -> bool:
    """``grasp_update`` must be a bool (a string ``"false"`` would be truthy).

    Parameters
    ----------
    value : Any

    Returns
    -------
    bool

    Raises
    ------
    TypeError
        If ``value`` is not a bool.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(
            f"grasp_update must be True or False, got {value!r} ({type(value).__name__}); "
            'in JSON write {"grasp_update": true}'
        )
    return bool(value)


def grasp_attempt(
    action: NDArray[np.floating] | None, was_closed: bool, held: int | None
) -> tuple[bool, int | None]:
    """Whether this step closed the gripper, and what it took.

    The environment grasps when the commanded grip is closed (``action[3] > 0``) and the
    gripper was open (:meth:`parts_env.physics.PhysicsWorld._apply_grip`).

    Parameters
    ----------
    action : (4,) array_like or None
        The step's command (None: withheld; no grasp is inferred).
    was_closed : bool
        The gripper flag of the previous observation.
    held : int or None
        The held part of this step's observation.

    Returns
    -------
    attempted : bool
    taken : int or None
        The part taken (None when nothing was, or there was no attempt).
    """
    if action is None or was_closed or not float(np.asarray(action, dtype=float)[3]) > 0.0:
        return False, None
    return True, held


def grasp_zone_probability(
    poses: NDArray[np.floating],
    parts_mean: NDArray[np.floating],
    parts_cov: NDArray[np.floating],
    task: Task | _SubTask,
) -> FloatArray:
    """``P_j(r)``: the probability that part ``j`` lies in the grasp zone of pose ``r``.

    Parameters
    ----------
    poses : (N, 3) array_like
        Robot poses ``[x, y, θ]``.
    parts_mean : (p, 2) array_like
        The parts' belief means.
    parts_cov : (p, 2, 2) array_like
        Their covariances.
    task : Task
        Radii, ``grasp_reach`` and ``grasp_half_angle``.

    Returns
    -------
    (p, N) ndarray
        In ``[0, 1]``; with zero covariances, 1 inside the zone and 0 outside (0.5 exactly on
        its boundary).
    """
    r = np.asarray(poses, dtype=float)
    m = np.asarray(parts_mean, dtype=float)
    c = np.asarray(parts_cov, dtype=float)
    dx = m[:, 0, None] - r[None, :, 0]  # (p, N)
    dy = m[:, 1, None] - r[None, :, 1]
    dist = np.hypot(dx, dy)
    safe = np.maximum(dist, 1e-12)
    ux, uy = dx / safe, dy / safe
    cxx, cxy, cyy = c[:, 0, 0, None], c[:, 0, 1, None], c[:, 1, 1, None]
    along = cxx * ux * ux + 2.0 * cxy * ux * uy + cyy * uy * uy  # uᵀCu
    across = cxx * uy * uy - 2.0 * cxy * ux * uy + cyy * ux * ux  # vᵀCv, v = (−u_y, u_x)
    s_g = np.sqrt(np.maximum(along, 0.0) + _TINY_VAR)
    s_b = np.sqrt(np.maximum(across, 0.0) + _TINY_VAR) / safe
    gap = dist - np.asarray(task.robot_part_contact, dtype=float)[:, None]
    beta = wrap_angle(np.arctan2(dy, dx) - r[None, :, 2])
    h = float(task.grasp_half_angle)
    in_reach = _ndtr((task.grasp_reach - gap) / s_g)
    in_cone = _ndtr((h - beta) / s_b) - _ndtr((-h - beta) / s_b)
    out: FloatArray = np.clip(in_reach * in_cone, 0.0, 1.0)
    return out


def grasp_log_likelihood(
    poses: NDArray[np.floating],
    parts_mean: NDArray[np.floating],
    parts_cov: NDArray[np.floating],
    task: Task | _SubTask,
    taken: int | None,
) -> FloatArray:
    """``log(ε + (1 − ε) L)`` of a grasp outcome at each pose (module docstring).

    Parameters
    ----------
    poses : (N, 3) array_like
        Robot poses at the start of the step.
    parts_mean, parts_cov : (p, 2), (p, 2, 2) array_like
        The parts' beliefs then.
    task : Task
    taken : int or None
        The part taken, or None for a closing that took nothing.

    Returns
    -------
    (N,) ndarray
        At least ``log ε``, at most 0.
    """
    prob = grasp_zone_probability(poses, parts_mean, parts_cov, task)
    if taken is None:
        lik = np.prod(1.0 - prob, axis=0)
    else:
        p = prob.shape[0]
        if not 0 <= int(taken) < p:
            raise ValueError(f"taken must be a part index in [0, {p}), got {taken!r}")
        lik = prob[int(taken)]
    out: FloatArray = np.log(GRASP_FLOOR + (1.0 - GRASP_FLOOR) * lik)
    return out


def _grid(n: tuple[int, int, int]) -> tuple[FloatArray, FloatArray]:
    """Standard-normal Gauss–Hermite nodes ``(M, 3)`` and weights ``(M,)`` (sum 1) on the
    product grid with ``n[k]`` nodes on axis ``k`` (``M = n[0] n[1] n[2]``)."""
    rules = []
    for k in n:
        x, w = np.polynomial.hermite_e.hermegauss(k)
        rules.append((x, w / math.sqrt(2.0 * math.pi)))
    (x0, w0), (x1, w1), (x2, w2) = rules
    nodes = np.stack(np.meshgrid(x0, x1, x2, indexing="ij"), axis=-1).reshape(-1, 3)
    weights = np.einsum("i,j,k->ijk", w0, w1, w2).reshape(-1)
    keep = weights > 1e-12 * weights.max()  # the far tails weigh nothing at double precision
    return nodes[keep], weights[keep] / weights[keep].sum()


_GRID = _grid(GRID_NODES)


def grasp_moment_update(
    mean: NDArray[np.floating],
    cov: NDArray[np.floating],
    parts_mean: NDArray[np.floating],
    parts_cov: NDArray[np.floating],
    task: Task,
    taken: int | None,
) -> tuple[FloatArray, FloatArray]:
    """The Gaussian with the moments of ``N(mean, cov) · (ε + (1 − ε) L)``.

    Integrated on the :data:`GRID_NODES` Gauss–Hermite product grid through the Cholesky
    factor of ``cov`` (the heading about the mean, unwrapped; the returned heading is
    wrapped).

    Parameters
    ----------
    mean : (3,) array_like
        The robot pose belief at the start of the step.
    cov : (3, 3) array_like
        Its covariance (positive definite).
    parts_mean, parts_cov : (p, 2), (p, 2, 2) array_like
    task : Task
    taken : int or None

    Returns
    -------
    mean : (3,) ndarray
    cov : (3, 3) ndarray
        Symmetric.
    """
    m = np.asarray(mean, dtype=float)
    c = np.asarray(cov, dtype=float)
    chol = np.linalg.cholesky(c)
    pm = np.asarray(parts_mean, dtype=float)
    pc = np.asarray(parts_cov, dtype=float)
    # a part out of reach of every grid point (by 8 sd of pose and part; the grid's points
    # lie within 7.5 sd of the mean in x, y) is in the zone of none, to Φ(−8) ≈ 6e-16: it
    # changes no factor and is left out (the taken part always stays)
    spread = 8.0 * (np.sqrt(np.trace(c[:2, :2])) + np.sqrt(np.trace(pc, axis1=1, axis2=2)))
    clear = np.hypot(*(pm - m[:2]).T) - np.asarray(task.robot_part_contact) - task.grasp_reach
    near = clear <= spread
    if taken is not None:
        near[int(taken)] = True
    idx = np.flatnonzero(near)
    sub = None if taken is None else int(np.searchsorted(idx, int(taken)))
    nodes, weights = _GRID
    pts = m + nodes @ chol.T
    lik = grasp_log_likelihood(pts, pm[idx], pc[idx], _SubTask(task, idx), sub)
    w = weights * np.exp(lik)
    w /= w.sum()
    new_mean = w @ pts
    dev = pts - new_mean
    new_cov = (dev * w[:, None]).T @ dev
    new_cov = 0.5 * (new_cov + new_cov.T)
    new_mean[2] = float(wrap_angle(new_mean[2]))
    return new_mean, new_cov
