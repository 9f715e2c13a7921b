"""Part tracking shared by the ``kalman``, ``sir-pf`` and ``opt-pf`` estimators.

Each part has a 2-D Gaussian belief ``N(b̂_i, P_i)``, filtered every step in three stages,
batched over the parts (docs/DESIGN.md, "The parts model"):

1. **Predict** by what the world does to a part this step.

   * A *free* part is static (``model="static"``, the default): no process noise. The seed's
     random walk (``model="random-walk"``, variance ``task.proc_var`` per axis per step, no
     push model) stays available; its measured cost is estimates that never converge.
   * The *carried* part (the held flag of the observation is exact) moves rigidly with the
     gripper: ``b ← r̂_{k−1} + Δ_xy + R(Δθ)(b − r̂_{k−1})`` with ``Δ`` the commanded pose
     displacement ``τ·u`` (:func:`estimators.model.command_displacement`); linearised,
     ``P ← R P Rᵀ + (I − R) P_r (I − R)ᵀ + J Σ_η Jᵀ`` with ``P_r`` the robot's previous
     position covariance and ``J = [I₂, ∂R(Δθ)o/∂θ]`` (``o`` the grasp offset). The grasp
     and the release act at the start of a control step (the environment's order), so a part
     taken this step already moves with the gripper and a part released this step is already
     static. That is ``carry_model="rigid"`` (the default): the part's own readings update
     it, the robot's do not.
   * ``carry_model="joint"``: the carried part is the gripper position plus the grasp arm,
     ``b = r + a``, and the tracker filters ``s = [r, a]`` jointly (4-D Gaussian) through the
     carry: started on the grasp step from the robot filter's previous estimate and the
     part's belief (``a = b − r``, the two independent), predicted by ``r ← r + Δ_xy + η_xy``,
     ``a ← R(Δθ + η_θ) a`` (linearised in ``η``), and updated with the robot's position
     reading (``H = [I 0]``) and the part's (``H = [I I]``), each under the task's
     likelihood. Both readings carry the shared actuation noise, so the carried part is
     known from two readings a step; in a translation the filter is exact (a dense solve of
     every reading, tests). Its robot estimate is the tracker's own (the robot filter is
     not changed). It needs the commanded displacement: a step without it (``delta=None``)
     uses the rigid model. Measured on the closed loop at high noise (kalman, p = 6):
     rmse_parts 0.82 against 0.86 for ``rigid``; most carries are a few steps long, so the
     arm's uncertainty at the grasp dominates (docs/ESTIMATORS.md).
   * A free part the robot (or the carried part) may have **pushed** this step: along the
     contact normal ``n`` the push leaves the part at ``max(y, y_p + c)`` (``y`` its
     coordinate along ``n``, ``y_p`` the pusher's, ``c`` the sum of radii; the physics
     resolves the overlap by moving the part). With Gaussian beliefs of the pusher and the
     part this is the maximum of two Gaussians, whose first two moments are Clark's (1961)
     closed form: the mean moves by the expected overlap and the variance along ``n`` becomes
     the maximum's. A part far from every pusher is untouched by this stage (the push
     probability ``Φ(−gap/s)`` is below 1e-9); with exact beliefs the stage is exact (the
     part moves by the overlap). One chain hop: a part that may have been pushed pushes the
     parts next to it.

2. **Update** with the part's reading ``z_i = b_i + ν``, with the same likelihood as the robot
   filter (``task.noise_model``):

   * ``gaussian``: the Kalman update (Joseph form).
   * ``outliers``: the exact posterior of a Gaussian prior under the mixture likelihood
     ``(1 − ε) N(z; b, R) + ε u`` is a two-component mixture (updated / not updated); it is
     collapsed to its mean and covariance. An outlier reading does not drag the part.
   * ``student_t``: the Student-t as a Gaussian scale mixture; the latent precision ``w`` is
     the fixed point of ``E[w] = (ν + 2)/(ν + E[(z − b)ᵀ Λ⁻¹ (z − b)])`` (variational Bayes,
     :data:`T_ITERATIONS` iterations), then the Kalman update with ``R = Λ / E[w]``. A reading
     1e4 off has weight ~1e-7.

3. **Lost track**: when the median of the part's last ``lost_after + 2`` readings is farther
   from the belief than the belief and the median's spread (``π/2 · R/n``) explain (squared
   Mahalanobis distance above :data:`LOST_NIS_WINDOW`, the 1 − 10⁻⁶ quantile of χ²₂), and at
   least ``lost_after`` of those readings agree with the median (within :data:`LOST_NIS`
   under ``R``), the part is re-initialised at the median, ``N(z̃, π/2 · R/lost_after)`` (a
   push the geometry did not predict, or an outlier first reading). The median ignores up to
   two outliers of the window, and outliers, uniform over the sensor range, do not agree with
   one another; a reading that falls back near the old belief by chance does not hide a jump.

Initialisation: ``N(z_{i,0}, R)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.jit import compiled
from estimators.kf import kf_update
from estimators.model import VARIANCE_FLOOR, floored_cov
from parts_env.geometry import wrap_angle
from parts_env.spaces import ObservationParts
from parts_env.task import Task

__all__ = [
    "CARRY_MODELS",
    "LOST_NIS",
    "PART_MODELS",
    "T_ITERATIONS",
    "PartsTracker",
    "clark_max_moments",
]

FloatArray = NDArray[np.float64]

#: Models of a free part: static between contacts, or the seed's random walk.
PART_MODELS: tuple[str, ...] = ("static", "random-walk")
#: Models of the carried part: rigid with the robot filter's estimate, or a joint filter of
#: the gripper position and the grasp arm that reads both the robot and the part.
CARRY_MODELS: tuple[str, ...] = ("rigid", "joint")
#: 0.999 quantile of χ² with 2 degrees of freedom (a reading the belief does not explain).
LOST_NIS = -2.0 * math.log(1e-3)
#: 1 − 1e-6 quantile of χ²₂: the lost-track test on the window median (about one false
#: re-initialisation in 10⁶ part-steps under Gaussian noise).
LOST_NIS_WINDOW = -2.0 * math.log(1e-6)
#: Variance of a sample median relative to the mean's, for Gaussian samples (π/2).
MEDIAN_EFFICIENCY = math.pi / 2.0
#: Fixed-point iterations of the Student-t update's latent precision.
T_ITERATIONS = 5
#: Below this push probability a part is left alone by the push stage.
PUSH_PROB_MIN = 1e-9

#: Observation matrices of the joint carry filter's state ``[r, a]``: the robot's position
#: reading sees ``r``, the carried part's sees ``r + a``.
_H_ROBOT = np.hstack([np.eye(2), np.zeros((2, 2))])
_H_PART = np.hstack([np.eye(2), np.eye(2)])
_SQRT2 = math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _median_axis1(a: FloatArray) -> FloatArray:
    """``np.median(a, axis=1)`` by one sort (the same values; a fraction of the cost)."""
    s = np.sort(a, axis=1)
    n = a.shape[1]
    if n % 2:
        return s[:, n // 2]
    return (s[:, n // 2 - 1] + s[:, n // 2]) / 2.0


def _norm_cdf(x: FloatArray) -> FloatArray:
    flat = np.asarray(x, dtype=float).reshape(-1)
    out = np.array([0.5 * math.erfc(-v / _SQRT2) for v in flat.tolist()])
    return out.reshape(np.shape(x))


def _norm_pdf(x: FloatArray) -> FloatArray:
    return np.asarray(_INV_SQRT2PI * np.exp(-0.5 * np.asarray(x) ** 2), dtype=float)


def clark_max_moments(
    mu_a: FloatArray, var_a: FloatArray, mu_b: FloatArray, var_b: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Mean and variance of ``max(A, B)`` for independent ``A ~ N(μ_a, σ_a²)``,
    ``B ~ N(μ_b, σ_b²)`` (Clark 1961), and ``P(B > A)``, elementwise.

    Parameters
    ----------
    mu_a, var_a, mu_b, var_b : (n,) array_like
        ``var_a + var_b`` must be ``> 0``.

    Returns
    -------
    mean, var, prob_b : (n,) ndarray
    """
    mu_a, var_a = np.asarray(mu_a, dtype=float), np.asarray(var_a, dtype=float)
    mu_b, var_b = np.asarray(mu_b, dtype=float), np.asarray(var_b, dtype=float)
    theta = np.sqrt(var_a + var_b)
    alpha = (mu_a - mu_b) / theta
    pa, pb, ph = _norm_cdf(alpha), _norm_cdf(-alpha), _norm_pdf(alpha)
    mean = mu_a * pa + mu_b * pb + theta * ph
    second = (mu_a**2 + var_a) * pa + (mu_b**2 + var_b) * pb + (mu_a + mu_b) * theta * ph
    return mean, np.maximum(second - mean**2, 0.0), pb


def _push_near_loops(
    dist: FloatArray, contact: FloatArray, var_b: FloatArray, var_p: FloatArray
) -> tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
           FloatArray]:  # fmt: skip
    """numba's source for the near test of :meth:`PartsTracker._push_terms_numpy`, operation
    for operation: the rows whose gap is within 6 sds of contact (their positions), and
    their distance, contact distance, variances (part, pusher) and Clark's ``θ``, ``α``."""
    m = dist.shape[0]
    pos = np.empty(m, dtype=np.intp)
    out = np.empty((6, m))
    k = 0
    for r in range(m):
        theta = np.sqrt(var_b[r] + var_p[r])
        if not (dist[r] - contact[r]) < 6.0 * theta:
            continue
        pos[k] = r
        out[0, k], out[1, k], out[2, k], out[3, k] = dist[r], contact[r], var_b[r], var_p[r]
        out[4, k], out[5, k] = theta, (dist[r] - contact[r]) / theta
        k += 1
    return (
        pos[:k], out[0, :k].copy(), out[1, :k].copy(), out[2, :k].copy(), out[3, :k].copy(),
        out[4, :k].copy(), out[5, :k].copy(),
    )  # fmt: skip


def _push_moments_loops(
    dist: FloatArray,
    contact: FloatArray,
    var_b: FloatArray,
    var_p: FloatArray,
    theta: FloatArray,
    alpha: FloatArray,
    ph: FloatArray,
) -> tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray]:
    """numba's source for :func:`clark_max_moments` given the density ``ph`` (the second half
    of :meth:`PartsTracker._push_terms_numpy`), operation for operation (``erfc`` as
    Python's ``math.erfc``, sums left to right, the clip at 0 as ``np.maximum``): the rows
    kept (push probability above :data:`PUSH_PROB_MIN`), the mean's shift along the normal,
    the variance along it and the probability."""
    m = dist.shape[0]
    keep = np.empty(m, dtype=np.intp)
    out = np.empty((3, m))
    k = 0
    for r in range(m):
        a = alpha[r]
        pa = 0.5 * math.erfc(-a / _SQRT2)
        pb = 0.5 * math.erfc(a / _SQRT2)
        if not pb > PUSH_PROB_MIN:
            continue
        mu_a, mu_b, va, vb, th, h = dist[r], contact[r], var_b[r], var_p[r], theta[r], ph[r]
        mean = mu_a * pa + mu_b * pb + th * h
        second = (mu_a * mu_a + va) * pa + (mu_b * mu_b + vb) * pb + (mu_a + mu_b) * th * h
        v = second - mean * mean
        keep[k] = r
        out[0, k] = mean - mu_a
        out[1, k] = v if (v >= 0.0 or v != v) else 0.0
        out[2, k] = pb
        k += 1
    return keep[:k], out[0, :k].copy(), out[1, :k].copy(), out[2, :k].copy()


def _out_of_reach_loops(
    mean: FloatArray,
    cov: FloatArray,
    idx: NDArray[np.intp],
    x: FloatArray,
    cov_x: FloatArray,
    radius: float,
    radii: FloatArray,
    floor: float,
) -> bool:
    """Whether no part of ``idx`` can pass the near test of
    :meth:`PartsTracker._push_terms_numpy`, ``dist − contact < 6·sqrt(nᵀP n + nᵀC_x n +
    floor)``, by a bound that needs no contact normal: the variance of a 2 × 2 covariance
    ``C`` along any unit vector is at most ``max(C₀₀, C₁₁) + |C₀₁ + C₁₀|/2``. A relative
    margin of 1e-6 (and 1e-12 absolute) covers the round-off of both sides; a NaN anywhere
    answers False, so the full test runs.

    Parameters
    ----------
    mean : (p, 2) ndarray
    cov : (p, 2, 2) ndarray
    idx : (k,) int ndarray
        The parts tested.
    x : (2,) ndarray
        The pusher's mean.
    cov_x : (2, 2) ndarray
    radius : float
        The pusher's radius.
    radii : (p,) ndarray
    floor : float
        The variance floor added to the pusher's variance.
    """
    bound_p = max(cov_x[0, 0], cov_x[1, 1]) + 0.5 * abs(cov_x[0, 1] + cov_x[1, 0]) + floor
    for k in range(idx.shape[0]):
        j = idx[k]
        c = cov[j]
        bound_b = max(c[0, 0], c[1, 1]) + 0.5 * abs(c[0, 1] + c[1, 0])
        reach = 6.0 * math.sqrt((bound_b + bound_p) * (1.0 + 1e-6)) + 1e-12
        gap = math.hypot(mean[j, 0] - x[0], mean[j, 1] - x[1]) - (radius + radii[j])
        if not gap >= reach:
            return False
    return True


def _reach_kernel() -> tuple[Any, ...] | None:
    """The compiled :func:`_out_of_reach_loops`, or None without numba."""
    return compiled(_out_of_reach_loops)


def _medians_explained_loops(
    buf: FloatArray,
    idx: NDArray[np.intp],
    mean: FloatArray,
    cov: FloatArray,
    scale: FloatArray,
    threshold: float,
) -> bool:
    """Whether the window median of every part of ``idx`` lies certainly within the
    lost-track threshold, ``dᵀ (scale + P)⁻¹ d < threshold · (1 − 1e-6)`` with ``d`` the
    median minus the mean, by the 2 × 2 closed form. That is 1e-6 (relative) inside the
    batched test's ``threshold · (1 − 1e-9)``. A covariance that is not safely positive
    definite (``det ≤ 1e-4 · C₀₀ C₁₁``, a correlation above 0.99995, where the closed form
    could lose accuracy) or a NaN answers False, so the exact test runs.

    Parameters
    ----------
    buf : (p, w, 2) ndarray
        The readings' windows (any order: the median sorts).
    idx : (k,) int ndarray
        The parts with a full window.
    mean : (p, 2) ndarray
    cov : (p, 2, 2) ndarray
    scale : (2, 2) ndarray
        The median's covariance, ``π/2 · R / w``.
    threshold : float
    """
    w = buf.shape[1]
    limit = threshold * (1.0 - 1e-6)
    col = np.empty(w)
    for k in range(idx.shape[0]):
        j = idx[k]
        d = np.empty(2)
        for a in range(2):
            for r in range(w):
                col[r] = buf[j, r, a]
            col.sort()
            med = col[w // 2] if w % 2 else (col[w // 2 - 1] + col[w // 2]) / 2.0
            d[a] = med - mean[j, a]
        c00 = scale[0, 0] + cov[j, 0, 0]
        c11 = scale[1, 1] + cov[j, 1, 1]
        c01 = 0.5 * ((scale[0, 1] + cov[j, 0, 1]) + (scale[1, 0] + cov[j, 1, 0]))
        det = c00 * c11 - c01 * c01
        if not (c00 > 0.0 and c11 > 0.0 and det > 1e-4 * (c00 * c11)):
            return False
        d2 = (c11 * d[0] * d[0] - 2.0 * c01 * d[0] * d[1] + c00 * d[1] * d[1]) / det
        if not d2 < limit:
            return False
    return True


def _explained_kernel() -> tuple[Any, ...] | None:
    """The compiled :func:`_medians_explained_loops`, or None without numba."""
    return compiled(_medians_explained_loops)


def _push_kernels() -> tuple[Any, ...] | None:
    """The compiled ``(_push_near_loops, _push_moments_loops)``, or None without numba."""
    return compiled(_push_near_loops, _push_moments_loops)


def _mahalanobis2(v: FloatArray, cov: FloatArray) -> FloatArray:
    """``vᵀ C⁻¹ v`` for ``v (n, 2)``, ``C (n, 2, 2)`` or ``(2, 2)``."""
    c = cov if np.shape(cov) == (len(v), 2, 2) else np.broadcast_to(cov, (len(v), 2, 2))
    return np.asarray(np.einsum("ni,ni->n", v, np.linalg.solve(c, v[..., None])[..., 0]))


class PartsTracker:
    """Gaussian beliefs of the parts under the world's model (module docstring).

    Parameters
    ----------
    task : Task
    model : {"static", "random-walk"}
        Model of a free part between contacts (default static, with the push model).
    part_process_var : float, optional
        Process variance per axis per step of a free part; default 0 for ``static`` and
        ``task.proc_var`` for ``random-walk``.
    lost_after : int
        The lost-track window is ``lost_after + 2`` readings (``0`` disables the rule).
    carry_model : {"rigid", "joint"}
        Model of the carried part (module docstring). ``rigid`` (default): predicted
        rigidly from the robot filter's estimate and updated with the part's reading alone.
        ``joint``: a joint Gaussian of the gripper position and the grasp arm, updated with
        the robot's position reading and the part's (it needs the commanded displacement;
        a step without it falls back to ``rigid``).
    variance_floor : float
        Variance used in place of an exactly zero noise variance (> 0; default
        :data:`~estimators.model.VARIANCE_FLOOR`).

    Attributes
    ----------
    mean : (p, 2) ndarray
    cov : (p, 2, 2) ndarray
    push_prob : (p,) ndarray
        Probability that each part was pushed in the last step (diagnostics).
    held : int or None
        The held part of the last observation.
    """

    def __init__(
        self,
        task: Task,
        *,
        model: str = "static",
        part_process_var: float | None = None,
        lost_after: int = 3,
        carry_model: str = "rigid",
        variance_floor: float = VARIANCE_FLOOR,
    ) -> None:
        self.check_arguments(model, part_process_var, lost_after, carry_model)
        if not (math.isfinite(variance_floor) and variance_floor > 0):
            raise ValueError(f"variance_floor must be a finite float > 0, got {variance_floor!r}")
        self.variance_floor = float(variance_floor)
        self.task = task
        self.model = model
        default_q = 0.0 if model == "static" else task.proc_var
        q = default_q if part_process_var is None else float(part_process_var)
        self.q_free = q * np.eye(2)
        self.push = model == "static"
        self.lost_after = int(lost_after)
        self.r = floored_cov(task.part_meas_cov, self.variance_floor)
        self.r_robot = floored_cov(task.meas_cov, self.variance_floor)[:2, :2].copy()
        self.q_pose = floored_cov(task.proc_cov, self.variance_floor)
        self.carry_model = carry_model
        #: The joint carry filter: (part, mean (4,), cov (4, 4)) of [gripper xy, arm xy].
        self._joint: tuple[int, FloatArray, FloatArray] | None = None
        self.radii = np.asarray(task.radii, dtype=float)
        self.kind = task.noise_model
        lo, hi = task.sensor_low, task.sensor_high
        self._log_u = -math.log(float(np.prod(hi - lo)))
        self._eps = float(task.outlier_prob) if self.kind == "outliers" else 0.0
        self._dof = float(task.student_t_dof)
        p = task.n_parts
        self.mean = np.zeros((p, 2))
        self.cov = np.zeros((p, 2, 2))
        self.push_prob = np.zeros(p)
        self.held: int | None = None
        self._robot_prev = np.zeros(3)
        self._robot_cov_prev = np.zeros((3, 3))
        self._reset_window(p)

    @staticmethod
    def check_arguments(
        model: str,
        part_process_var: float | None,
        lost_after: int = 3,
        carry_model: str = "rigid",
    ) -> None:
        """Raise ``ValueError`` on arguments the tracker would refuse (estimators check their
        keywords at construction with it, before any task exists)."""
        if carry_model not in CARRY_MODELS:
            raise ValueError(f"carry_model must be one of {CARRY_MODELS}, got {carry_model!r}")
        if model not in PART_MODELS:
            raise ValueError(f"model must be one of {PART_MODELS}, got {model!r}")
        if part_process_var is not None and not (
            math.isfinite(part_process_var) and part_process_var >= 0
        ):
            raise ValueError(f"part_process_var must be a float >= 0, got {part_process_var!r}")
        if int(lost_after) != lost_after or lost_after < 0:
            raise ValueError(f"lost_after must be an int >= 0, got {lost_after!r}")

    def reset(
        self, obs: ObservationParts, robot_mean: FloatArray, robot_cov: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Initialise every part at ``N(z_{j,0}, R)`` (``R`` the floored part measurement
        covariance).

        Parameters
        ----------
        obs : ObservationParts
            The first observation (:func:`estimators.model.parse_observation`).
        robot_mean : (3,) ndarray
            The robot filter's initial mean (kept for the first step's carried part).
        robot_cov : (3, 3) ndarray
            Its covariance.

        Returns
        -------
        mean : (p, 2) ndarray
        cov : (p, 2, 2) ndarray
            Copies (the tracker keeps its own).
        """
        self.mean = np.array(obs.parts, dtype=float)
        self.cov = np.broadcast_to(self.r, (*self.mean.shape, 2)).copy()
        self.push_prob = np.zeros(len(self.mean))
        self.held = obs.held
        self._robot_prev = np.array(robot_mean, dtype=float)
        self._robot_cov_prev = np.array(robot_cov, dtype=float)
        self._joint = None
        self._reset_window(len(self.mean))
        return self.mean.copy(), self.cov.copy()

    def _reset_window(self, p: int) -> None:
        """Empty the lost-track windows: a ring buffer of the last ``lost_after + 2`` readings
        of every part (``_lost_buf[:, _lost_pos]`` is written next), and the number of
        readings each part's window holds (a part re-initialised starts a new window)."""
        self._lost_buf = np.zeros((p, self.lost_after + 2, 2))
        self._lost_count = np.zeros(p, dtype=np.intp)
        self._lost_pos = 0

    def _window(self, j: int) -> FloatArray:
        """Part ``j``'s window of readings, oldest first, ``(count, 2)``."""
        window = self.lost_after + 2
        n = int(self._lost_count[j])
        order = (self._lost_pos - n + np.arange(n)) % window
        return self._lost_buf[j, order]

    def step(
        self,
        obs: ObservationParts,
        robot_mean: FloatArray,
        robot_cov: FloatArray,
        delta: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """One step: predict (free, carried, pushed), update with the readings, lost track.

        Parameters
        ----------
        obs : ObservationParts
            This step's observation (the held flag and the parts' readings are used).
        robot_mean : (3,) ndarray
            The robot filter's posterior mean after this step's update.
        robot_cov : (3, 3) ndarray
        delta : (3,) ndarray, optional
            The commanded pose displacement ``τ·u`` of this step; default the change of the
            robot's mean (for estimators that are not given the command).

        Returns
        -------
        mean : (p, 2) ndarray
        cov : (p, 2, 2) ndarray
        """
        robot_mean = np.asarray(robot_mean, dtype=float)
        robot_cov = np.asarray(robot_cov, dtype=float)
        if delta is None:
            d = robot_mean - self._robot_prev
            d[2] = float(wrap_angle(d[2]))
        else:
            d = np.asarray(delta, dtype=float)
        held = obs.held
        self.held = held
        self.cov = self.cov + self.q_free
        joint = held is not None and self.carry_model == "joint" and delta is not None
        if held is not None and joint:
            self._predict_joint(held, d)
        elif held is not None:
            self._predict_carried(held, d, robot_cov)
        if not joint:
            self._joint = None
        self.push_prob = np.zeros(len(self.mean))
        if self.push:
            self._predict_pushes(held, robot_mean, robot_cov)
        z = np.asarray(obs.parts, dtype=float)
        self._update(z)
        if held is not None and joint:
            self._update_joint(held, np.asarray(obs.robot[:2], dtype=float), z[held])
        self._robot_prev = robot_mean.copy()
        self._robot_cov_prev = robot_cov.copy()
        return self.mean.copy(), self.cov.copy()

    # ------------------------------------------------------------------ predict
    def _predict_carried(self, i: int, d: FloatArray, robot_cov: FloatArray) -> None:
        """Rigid motion of the carried part ``i`` with the gripper (module docstring)."""
        o = self.mean[i] - self._robot_prev[:2]
        c, s = math.cos(d[2]), math.sin(d[2])
        o_new = np.array([c * o[0] - s * o[1], s * o[0] + c * o[1]])
        self.mean[i] = self._robot_prev[:2] + d[:2] + o_new
        jac = np.array([[1.0, 0.0, -o_new[1]], [0.0, 1.0, o_new[0]]])
        rot = np.array([[c, -s], [s, c]])
        # b' = r + Δ + R (b − r): the part's uncertainty turns with the gripper; the robot's
        # (previous) position error enters through (I − R), the actuation noise through J
        keep = np.eye(2) - rot
        cov = (
            rot @ self.cov[i] @ rot.T
            + keep @ self._robot_cov_prev[:2, :2] @ keep.T
            + jac @ self.q_pose @ jac.T
        )
        self.cov[i] = 0.5 * (cov + cov.T)

    def _predict_joint(self, i: int, d: FloatArray) -> None:
        """Predict the joint carry filter of part ``i`` (module docstring), started from the
        robot filter's previous estimate and the part's belief on the first step of a carry,
        and write its marginal of the part (gripper + arm) to the part's belief.

        State ``s = [r, a]``: the gripper position and the arm ``a = b − r`` in the world
        frame. ``r ← r + Δ_xy + η_xy``, ``a ← R(Δθ + η_θ) a``; linearised in ``η``,
        ``F = diag(I, R)`` and ``G = [[I₂, 0], [0, ∂(R a)/∂θ]]`` on ``Σ_η``."""
        if self._joint is None or self._joint[0] != i:
            mean, cov = self._joint_start(i, self._robot_prev[:2], self._robot_cov_prev[:2, :2])
        else:
            _, mean, cov = self._joint
        c, s = math.cos(d[2]), math.sin(d[2])
        rot = np.array([[c, -s], [s, c]])
        f = np.eye(4)
        f[2:, 2:] = rot
        arm = rot @ mean[2:]
        g = np.zeros((4, 3))
        g[0, 0] = g[1, 1] = 1.0
        g[2, 2], g[3, 2] = -arm[1], arm[0]
        mean = np.concatenate([mean[:2] + d[:2], arm])
        cov = f @ cov @ f.T + g @ self.q_pose @ g.T
        cov = 0.5 * (cov + cov.T)
        self._joint = (i, mean, cov)
        self._joint_to_part()

    def _update_joint(self, i: int, z_robot: FloatArray, z_part: FloatArray) -> None:
        """Update the joint carry filter with the robot's position reading (``H = [I 0]``)
        and the carried part's (``H = [I I]``), one after the other (independent noises),
        each with the task's likelihood; then the part's belief is its marginal. A part the
        lost-track rule re-initialised this step restarts the arm from its new belief."""
        assert self._joint is not None
        _, mean, cov = self._joint
        if self.lost_after and self._lost_count[i] == 0:
            mean, cov = self._joint_start(i, mean[:2], cov[:2, :2])
        m, c = mean[None], cov[None]
        m, c = self._likelihood_update(m, c, z_robot[None], self.r_robot, _H_ROBOT)
        m, c = self._likelihood_update(m, c, z_part[None], self.r, _H_PART)
        self._joint = (i, m[0], c[0])
        self._joint_to_part()

    def _joint_start(self, i: int, r: FloatArray, p_r: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The joint state ``[r, a = b − r]`` of the gripper ``N(r, P_r)`` and part ``i``'s
        belief ``N(b, P_b)``, the two independent: mean ``(4,)`` and covariance
        ``[[P_r, −P_r], [−P_r, P_b + P_r]]``."""
        mean = np.concatenate([r, self.mean[i] - r])
        return mean, np.block([[p_r, -p_r], [-p_r, self.cov[i] + p_r]])

    def _joint_to_part(self) -> None:
        """The carried part's belief: the joint filter's marginal of ``r + a``."""
        assert self._joint is not None
        i, mean, cov = self._joint
        self.mean[i] = _H_PART @ mean
        c = _H_PART @ cov @ _H_PART.T
        self.cov[i] = 0.5 * (c + c.T)

    def _predict_pushes(
        self, held: int | None, robot_mean: FloatArray, robot_cov: FloatArray
    ) -> None:
        """The push stage: the robot and the carried part, then one chain hop."""
        free = np.ones(len(self.mean), dtype=bool)
        if held is not None:
            free[held] = False
        pushers = [(robot_mean[:2], robot_cov[:2, :2], float(self.task.robot_radius))]
        if held is not None:
            pushers.append((self.mean[held].copy(), self.cov[held].copy(), float(self.radii[held])))
        for x, cov, radius in pushers:
            self._push_from(x, cov, radius, free)
        first = np.flatnonzero(free & (self.push_prob > 1e-3))
        for j in first:
            others = free.copy()
            others[j] = False
            self._push_from(self.mean[j].copy(), self.cov[j].copy(), float(self.radii[j]), others)

    def _push_from(
        self, x: FloatArray, cov_x: FloatArray, radius: float, which: NDArray[np.bool_]
    ) -> None:
        """Apply the push of a disk at ``x`` (belief ``N(x, cov_x)``) to the parts ``which``."""
        idx = np.flatnonzero(which)
        if idx.size == 0 or self._out_of_reach(x, cov_x, radius, idx):
            return
        kernels = _push_kernels()
        if kernels is None:
            terms = self._push_terms_numpy(x, cov_x, radius, idx)
        else:
            terms = self._push_terms_compiled(kernels, x, cov_x, radius, idx)
        if terms is not None:
            self._apply_pushes(*terms)

    def _out_of_reach(
        self, x: FloatArray, cov_x: FloatArray, radius: float, idx: NDArray[np.intp]
    ) -> bool:
        """Whether every part of ``idx`` certainly fails the push stage's near test
        (:func:`_out_of_reach_loops`, compiled when numba is installed), so that
        :meth:`_push_terms_numpy` and :meth:`_push_terms_compiled` would return None and
        skipping them leaves every bit of the beliefs as it was."""
        kernels = _reach_kernel()
        fn = _out_of_reach_loops if kernels is None else kernels[0]
        return bool(fn(self.mean, self.cov, idx, x, cov_x, radius, self.radii, self.variance_floor))

    def _push_geometry(
        self, x: FloatArray, cov_x: FloatArray, radius: float, idx: NDArray[np.intp]
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Distance, contact distance, contact normal ``n`` and the variances along ``n`` of
        the parts ``idx`` (part, pusher + floor) from a pusher at ``x``. numpy on both paths:
        the einsums' summation order depends on the shapes (numpy's iterator), so a
        compiled copy could not promise their bits."""
        off = self.mean[idx] - x
        dist = np.hypot(off[:, 0], off[:, 1])
        contact = radius + self.radii[idx]
        n = np.where(dist[:, None] > 1e-12, off / np.maximum(dist, 1e-12)[:, None], [1.0, 0.0])
        var_b = np.einsum("ni,nij,nj->n", n, self.cov[idx], n)
        var_p = np.einsum("ni,ij,nj->n", n, cov_x, n) + self.variance_floor
        return dist, contact, n, var_b, var_p

    def _push_terms_numpy(
        self, x: FloatArray, cov_x: FloatArray, radius: float, idx: NDArray[np.intp]
    ) -> tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """The reference: the parts of ``idx`` the push may move (index, contact normal ``n``,
        the mean's shift along ``n``, the variance along ``n``, the push probability), or
        None."""
        dist, contact, n, var_b, var_p = self._push_geometry(x, cov_x, radius, idx)
        s = np.sqrt(var_b + var_p)
        near = (dist - contact) < 6.0 * s  # Φ(−6) ≈ 1e-9
        if not np.any(near):
            return None
        idx, n, dist, contact = idx[near], n[near], dist[near], contact[near]
        var_b, var_p = var_b[near], var_p[near]
        # coordinates along n from the pusher: the part at y = dist, the pushing face at contact
        mean_n, var_n, prob = clark_max_moments(dist, var_b, contact, var_p)
        keep = prob > PUSH_PROB_MIN
        if not np.any(keep):
            return None
        return idx[keep], n[keep], (mean_n - dist)[keep], var_n[keep], prob[keep]

    def _push_terms_compiled(
        self,
        kernels: tuple[Any, Any],
        x: FloatArray,
        cov_x: FloatArray,
        radius: float,
        idx: NDArray[np.intp],
    ) -> tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """:meth:`_push_terms_numpy` with its near test and Clark's moments in two numba
        kernels (:func:`_push_near_loops`, :func:`_push_moments_loops`) around numpy's
        ``exp`` (the normal density, on the same array as the reference's): the same bits."""
        near_fn, moments_fn = kernels
        dist, contact, n, var_b, var_p = self._push_geometry(x, cov_x, radius, idx)
        pos, dist, contact, var_b, var_p, theta, alpha = near_fn(dist, contact, var_b, var_p)
        if not len(pos):
            return None
        ph = _norm_pdf(alpha)
        keep, shift, var_n, prob = moments_fn(dist, contact, var_b, var_p, theta, alpha, ph)
        if not len(keep):
            return None
        sel = pos[keep]
        return idx[sel], n[sel], shift, var_n, prob

    def _apply_pushes(
        self,
        idx: NDArray[np.intp],
        n: FloatArray,
        shift: FloatArray,
        var_n: FloatArray,
        prob: FloatArray,
    ) -> None:
        """The pushed parts' new beliefs (``idx`` distinct): the mean moves by ``shift``
        along ``n``, the variance along ``n`` becomes ``var_n``, the n–t covariance shrinks
        by ``1 − prob`` (bounded to keep the matrix positive semi-definite), and a slip of
        ``prob · proc_var`` is added on both axes.

        Batched over the parts as stacked 2 × 2 products: numpy's matmul makes the same BLAS
        call on each matrix of a stack as on a lone matrix with the same strides, and the
        clamps use ``np.where`` in the order of Python's ``min``/``max``, so every part's
        belief has the bits of the former per-part loop (tests)."""
        basis = np.empty((len(n), 2, 2))  # rows n, t = (−n_y, n_x)
        basis[:, 0] = n
        basis[:, 1, 0] = -n[:, 1]
        basis[:, 1, 1] = n[:, 0]
        basis_t = np.swapaxes(basis, 1, 2)
        c_nt = basis @ self.cov[idx] @ basis_t
        pnt = c_nt[:, 0, 1] * (1.0 - prob)
        var_t = c_nt[:, 1, 1]
        prod = var_n * var_t
        bound = np.sqrt(np.where(0.0 > prod, 0.0, prod))  # sqrt(max(prod, 0))
        pnt = np.where(pnt < bound, pnt, bound)  # min(bound, pnt)
        pnt = np.where(pnt > -bound, pnt, -bound)  # max(-bound, pnt)
        slip = prob * self.task.proc_var
        new = np.empty_like(c_nt)
        new[:, 0, 0] = var_n + slip
        new[:, 0, 1] = pnt
        new[:, 1, 0] = pnt
        new[:, 1, 1] = var_t + slip
        self.mean[idx] = self.mean[idx] + shift[:, None] * n
        c = basis_t @ new @ basis
        self.cov[idx] = 0.5 * (c + np.swapaxes(c, 1, 2))
        old = self.push_prob[idx]
        self.push_prob[idx] = np.where(prob > old, prob, old)  # max(old, prob)

    # ------------------------------------------------------------------ update
    def _update(self, z: FloatArray) -> None:
        self.mean, self.cov = self._likelihood_update(self.mean, self.cov, z, self.r)
        if self.lost_after:
            self._lost_track(z)

    def _likelihood_update(
        self,
        m: FloatArray,
        c: FloatArray,
        z: FloatArray,
        r: FloatArray,
        h: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Readings ``z = H s + ν`` (``H = I`` when ``h`` is None) of a stack of Gaussian
        states ``(n, d)``, ``(n, d, d)`` under the task's likelihood (module docstring,
        stage 2); ``z`` is ``(n, 2)``, ``r`` ``(2, 2)``, ``h`` ``(2, d)``."""
        if self.kind == "student_t":
            return self._update_student_t(m, c, z, r, h)
        if self.kind == "outliers" and self._eps > 0:
            return self._update_outliers(m, c, z, r, h)
        return kf_update(m, c, z, r, observation=h)

    def _update_outliers(
        self, m: FloatArray, c: FloatArray, z: FloatArray, r: FloatArray, h: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        if h is None:
            nis = _mahalanobis2(z - m, c + r)
            s = c + r
        else:
            s = h @ c @ h.T + r
            nis = _mahalanobis2(z - m @ h.T, s)
        log_in = (
            math.log1p(-self._eps)
            - math.log(2.0 * math.pi)
            - 0.5 * np.log(np.linalg.det(s))
            - 0.5 * nis
        )
        log_out = math.log(self._eps) + self._log_u
        pi_in = 1.0 / (1.0 + np.exp(np.clip(log_out - log_in, -700.0, 700.0)))
        um, uc = kf_update(m, c, z, r, observation=h)
        w = pi_in[:, None]
        mean = w * um + (1.0 - w) * m
        du, dm = um - mean, m - mean
        cov = w[..., None] * (uc + np.einsum("ni,nj->nij", du, du)) + (1.0 - w)[..., None] * (
            c + np.einsum("ni,nj->nij", dm, dm)
        )
        return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))

    def _update_student_t(
        self, m: FloatArray, c: FloatArray, z: FloatArray, r: FloatArray, h: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        nu = self._dof
        scale = r * (nu - 2.0) / nu  # Λ: the t's scale matrix for variance R
        inv_scale = np.linalg.inv(scale)
        w = np.ones(len(z))
        for _ in range(T_ITERATIONS):
            r_eff = scale[None] / w[:, None, None]
            um, uc = kf_update(m, c, z, r_eff, observation=h)
            if h is None:
                e, ucz = z - um, uc
            else:
                e, ucz = z - um @ h.T, h @ uc @ h.T
            d2 = np.einsum("ni,ij,nj->n", e, inv_scale, e) + np.einsum("ij,nji->n", inv_scale, ucz)
            w = (nu + 2.0) / (nu + d2)
        return um, uc

    def _all_explained(self, idx: NDArray[np.intp], median_cov: FloatArray) -> bool:
        """Whether every window median of the parts ``idx`` is certainly explained by its
        belief (:func:`_medians_explained_loops`, compiled when numba is installed; the
        median's covariance ``median_cov`` is ``π/2 · R / window``): then the batched test
        of :meth:`_lost_track` would pass no part on, and skipping it changes nothing."""
        kernels = _explained_kernel()
        fn = _medians_explained_loops if kernels is None else kernels[0]
        return bool(fn(self._lost_buf, idx, self.mean, self.cov, median_cov, LOST_NIS_WINDOW))

    def _lost_track(self, z: FloatArray) -> None:
        """Re-initialise a part whose last ``lost_after + 2`` readings have a median that the
        belief does not explain (module docstring).

        The median test runs batched over the parts with a full window; only a part that
        passes it (or lies within round-off of the threshold) goes through the exact
        per-part decision below, so the decisions are those of the per-part test. The
        windows live in one ring buffer: the batched median sorts each window, so the order
        of its readings does not matter; the per-part decision reads them oldest first."""
        window = self.lost_after + 2
        self._lost_buf[:, self._lost_pos] = z
        self._lost_pos = (self._lost_pos + 1) % window
        np.minimum(self._lost_count + 1, window, out=self._lost_count)
        idx = np.flatnonzero(self._lost_count == window)
        if not idx.size:
            return
        median_cov = MEDIAN_EFFICIENCY * self.r / window
        if self._all_explained(idx, median_cov):
            return
        med_all = _median_axis1(self._lost_buf[idx])
        cov_all = median_cov + self.cov[idx]
        d2_all = _mahalanobis2(med_all - self.mean[idx], cov_all)
        for j in idx[d2_all > LOST_NIS_WINDOW * (1.0 - 1e-9)]:
            readings = self._window(j)
            med = np.median(readings, axis=0)
            cov = median_cov + self.cov[j]
            d = med - self.mean[j]
            if float(d @ np.linalg.solve(cov, d)) <= LOST_NIS_WINDOW:
                continue
            # the readings that agree with the median (outliers, uniform over the sensor
            # range, do not cluster): at least lost_after of them, else no decision
            near = readings[_mahalanobis2(readings - med, self.r) <= LOST_NIS]
            if len(near) < self.lost_after:
                continue
            # and their mean too is unexplained (two outliers can shift a median of inliers)
            d = near.mean(axis=0) - self.mean[j]
            if float(d @ np.linalg.solve(self.r / len(near) + self.cov[j], d)) <= LOST_NIS_WINDOW:
                continue
            self.mean[j] = med
            self.cov[j] = MEDIAN_EFFICIENCY * self.r / self.lost_after
            self._lost_count[j] = 0
