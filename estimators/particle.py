"""One particle filter for the robot pose, with pluggable proposal and motion model.

The filter (:class:`ParticleFilter`) steps ``B`` independent filters of ``N`` particles as
one array computation. Particles are stored structure-of-arrays, shape ``(B, 3, N)``, so
every reduction runs along the contiguous particle axis and a row of a batch is computed
with exactly the operations it would see alone: **batched stepping equals one-by-one
stepping bit for bit** given the same per-filter generators. RNG: filter ``b`` owns
``rngs[b]`` and draws, per step and in this order, ``(3, N)`` standard normals for the
proposal, ``(N,)`` uniforms if the proposal picks mixture components (the optimal proposal
under the outlier model), ``(3, N)`` more normals if it re-initialises (recovery), then its
resampler's block (:mod:`estimators.resampling`) if it resamples.

Per step (docs/MODEL.md §5.3, seed Table 1):

1. ``f^i = f(x^i_{k−1})`` from the motion model: ``control-input`` ``f(x) = x + τ·u_k``,
   or ``closed-loop`` ``f(x) = x + τ·u(x)`` from a bound callable.
2. Propose and weight (log domain). ``bootstrap``: ``x ~ N(f, Σ_η)``,
   ``Δlog w = log p(z | x)``. ``optimal`` (Doucet et al. 2000):
   ``Σ_k = (Σ_η⁻¹ + Σ_ν⁻¹)⁻¹``, ``m = Σ_k(Σ_η⁻¹ f + Σ_ν⁻¹ z) = f + Σ_k Σ_ν⁻¹ e`` with
   ``e = z − f`` (heading wrapped first), ``x ~ N(m, Σ_k)``,
   ``Δlog w = log N(e; 0, Σ_η + Σ_ν)`` (seed eq. 4-5 with the ``Σ_k`` correction). Under
   the outlier model the optimal density is a two-component mixture, sampled exactly, with
   ``Δlog w = log p(z | x')`` (:class:`OptimalGaussianProposal`); under Student-t noise the
   Gaussian proposal is used with the exact weight ``p(z|x) p(x|x') / q(x|x', z)``.
3. Normalise with log-sum-exp; ``ESS = 1/Σ w²`` (eq. 6).
4. Estimate *before* resampling: weighted mean (heading: circular mean
   ``atan2(Σ w sin θ, Σ w cos θ)``), weighted covariance with wrapped heading residuals.
5. Resample the filters whose ``ESS < threshold·N`` (weights reset to ``1/N``).

Recovery: if every likelihood of a filter is zero or non-finite, or (Gaussian noise only)
no particle explains the reading within ``recovery_sigma`` standard deviations
(Mahalanobis), that filter re-initialises around the observation, ``N(z, Σ_ν)``, and flags
``recovered``. Under the outlier model one reading far from every particle is just an
outlier, and a lost cloud (started from an outlier reading, or left behind by a robot that
a wall stopped) would take every later reading for one too; so a filter re-initialises
when ``lost_after`` consecutive readings each give every particle odds below 1:1000 of
being an inlier *and* agree with one another (each within ``max_step`` plus 4σ of the
previous one: uniform outliers almost never do). A non-finite observation raises
``ValueError``.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.model import command_displacement, floored_cov, parse_observation
from estimators.noise import PoseNoise, _is_diag, diag_or_none, mat_apply, quad_form
from estimators.parts import PartsTracker
from estimators.resampling import Resampler, counts_to_indices, get_resampler
from parts_env.task import Task

__all__ = [
    "BACKENDS",
    "MOTION_MODELS",
    "PROPOSALS",
    "BootstrapProposal",
    "FilterStep",
    "OptimalGaussianProposal",
    "OptimalParticleEstimator",
    "ParticleEstimator",
    "ParticleFilter",
    "SIRParticleEstimator",
    "numba_available",
    "resolve_backend",
]

FloatArray = NDArray[np.float64]
ClosedLoopMap = Callable[[FloatArray], FloatArray]
_TWO_PI = 2.0 * math.pi
_LOG2PI = math.log(_TWO_PI)
_INV_TWO_PI = 1.0 / _TWO_PI


_max = np.maximum.reduce
_min = np.minimum.reduce
_sum = np.add.reduce


def _wrap_inplace(a: FloatArray) -> FloatArray:
    """Wrap angles in place to ``[-π, π]``: ``a − 2π·rint(a / 2π)``.

    Cheaper than the ``mod`` form of ``parts_env.geometry.wrap_angle`` (3× at N = 10⁵);
    it may return ``-π`` where that returns ``π`` (same angle).
    """
    t = a * _INV_TWO_PI
    np.rint(t, out=t)
    t *= _TWO_PI
    a -= t
    return a


# ---------------------------------------------------------------------------- proposals
class BootstrapProposal:
    """``x ~ p(x | x') = N(f, Σ_η)``, weight ``p(z | x)`` (bootstrap SIR)."""

    name = "bootstrap"
    #: uniforms per particle and step the proposal draws (besides its 3 normals)
    n_uniforms = 0

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
        self.chol = np.linalg.cholesky(noise.proc_cov)
        self.prec = np.linalg.inv(noise.meas_cov)
        self.log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(noise.meas_cov)[1])
        self._chol_d = diag_or_none(self.chol)

    def propose(
        self, f: FloatArray, z: FloatArray, eps: FloatArray, u: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Sample and weight.

        Parameters
        ----------
        f : (B, 3, N) ndarray
            Motion-model means.
        z : (B, 3) ndarray
            Observations.
        eps : (B, 3, N) ndarray
            Standard normals.
        u : (B, N) ndarray or None
            Uniforms on [0, 1), needed when :attr:`n_uniforms` is 1 (unused here).

        Returns
        -------
        x : (B, 3, N) ndarray
            New particles (heading not yet wrapped).
        inc : (B, N) ndarray
            Log-weight increments.
        mahal2 : (B, N) ndarray or None
            Squared Mahalanobis distance of the reading (Gaussian noise only).
        """
        x = mat_apply(self.chol, eps, self._chol_d)
        x += f
        e = z[:, :, None] - x
        _wrap_inplace(e[:, 2])
        if self.noise.kind == "gaussian":
            q = quad_form(e, self.prec)
            return x, self.log_norm - 0.5 * q, q
        return x, self.noise.meas_log_lik(e), None


class OptimalGaussianProposal:
    """The optimal importance density for ``z = x + ν`` (docs/MODEL.md §5.3; module docstring).

    Gaussian noise: ``N(m, Σ_k)``, weight ``p(z | x') = N(z − f; 0, Σ_η + Σ_ν)``.

    Outlier noise (``p(z | x) = (1 − ε) N(z; x, Σ_ν) + ε·u``, ``u`` the uniform density of
    an outlier reading): the optimal density ``p(x | x', z) ∝ p(z | x) p(x | x')`` is itself
    a two-component mixture, sampled exactly::

        p(x | x', z) = π₁ N(x; m, Σ_k) + (1 − π₁) N(x; f, Σ_η),
        p(z | x') = (1 − ε) N(z − f; 0, Σ_η + Σ_ν) + ε·u,   π₁ = (1 − ε) N(...) / p(z | x'),

    with the weight ``p(z | x')`` (independent of the sample, as for Gaussian noise). One
    uniform per particle picks the component (:attr:`n_uniforms`). A reading far from every
    particle thus leaves the particles where the motion model put them, instead of pulling
    them a fraction ``Σ_k Σ_ν⁻¹`` of the way towards an outlier.

    Student-t noise (no closed form): the Gaussian ``N(m, Σ_k)`` with the exact weight
    ``p(z | x) p(x | x') / q(x | x', z)``.
    """

    name = "optimal"

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
        self.mixture = noise.kind == "outliers" and noise.outlier_prob > 0
        #: uniforms per particle and step (the mixture's component choice), besides 3 normals
        self.n_uniforms = 1 if self.mixture else 0
        q, r = noise.proc_cov, noise.meas_cov
        qi, ri = np.linalg.inv(q), np.linalg.inv(r)
        self.post_cov = np.linalg.inv(qi + ri)  # Σ_k
        self.post_cov = 0.5 * (self.post_cov + self.post_cov.T)
        self.gain = self.post_cov @ ri  # Σ_k Σ_ν⁻¹: m = f + gain·(z − f)
        self.chol = np.linalg.cholesky(self.post_cov)
        s = q + r
        self.pred_prec = np.linalg.inv(s)
        self.log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(s)[1])
        self.proc_prec = qi
        self.proc_log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(q)[1])
        self.post_log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(self.post_cov)[1])
        self._gain_d = diag_or_none(self.gain)
        self._chol_d = diag_or_none(self.chol)
        self.proc_chol = np.linalg.cholesky(q)
        self._proc_chol_d = diag_or_none(self.proc_chol)
        if self.mixture:
            self._log_inlier, self._log_outlier = noise.outlier_log_terms

    def propose(
        self, f: FloatArray, z: FloatArray, eps: FloatArray, u: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Sample and weight; same contract as :meth:`BootstrapProposal.propose` (``u``:
        ``(B, N)`` uniforms, required under the outlier model)."""
        e = z[:, :, None] - f
        _wrap_inplace(e[:, 2])
        x = mat_apply(self.gain, e, self._gain_d)
        x += f
        x += mat_apply(self.chol, eps, self._chol_d)
        if self.noise.kind == "gaussian":
            q = quad_form(e, self.pred_prec)
            return x, self.log_norm - 0.5 * q, q
        if self.mixture:
            if u is None or u.shape != x[:, 0].shape:
                got = None if u is None else u.shape
                raise ValueError(
                    f"the outlier-mixture proposal needs uniforms u of shape {x[:, 0].shape}, "
                    f"got {got}"
                )
            log_in = self._log_inlier - 0.5 * quad_form(e, self.pred_prec)
            inc = np.logaddexp(log_in, self._log_outlier)  # log p(z | x')
            outlier = u >= np.exp(log_in - inc)  # component 0 with probability 1 − π₁
            if np.count_nonzero(outlier):
                prior = mat_apply(self.proc_chol, eps, self._proc_chol_d)
                prior += f
                np.copyto(x, prior, where=outlier[:, None, :])
            return x, inc, None
        # exact importance weight p(z|x) p(x|x') / q(x|x', z)
        r = z[:, :, None] - x
        _wrap_inplace(r[:, 2])
        dx = x - f
        log_prior = self.proc_log_norm - 0.5 * quad_form(dx, self.proc_prec)
        log_q = self.post_log_norm - 0.5 * (eps[:, 0] ** 2 + eps[:, 1] ** 2 + eps[:, 2] ** 2)
        return x, self.noise.meas_log_lik(r) + log_prior - log_q, None


PROPOSALS: dict[str, type[BootstrapProposal] | type[OptimalGaussianProposal]] = {
    "bootstrap": BootstrapProposal,
    "optimal": OptimalGaussianProposal,
}
MOTION_MODELS: tuple[str, ...] = ("control-input", "closed-loop")


# ---------------------------------------------------------------------------- the filter
@dataclass
class FilterStep:
    """Output of one step of ``B`` filters (all before resampling).

    Attributes
    ----------
    mean : (B, 3) ndarray
    cov : (B, 3, 3) ndarray
    particles : (B, 3, N) ndarray
        The particles the estimate was computed from (structure of arrays).
    weights : (B, N) ndarray
    ess : (B,) ndarray
    resampled : (B,) bool ndarray
    recovered : (B,) bool ndarray
    """

    mean: FloatArray
    cov: FloatArray
    particles: FloatArray
    weights: FloatArray
    ess: FloatArray
    resampled: NDArray[np.bool_]
    recovered: NDArray[np.bool_]


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


BACKENDS: tuple[str, ...] = ("auto", "numpy", "numba")


def numba_available() -> bool:
    """Whether the optional compiled backend (``pip install parts-rearrange[fast]``) is
    importable (checked without importing numba)."""
    return importlib.util.find_spec("numba") is not None


def resolve_backend(backend: str) -> str:
    """``"auto"`` → ``"numba"`` if numba is installed, else ``"numpy"``; validates names.

    Raises
    ------
    ValueError
        For an unknown name, or ``"numba"`` without numba installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "numba" if numba_available() else "numpy"
    if backend == "numba" and not numba_available():
        raise ValueError(
            "backend='numba' needs numba: pip install 'parts-rearrange[fast]' (or numba>=0.59); "
            "or use backend='numpy'"
        )
    return backend


def _kernels() -> Any:
    from estimators import _kernels

    return _kernels


class _BufferPool:
    """Reuse large step arrays once nothing outside the pool references them.

    A fresh multi-megabyte array costs a page fault per 4 KiB page on first touch (about
    0.5 ms for the ``(1, 3, 10⁵)`` particle array on a VM), more than the whole filter
    arithmetic. A pooled array is handed out again only when ``sys.getrefcount`` shows the
    pool holds the sole reference (no earlier ``FilterStep``, ``Estimate`` or view of it is
    alive), so nothing a caller holds is ever overwritten. Small arrays bypass the pool.
    """

    MIN_SIZE = 8192  # elements

    def __init__(self) -> None:
        self._free: dict[tuple[tuple[int, ...], str], list[NDArray[Any]]] = {}

    def empty(self, shape: tuple[int, ...], dtype: Any = np.float64) -> NDArray[Any]:
        if math.prod(shape) < self.MIN_SIZE:
            return np.empty(shape, dtype)
        key = (shape, np.dtype(dtype).str)
        bufs = self._free.setdefault(key, [])
        for i in range(len(bufs)):
            if sys.getrefcount(bufs[i]) == 2:  # the list's reference and the argument's
                return bufs[i]
        a = np.empty(shape, dtype)
        if len(bufs) < 6:
            bufs.append(a)
        return a


class ParticleFilter:
    """``B`` robot-pose particle filters stepped as one ``(B, 3, N)`` computation.

    Parameters
    ----------
    n_particles : int
        ``N`` (>= 1).
    noise : PoseNoise
        Floored covariances and the measurement-noise model.
    proposal : {"optimal", "bootstrap"}
    motion : {"control-input", "closed-loop"}
    resampler : str
        Scheme name (:data:`estimators.resampling.RESAMPLERS`).
    threshold : float
        Resample when ``ESS < threshold · N`` (default 0.5, docs/MODEL.md §5.3); in ``[0, 1]``.
    recovery_sigma : float or None
        Re-initialise when no particle explains a reading within this many standard
        deviations (Gaussian noise); ``None`` only recovers from all-zero likelihoods.
    lost_after : int
        Outlier noise model: re-initialise after this many consecutive readings that no
        particle explains and that agree with one another (module docstring; default 3;
        0 disables).
    max_step : float or None
        The most the robot's position can move in one step (``task.step_length``), for the
        agreement test of ``lost_after``; ``None``: unbounded (any readings agree).
    backend : {"auto", "numpy", "numba"}
        ``numpy`` is the reference implementation; ``numba`` runs the same arithmetic on the
        same random draws in compiled kernels (:mod:`estimators._kernels`; agrees with numpy
        to ~1e-12, batched still equals one-by-one bit for bit); ``auto`` (default) picks
        ``numba`` when it is installed. Under non-Gaussian noise the numba backend uses the
        numpy proposal and compiles the rest.
    """

    def __init__(
        self,
        n_particles: int,
        noise: PoseNoise,
        *,
        proposal: str = "optimal",
        motion: str = "control-input",
        resampler: str = "systematic",
        threshold: float = 0.5,
        recovery_sigma: float | None = 100.0,
        lost_after: int = 3,
        max_step: float | None = None,
        backend: str = "auto",
    ) -> None:
        self.n = _check_positive_int("n_particles", n_particles)
        if isinstance(lost_after, bool) or not isinstance(lost_after, int | np.integer):
            raise TypeError(f"lost_after must be an int >= 0, got {lost_after!r}")
        if lost_after < 0:
            raise ValueError(f"lost_after must be >= 0 (0 disables), got {lost_after}")
        if max_step is not None and not (max_step >= 0):
            raise ValueError(f"max_step must be >= 0 or None, got {max_step!r}")
        if proposal not in PROPOSALS:
            raise ValueError(f"proposal must be one of {sorted(PROPOSALS)}, got {proposal!r}")
        if motion not in MOTION_MODELS:
            raise ValueError(f"motion must be one of {list(MOTION_MODELS)}, got {motion!r}")
        thr = float(threshold)
        if not (0.0 <= thr <= 1.0):
            raise ValueError(f"threshold must be in [0, 1] (a fraction of N), got {threshold!r}")
        if recovery_sigma is not None and not (recovery_sigma > 0):
            raise ValueError(f"recovery_sigma must be > 0 or None, got {recovery_sigma!r}")
        self.backend = resolve_backend(backend)
        self.noise = noise
        self.proposal = PROPOSALS[proposal](noise)
        self.motion = motion
        self.resampler: Resampler = get_resampler(resampler)
        self.threshold = thr
        self.recovery_sigma = recovery_sigma
        self._rec2 = math.inf if recovery_sigma is None else float(recovery_sigma) ** 2
        self.lost_after = int(lost_after)
        self.max_step = max_step
        self._track_loss = noise.kind == "outliers" and noise.outlier_prob > 0 and lost_after > 0
        if self._track_loss:
            self._loss_prec = np.linalg.inv(noise.proc_cov + noise.meas_cov)
            log_in, log_out = noise.outlier_log_terms
            # q beyond which even the best particle's odds of an inlier are below 1:1000
            self._q_lost = 2.0 * (log_in - log_out) + 2.0 * math.log(1000.0)
            pair = 2.0 * noise.meas_cov[:2, :2] + noise.proc_cov[:2, :2]
            reach = (math.inf if max_step is None else float(max_step)) + 4.0 * math.sqrt(
                float(np.linalg.eigvalsh(pair)[-1])
            )
            self._jump2 = reach * reach
        self._unexplained = np.zeros(0, np.int64)
        self._z_last = np.zeros((0, 3))
        self._init_chol = np.linalg.cholesky(noise.meas_cov)
        self._init_chol_d = diag_or_none(self._init_chol)
        self._maps: list[ClosedLoopMap | None] = []
        self.x = np.zeros((0, 3, self.n))
        self.logw = np.zeros((0, self.n))
        self.rngs: list[np.random.Generator] = []
        self._k: Any = None
        if self.backend == "numba":
            self._k = _kernels()
            prop = self.proposal
            self._kgain = prop.gain if isinstance(prop, OptimalGaussianProposal) else np.eye(3)
            self._kprec = prop.pred_prec if isinstance(prop, OptimalGaussianProposal) else prop.prec
            self._kdiag = all(_is_diag(m) for m in (self._kgain, prop.chol, self._kprec))
            self._kopt = isinstance(prop, OptimalGaussianProposal)
            self._klog_norm = float(prop.log_norm)
        self._thr_n = self.threshold * self.n
        self._eps = np.empty((0, 3, self.n))
        self._u: FloatArray | None = None  # the proposal's uniforms (outlier mixture)
        self._eps_fill: list[Callable[[], Any]] = []
        self._gens: Any = None  # numba.typed.List of self.rngs (numba backend)
        self._lnn = -math.log(self.n)
        self._pool = _BufferPool()
        self._marks = np.empty(self.n + 1, np.int64)  # resampling scratch (numba)
        self._one = False  # set by reset()

    def __getstate__(self) -> dict[str, Any]:
        # copy / pickle: the kernels module and the per-generator handles (bound methods,
        # numba's typed list) are rebuilt around the copied generators, never shared
        return {**self.__dict__, "_k": None, "_gens": None, "_eps_fill": []}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.backend == "numba":
            self._k = _kernels()
        if self.rngs:
            self._bind_draws()

    def _draw_proposal(self) -> None:
        """The proposal's draws of this step, in the RNG contract's order per filter:
        ``(3, N)`` normals into ``self._eps``, then ``(N,)`` uniforms into ``self._u`` when
        the proposal picks mixture components."""
        if self._gens is not None:
            self._k.draw_normals(self._gens, self._eps)
        else:
            for fill in self._eps_fill:
                fill()
        if self._u is not None:
            for g, row in zip(self.rngs, self._u, strict=True):
                g.random(out=row)

    def _bind_draws(self) -> None:
        """The proposal's normals for ``self._eps``: one bound ``standard_normal`` per
        filter (numpy), or numba's typed list of the generators (one kernel call)."""
        if self._k is None:
            self._eps_fill = [
                functools.partial(g.standard_normal, out=self._eps[i])
                for i, g in enumerate(self.rngs)
            ]
        else:  # the same draws from the same generators, in one kernel call (_kernels)
            self._gens = self._k.generator_list(self.rngs)

    @property
    def batch(self) -> int:
        """``B``, the number of filters."""
        return self.x.shape[0]

    def bind_closed_loop(self, maps: ClosedLoopMap | Sequence[ClosedLoopMap | None]) -> None:
        """Bind the controller's closed-loop map(s) ``poses (M, 3) -> (M, 3)``.

        One callable (for ``B = 1``) or one per filter.
        """
        if callable(maps):
            self._maps = [maps]
        else:
            self._maps = list(maps)

    # -------------------------------------------------------------------- reset / step
    def reset(self, z0: NDArray[np.floating], rngs: Sequence[np.random.Generator]) -> FilterStep:
        """Draw ``x_0^i ~ N(z_0, Σ_ν)`` for each filter (Table 1, step 1).

        Parameters
        ----------
        z0 : (B, 3) array_like
            First observations.
        rngs : sequence of B Generators
            One per filter; owned by the filter from now on.
        """
        z = self._check_z(z0)
        if len(rngs) != z.shape[0]:
            raise ValueError(f"need one generator per filter: B={z.shape[0]}, got {len(rngs)}")
        self.rngs = list(rngs)
        b = z.shape[0]
        # reused buffer of the proposal's normals and one bound fill per filter
        self._eps = np.empty((b, 3, self.n))
        self._u = np.empty((b, self.n)) if self.proposal.n_uniforms else None
        self._bind_draws()
        self._pooled = 3 * b * self.n >= _BufferPool.MIN_SIZE
        self._scratch = (np.empty((b, self.n)), np.empty(b), np.empty(b, np.int64), np.empty(b))
        self._all_rows = np.ones(b, np.bool_)
        self._one_row = np.zeros(1, np.intp)
        # one filter, small N, Gaussian noise, numba: the lean path of step() (_step_one)
        self._one = (
            b == 1
            and self._k is not None
            and self.noise.kind == "gaussian"
            and self.n <= self.FUSED_MAX_N
            and not self._pooled
        )
        if self._one:
            prop = self.proposal
            self._kc = (
                self._eps, self._kopt, self._kdiag, self._kgain, prop.chol, self._kprec,
                self._klog_norm, self._rec2,
            )  # fmt: skip
            self._zero_d = np.zeros((1, 3))
            self._one_sys = self.resampler.name == "systematic"
        self._unexplained = np.zeros(b, np.int64)
        self._z_last = z.copy()
        self.x = np.empty((b, 3, self.n))
        self._init_rows(np.arange(b), z, self.x)
        self.logw = np.full((b, self.n), self._lnn)
        w = np.full((b, self.n), 1.0 / self.n)
        mean, cov = self._moments(self.x, w)
        return FilterStep(
            mean, cov, self.x, w, np.full(b, float(self.n)), np.zeros(b, bool), np.zeros(b, bool)
        )

    def _init_rows(self, rows: NDArray[np.intp], z: FloatArray, target: FloatArray) -> None:
        eps = np.empty((len(rows), 3, self.n))
        for k, b in enumerate(rows):
            self.rngs[b].standard_normal(out=eps[k])
        x = mat_apply(self._init_chol, eps, self._init_chol_d)
        x += z[rows][:, :, None]
        _wrap_inplace(x[:, 2])
        target[rows] = x

    def _lost_track(self, z: FloatArray, f: FloatArray) -> NDArray[np.bool_]:
        """The outlier model's track-loss test (module docstring): update each filter's
        count of consecutive unexplained, mutually agreeing readings; rows that reach
        ``lost_after`` (their count restarts)."""
        e = z[:, :, None] - f
        _wrap_inplace(e[:, 2])
        unexplained = _min(quad_form(e, self._loss_prec), axis=-1) > self._q_lost
        d = z[:, :2] - self._z_last[:, :2]
        with np.errstate(over="ignore"):  # a reading ~1e154 away: inf, does not agree
            agree = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) <= self._jump2
        c = np.where(unexplained, np.where(agree & (self._unexplained > 0),
                                           self._unexplained + 1, 1), 0)  # fmt: skip
        lost = c >= self.lost_after
        c[lost] = 0
        self._unexplained = c
        self._z_last = z.copy()
        return lost

    def _check_z(self, z: NDArray[np.floating]) -> FloatArray:
        zz = np.asarray(z, dtype=float)
        if zz.ndim != 2 or zz.shape[1] != 3:
            raise ValueError(f"observations must have shape (B, 3) [x, y, θ], got {zz.shape}")
        # a finite sum proves every entry finite (NaN / inf propagate); else check each
        if not math.isfinite(_sum(zz, axis=None)) and not np.isfinite(zz).all():
            raise ValueError(f"observation must be finite, got {zz.tolist()}")
        return zz

    def _delta(self, delta: NDArray[np.floating] | None) -> FloatArray:
        if delta is None:
            raise ValueError("the control-input motion model needs the command displacement")
        d = np.asarray(delta, dtype=float)
        if d.shape != (self.batch, 3):
            raise ValueError(f"delta must have shape ({self.batch}, 3), got {d.shape}")
        return d

    def _predict(self, delta: NDArray[np.floating] | None) -> FloatArray:
        if self.motion == "control-input":
            return self.x + self._delta(delta)[:, :, None]
        if len(self._maps) != self.batch or any(m is None for m in self._maps):
            raise RuntimeError(
                "motion='closed-loop' needs the controller's closed-loop map: call "
                "bind_closed_loop(controller.closed_loop_map) (one per filter) before step(); "
                "or use motion='control-input'"
            )
        f = np.empty_like(self.x)
        for b, fn in enumerate(self._maps):
            assert fn is not None
            out = np.asarray(fn(self.x[b].T), dtype=float)
            if out.shape != (self.n, 3) or not np.all(np.isfinite(out)):
                raise ValueError(
                    f"closed-loop map must return finite poses of shape ({self.n}, 3), "
                    f"got {out.shape}"
                )
            f[b] = out.T
        return f

    def _step_compiled(self, zz: FloatArray, delta: NDArray[np.floating] | None) -> FilterStep:
        """:meth:`step` under Gaussian noise with the numba backend (same draws, same
        order; see :mod:`estimators._kernels`)."""
        bsz, n, k = zz.shape[0], self.n, self._k
        # predict (and validate) before drawing, as the numpy path does
        if self.motion == "control-input":
            d, f, use_f = self._delta(delta), self.x, False
        else:
            d, f, use_f = np.zeros((bsz, 3)), self._predict(delta), True
        self._draw_proposal()
        prop = self.proposal
        new = self._pool.empty if self._pooled else np.empty
        x = new((bsz, 3, n))
        lw = new((bsz, n))  # a separate buffer from logw keeps the loops vectorised
        w = new((bsz, n))
        q, mx, kmax, qmin = self._scratch
        lost = np.empty(bsz, np.bool_)
        mean = np.empty((bsz, 3))
        cov = np.empty((bsz, 3, 3))
        ess = np.empty(bsz)
        common = (
            self.x, f, d, use_f, zz, self._eps, self._kopt, self._kdiag, self._kgain,
            prop.chol, self._kprec, self._klog_norm,
        )  # fmt: skip
        if n <= self.FUSED_MAX_N:
            n_lost = k.step(*common, self._rec2, self.logw, x, lw, q, w, mx, kmax, qmin, lost,
                            mean, cov, ess)  # fmt: skip
        else:
            # large N: numpy's SIMD exp beats the kernel's scalar math.exp
            k.propose(*common, self.logw, x, lw, q, mx, kmax, qmin)
            np.isfinite(mx, out=lost)
            if self._rec2 < math.inf:
                lost &= qmin <= self._rec2
            np.logical_not(lost, out=lost)
            n_lost = int(np.count_nonzero(lost))
        if n_lost:
            # recovery: re-initialise around the reading with uniform weights (lw = mx = 0)
            rows = np.flatnonzero(lost)
            self._init_rows(rows, zz, x)
            lw[rows] = 0.0
            mx[rows] = 0.0
            kmax[rows] = 0
        if n > self.FUSED_MAX_N:
            np.subtract(lw, mx[:, None], out=w)
            np.exp(w, out=w)
            k.moments(x, w, lw, mx, kmax, self._all_rows, mean, cov, ess)
        elif n_lost:
            w[rows] = 1.0  # exp(0 - 0)
            k.moments(x, w, lw, mx, kmax, lost, mean, cov, ess)
        resampled = ess < self._thr_n
        if n_lost:
            resampled &= ~lost
        self.x = x
        self.logw = lw
        if bsz == 1:
            if resampled[0]:
                self._resample_rows(x, w, lw, resampled, self._one_row)
        elif np.count_nonzero(resampled):
            self._resample_rows(x, w, lw, resampled, np.flatnonzero(resampled))
        return FilterStep(mean, cov, x, w, ess, resampled, lost)

    def _step_one(self, zz: FloatArray, delta: NDArray[np.floating] | None) -> FilterStep:
        """:meth:`_step_compiled` for ``B = 1``, ``N <= FUSED_MAX_N`` with fewer Python
        operations: the same kernel call on the same arguments (bit-identical results)."""
        n = self.n
        if self.motion == "control-input":
            d, f, use_f = self._delta(delta), self.x, False
        else:
            d, f, use_f = self._zero_d, self._predict(delta), True
        self._draw_proposal()
        x = np.empty((1, 3, n))
        lw = np.empty((1, n))
        w = np.empty((1, n))
        q, mx, kmax, qmin = self._scratch
        lost = np.empty(1, np.bool_)
        mean = np.empty((1, 3))
        cov = np.empty((1, 3, 3))
        ess = np.empty(1)
        eps, kopt, kdiag, kgain, chol, kprec, lnorm, rec2 = self._kc
        n_lost = self._k.step(self.x, f, d, use_f, zz, eps, kopt, kdiag, kgain, chol, kprec,
                              lnorm, rec2, self.logw, x, lw, q, w, mx, kmax, qmin, lost, mean,
                              cov, ess)  # fmt: skip
        if n_lost:
            # recovery, as in _step_compiled
            rows = self._one_row
            self._init_rows(rows, zz, x)
            lw[rows] = 0.0
            mx[rows] = 0.0
            kmax[rows] = 0
            w[rows] = 1.0
            self._k.moments(x, w, lw, mx, kmax, lost, mean, cov, ess)
            resampled = np.zeros(1, np.bool_)
        else:
            resampled = ess < self._thr_n
        self.x = x
        self.logw = lw
        if resampled[0]:
            if self._one_sys:  # _resample_rows for one row, fewer operations, same result
                u = np.empty(1)
                u[0] = self.rngs[0].random()
                self.x = np.empty((1, 3, n))
                self._k.resample_systematic(x, w, u, resampled, self.x, self._marks)
                lw.fill(self._lnn)
            else:
                self._resample_rows(x, w, lw, resampled, self._one_row)
        return FilterStep(mean, cov, x, w, ess, resampled, lost)

    def _resample_rows(
        self,
        x: FloatArray,
        w: FloatArray,
        lw: FloatArray,
        which: NDArray[np.bool_],
        rows: NDArray[np.intp],
    ) -> None:
        """Resample rows ``rows`` (mask ``which``) of the step's particles into ``self.x``."""
        bsz, n = x.shape[0], self.n
        k = self._k
        if k is not None and self.resampler.name == "systematic":
            u = np.zeros(bsz)
            k.draw_uniforms(self._gens, rows, u)  # u[b] = rngs[b].random(), the scheme's draw
            self.x = self._pool.empty((bsz, 3, n)) if self._pooled else np.empty_like(x)
            k.resample_systematic(x, w, u, which, self.x, self._marks)
        else:
            draws = np.stack([self.resampler.draw(self.rngs[b], n) for b in rows])
            idx = counts_to_indices(self.resampler.counts(w[rows], draws))
            self.x = _gather(x, rows, idx)
        lw[rows] = self._lnn

    #: numba backend: up to this N one fused kernel call per step (``math.exp``); above,
    #: propose / numpy ``exp`` / moments (numpy's SIMD exp is ~5x faster than libm's)
    FUSED_MAX_N = 2048

    def step(self, z: NDArray[np.floating], delta: NDArray[np.floating] | None) -> FilterStep:
        """One predict / weight / estimate / resample step of all ``B`` filters.

        Parameters
        ----------
        z : (B, 3) array_like
            Observations ``[x, y, θ]``.
        delta : (B, 3) array_like or None
            Command displacements ``τ·u_k`` (control-input model; ignored by closed-loop).
        """
        if self._one:
            zz = np.asarray(z, dtype=float)
            if zz.shape == (1, 3):
                a, b, c = zz.tolist()[0]
                if math.isfinite(a + b + c):  # a finite sum proves each finite
                    return self._step_one(zz, delta)
        if self.batch == 0:
            raise RuntimeError("call reset(z0, rngs) before step()")
        zz = self._check_z(z)
        if zz.shape[0] != self.batch:
            raise ValueError(f"observations must have shape ({self.batch}, 3), got {zz.shape}")
        bsz = self.batch
        k = self._k
        if k is not None and self.noise.kind == "gaussian":
            return self._step_compiled(zz, delta)
        f = self._predict(delta)
        self._draw_proposal()
        x, inc, mahal2 = self.proposal.propose(f, zz, self._eps, self._u)
        _wrap_inplace(x[:, 2])
        lw = self.logw
        lw += inc
        if k is not None:
            kmax = np.argmax(lw, axis=-1)
            mx = lw[np.arange(bsz), kmax]
        else:
            mx = _max(lw, axis=-1)
        lost = ~np.isfinite(mx)
        if mahal2 is not None and self._rec2 < math.inf:
            lost |= _min(mahal2, axis=-1) > self._rec2
        if self._track_loss:
            lost |= self._lost_track(zz, f)
        any_lost = bool(np.count_nonzero(lost))
        if any_lost:
            # recovery: re-initialise around the reading with uniform weights (lw = mx = 0)
            rows = np.flatnonzero(lost)
            self._init_rows(rows, zz, x)
            lw[rows] = 0.0
            mx = np.where(lost, 0.0, mx)
            if k is not None:
                kmax[rows] = 0
        w = np.subtract(lw, mx[:, None])
        np.exp(w, out=w)
        if k is not None:
            mean = np.empty((bsz, 3))
            cov = np.empty((bsz, 3, 3))
            ess = np.empty(bsz)
            k.moments(x, w, lw, mx, kmax, self._all_rows, mean, cov, ess)
        else:
            s = _sum(w, axis=-1)[:, None]
            w /= s
            np.log(s, out=s)
            s += mx[:, None]
            lw -= s
            ess = 1.0 / np.einsum("bn,bn->b", w, w)
            mean, cov = self._moments(x, w)
        resampled = ess < self._thr_n
        if any_lost:
            resampled &= ~lost
        self.x = x
        self.logw = lw
        if np.count_nonzero(resampled):
            self._resample_rows(x, w, lw, resampled, np.flatnonzero(resampled))
        return FilterStep(mean, cov, x, w, ess, resampled, lost)

    @staticmethod
    def _moments(x: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        # element-wise products and sums along the particle axis only (bit-stable rows)
        # positions relative to the first particle (as the kernels): exact deviations for a
        # cloud far from the origin
        ref = x[:, :, 0].copy()
        ref[:, 2] = 0.0
        mean = np.einsum("bn,bin->bi", w, x - ref[:, :, None]) + ref
        th = x[:, 2]
        mean[:, 2] = np.arctan2(
            np.einsum("bn,bn->b", w, np.sin(th)), np.einsum("bn,bn->b", w, np.cos(th))
        )
        d = x - mean[:, :, None]
        _wrap_inplace(d[:, 2])
        wd = d * w[:, None, :]
        cov = np.einsum("bin,bjn->bij", wd, d)
        cov += cov.transpose(0, 2, 1)
        cov *= 0.5
        return mean, cov

    @property
    def particles(self) -> FloatArray:
        """Current (post-resampling) particles as ``(B, N, 3)`` (a copy)."""
        return np.ascontiguousarray(self.x.transpose(0, 2, 1))

    @property
    def weights(self) -> FloatArray:
        """Current normalised weights ``(B, N)``."""
        return np.exp(self.logw)


def _gather(x: FloatArray, rows: NDArray[np.intp], idx: NDArray[np.int64]) -> FloatArray:
    """``x`` with rows ``rows`` replaced by their particles ``idx`` (R, N) (a new array)."""
    bsz, _, n = x.shape
    if len(rows) == bsz:
        src, out = x, None
    else:
        src, out = x[rows], x.copy()
    r = len(rows)
    flat = idx[:, None, :] + (np.arange(r * 3) * n).reshape(r, 3, 1)
    new = np.take(src.reshape(-1), flat)
    if out is None:
        return new
    out[rows] = new
    return out


# ---------------------------------------------------------------------------- estimators
class ParticleEstimator:
    """Particle filter for the robot pose plus Kalman filters for the parts (seed §4).

    Parameters
    ----------
    n_particles : int
        ``N`` (default 100, the seed's).
    proposal : {"optimal", "bootstrap"}
    motion : {"control-input", "closed-loop"}
        ``closed-loop`` needs :meth:`bind_closed_loop` (the analytic controller's map).
    resampler : str
        ``systematic`` (default), ``stratified``, ``residual``, ``multinomial``.
    threshold : float
        Resample when ``ESS < threshold · N`` (default 0.5).
    part_model : {"static", "random-walk"}
        Model of a free part (:class:`estimators.parts.PartsTracker`; default static with
        the push model).
    part_process_var : float, optional
        Process variance per axis per step of a free part (default 0 for ``static``,
        ``task.proc_var`` for ``random-walk``).
    recovery_sigma : float or None
        See :class:`ParticleFilter`.
    lost_after : int
        See :class:`ParticleFilter` (outlier noise model; ``max_step`` is the task's
        ``step_length``).
    backend : {"auto", "numpy", "numba"}
        Implementation of the robot filter (see :class:`ParticleFilter`; the parts' filters
        are numpy); ``auto`` (default) uses numba when it is installed.

    Notes
    -----
    The returned covariance's diagonal is floored at ``task.variance_floor`` (a one-particle
    filter has zero spread).
    """

    proposal_name: str = "optimal"

    def __init__(
        self,
        n_particles: int = 100,
        *,
        proposal: Literal["optimal", "bootstrap"] | None = None,
        motion: str = "control-input",
        resampler: str = "systematic",
        threshold: float = 0.5,
        part_model: str = "static",
        part_process_var: float | None = None,
        recovery_sigma: float | None = 100.0,
        lost_after: int = 3,
        backend: str = "auto",
    ) -> None:
        self.n_particles = _check_positive_int("n_particles", n_particles)
        self.backend = resolve_backend(backend)
        self.proposal = self.proposal_name if proposal is None else proposal
        self.options: dict[str, Any] = dict(
            proposal=self.proposal,
            motion=motion,
            resampler=resampler,
            threshold=threshold,
            recovery_sigma=recovery_sigma,
            lost_after=lost_after,
            backend=self.backend,
        )
        # validate now (fail at construction, not at reset; numpy: no kernel load here)
        ParticleFilter(
            self.n_particles,
            PoseNoise(np.eye(3), np.eye(3)),
            **{**self.options, "backend": "numpy"},
        )
        PartsTracker.check_arguments(part_model, part_process_var)
        self.part_model = part_model
        self.part_process_var = part_process_var
        self.motion = motion
        self._map: ClosedLoopMap | None = None
        self._filter: ParticleFilter | None = None
        self._task: Task | None = None
        self._parts: PartsTracker | None = None

    def bind_closed_loop(self, fn: ClosedLoopMap) -> None:
        """Bind the controller's closed-loop map ``poses (M, 3) -> (M, 3)`` (x + τu(x))."""
        if not callable(fn):
            raise TypeError(f"closed_loop_map must be callable, got {type(fn).__name__}")
        self._map = fn
        if self._filter is not None:
            self._filter.bind_closed_loop(fn)

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Draw the initial cloud around the first reading; start the parts' filters."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        self._task = task
        o = parse_observation(obs, task.n_parts)
        self._filter = ParticleFilter(
            self.n_particles,
            PoseNoise.from_task(task),
            max_step=task.step_length,
            **self.options,
        )
        if self._map is not None:
            self._filter.bind_closed_loop(self._map)
        res = self._filter.reset(o.robot[None, :], [rng])
        self._parts = PartsTracker(
            task, model=self.part_model, part_process_var=self.part_process_var
        )
        cov = self._floor(res.cov[0])
        pm, pc = self._parts.reset(o, res.mean[0], cov)
        return self._estimate(res, cov, pm, pc)

    def step(self, action: NDArray[np.floating] | None, obs: dict[str, Any]) -> Estimate:
        """Propagate with the commanded ``action`` (4,), weight by ``obs``, resample.

        ``action=None`` (the command withheld, e.g. a ``command = "withheld"`` suite) is
        accepted by the ``closed-loop`` model, which predicts with the bound map alone; the
        parts' tracker then takes the carried part's displacement from the robot's mean."""
        if self._filter is None or self._task is None or self._parts is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        task = self._task
        o = parse_observation(obs, task.n_parts)
        if action is None and self.motion == "control-input":
            raise ValueError(
                "motion='control-input' needs the commanded action, but this run withholds "
                "it (action=None); use motion='closed-loop'"
            )
        delta = None if action is None else command_displacement(action, task)[None, :]
        res = self._filter.step(o.robot[None, :], delta)
        cov = self._floor(res.cov[0])
        pm, pc = self._parts.step(o, res.mean[0], cov, None if delta is None else delta[0])
        return self._estimate(res, cov, pm, pc)

    def _floor(self, cov: FloatArray) -> FloatArray:
        assert self._task is not None
        return floored_cov(cov, self._task.variance_floor)

    def _estimate(
        self, res: FilterStep, cov: FloatArray, pm: FloatArray, pc: FloatArray
    ) -> Estimate:
        return Estimate(
            robot_mean=res.mean[0],
            robot_cov=cov.copy(),
            parts_mean=pm,
            parts_cov=pc,
            particles=res.particles[0].T,
            weights=res.weights[0],
            ess=float(res.ess[0]),
            resampled=bool(res.resampled[0]),
            recovered=bool(res.recovered[0]),
        )

    @property
    def filter(self) -> ParticleFilter:
        """The underlying robot filter (after ``reset``)."""
        if self._filter is None:
            raise RuntimeError("call reset() first")
        return self._filter


class SIRParticleEstimator(ParticleEstimator):
    """``sir-pf``: bootstrap SIR (proposal = motion model, weight ``p(z | x)``)."""

    proposal_name = "bootstrap"


class OptimalParticleEstimator(ParticleEstimator):
    """``opt-pf``: the seed's filter, optimal Gaussian proposal (eq. 3-5, ``Σ_k`` fix)."""

    proposal_name = "optimal"
