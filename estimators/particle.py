"""One particle filter for the robot pose, with pluggable proposal and motion model.

The filter (:class:`ParticleFilter`) steps ``B`` independent filters of ``N`` particles as
one array computation. Particles are stored structure-of-arrays, shape ``(B, 3, N)``, so
every reduction runs along the contiguous particle axis and a row of a batch is computed
with exactly the operations it would see alone: **batched stepping equals one-by-one
stepping bit for bit** given the same per-filter generators. RNG: filter ``b`` owns
``rngs[b]`` and draws, per step and in this order, ``(3, N)`` standard normals for the
proposal, ``(N,)`` uniforms if the proposal picks mixture components (the optimal proposal
under the outlier model), ``(3, N)`` standard gammas if it draws latent precisions (the
optimal proposal under Student-t noise), ``(3, N)`` more normals if it re-initialises
(recovery), then its resampler's block (:mod:`estimators.resampling`) if it resamples.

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
   t is a Gaussian scale mixture: latent precisions are drawn first, then the Gaussian
   optimal proposal given them, with the exact weight of the pair (an outlier reading
   cannot pull the cloud).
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
from dataclasses import dataclass, field, replace
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.grasp import check_grasp_update, grasp_attempt, grasp_log_likelihood
from estimators.model import (
    VARIANCE_FLOOR,
    command_displacement,
    floored_cov,
    parse_observation,
)
from estimators.noise import PoseNoise, _is_diag, diag_or_none, mat_apply, quad_form
from estimators.parts import PartsTracker
from estimators.resampling import Resampler, counts_to_indices, get_resampler
from parts_env.geometry import wrap_angle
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
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
ClosedLoopMap = Callable[[FloatArray], FloatArray]
_TWO_PI = 2.0 * math.pi
_LOG2PI = math.log(_TWO_PI)


_max = np.maximum.reduce
_min = np.minimum.reduce
_sum = np.add.reduce


# ---------------------------------------------------------------------------- proposals
class BootstrapProposal:
    """``x ~ p(x | x') = N(f, Σ_η)``, weight ``p(z | x)`` (bootstrap SIR)."""

    name = "bootstrap"
    #: uniforms per particle and step the proposal draws (besides its 3 normals)
    n_uniforms = 0
    #: shape of the ``(3,)`` standard-gamma draws per particle and step (None: none drawn)
    gamma_shape: float | None = None

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
        self.chol = np.linalg.cholesky(noise.proc_cov)
        self.prec = np.linalg.inv(noise.meas_cov)
        self.log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(noise.meas_cov)[1])
        self._chol_d = diag_or_none(self.chol)

    def propose(
        self,
        f: FloatArray,
        z: FloatArray,
        eps: FloatArray,
        u: FloatArray | None = None,
        g: FloatArray | None = None,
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
        g : (B, 3, N) ndarray or None
            Standard-gamma draws of shape :attr:`gamma_shape`, needed when it is set
            (unused here).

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
        wrap_angle(e[:, 2], out=e[:, 2])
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

    Student-t noise (each axis ``a`` of ``ν`` a Student-t with ``dof`` degrees of freedom
    and scale ``s_a² = σ_a² (dof − 2) / dof``): the t as a Gaussian scale mixture,
    ``ν_a | λ_a ~ N(0, s_a² / λ_a)``, ``λ_a ~ Gamma(dof/2, rate dof/2)``. Each particle
    draws its latent precisions from ``q(λ_a) = Gamma((dof + 1)/2, rate dof/2 + e_a²/(2 s_a²))``
    (``e = z − f``; the exact posterior of ``λ_a`` when ``Σ_η = 0``), then ``x`` from the
    Gaussian optimal proposal given ``λ`` (per axis: variance ``q_a r_a / (q_a + r_a)``,
    gain ``q_a / (q_a + r_a)``, ``r_a = s_a² / λ_a``), and carries the exact importance
    weight of the pair ``(x, λ)``::

        Δlog w = Σ_a log N(e_a; 0, q_a + r_a) + log p(λ_a) − log q(λ_a).

    A far reading makes ``λ`` small, so it barely moves the particles (a Gaussian proposal
    is pulled a fraction ``Σ_k Σ_ν⁻¹`` of the way to it); with ``Σ_η = 0`` the weight is the
    Student-t density itself. Needs diagonal ``Σ_η`` and ``Σ_ν`` (a task's always are); draws
    ``(3,)`` standard gammas per particle and step (:attr:`gamma_shape`).
    """

    name = "optimal"

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
        self.mixture = noise.kind == "outliers" and noise.outlier_prob > 0
        #: uniforms per particle and step (the mixture's component choice), besides 3 normals
        self.n_uniforms = 1 if self.mixture else 0
        #: shape of the standard gammas per particle, axis and step (Student-t noise only)
        self.gamma_shape: float | None = None
        if noise.kind == "student_t":
            self._init_scale_mixture(noise)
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

    def _init_scale_mixture(self, noise: PoseNoise) -> None:
        """Constants of the Student-t scale-mixture proposal (class docstring)."""
        if not noise.diagonal:
            raise ValueError(
                "the Student-t scale-mixture proposal needs diagonal process and measurement "
                f"covariances, got proc_cov={noise.proc_cov.tolist()}, "
                f"meas_cov={noise.meas_cov.tolist()}"
            )
        nu = float(noise.dof)
        self.gamma_shape = 0.5 * (nu + 1.0)
        #: (3, 1) per-axis constants: process variance, t scale², prior rate
        self._t_q = np.diag(noise.proc_cov).copy()[:, None]
        self._t_s2 = (np.diag(noise.meas_cov) * (nu - 2.0) / nu)[:, None]
        self._t_rate0 = 0.5 * nu
        # c of log p(λ) − log q(λ) = c − α' log β' − ½ log λ + λ e²/(2 s²) (the gamma terms)
        alpha, alpha1 = 0.5 * nu, self.gamma_shape
        self._t_const = 3 * (
            alpha * math.log(self._t_rate0) - math.lgamma(alpha) + math.lgamma(alpha1)
        )

    def _propose_scale_mixture(
        self, f: FloatArray, e: FloatArray, eps: FloatArray, g: FloatArray | None
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The Student-t proposal (class docstring); ``e = z − f`` wrapped, ``g`` the
        ``(B, 3, N)`` standard gammas of shape :attr:`gamma_shape`."""
        if g is None or g.shape != e.shape:
            raise ValueError(
                f"the Student-t scale-mixture proposal needs standard gammas g of shape "
                f"{e.shape}, got {None if g is None else g.shape}"
            )
        q, s2, rate0 = self._t_q, self._t_s2, self._t_rate0
        # In terms of the gamma draws g (λ = g / β'), with den = q λ + s² (= λ (q + r)):
        #   log N(e; 0, q + r) + log p(λ) − log q(λ)
        #     = c − ½ log 2π − ½ log den − α' log β' + λ (e²/2s²) (q λ / den),
        # and λ e²/(2 s²) = g (1 − β₀/β'): finite, and −inf for an absurd reading (recovery).
        with np.errstate(over="ignore", divide="ignore"):
            rate = rate0 + 0.5 * e * e / s2  # β' (inf when e² overflows)
            lam = g / rate
            ql = q * lam
            den = ql + s2
            x = f + (ql / den) * e + np.sqrt(q * s2 / den) * eps
            terms = g * (1.0 - rate0 / rate) * (ql / den)
            terms -= 0.5 * np.log(den) + self.gamma_shape * np.log(rate)
        inc = self._t_const - 1.5 * _LOG2PI + terms.sum(axis=1)
        return x, inc, None

    def propose(
        self,
        f: FloatArray,
        z: FloatArray,
        eps: FloatArray,
        u: FloatArray | None = None,
        g: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Sample and weight; same contract as :meth:`BootstrapProposal.propose` (``u``:
        ``(B, N)`` uniforms, required under the outlier model; ``g``: ``(B, 3, N)``
        standard gammas, required under Student-t noise)."""
        e = z[:, :, None] - f
        wrap_angle(e[:, 2], out=e[:, 2])
        if self.gamma_shape is not None:
            return self._propose_scale_mixture(f, e, eps, g)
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
        # (outlier model with outlier_prob 0) exact importance weight p(z|x) p(x|x') / q(x|x', z)
        r = z[:, :, None] - x
        wrap_angle(r[:, 2], out=r[:, 2])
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
    """The compiled kernels' module (imported on first use: it imports numba)."""
    from estimators import _kernels

    return _kernels


class _KernelProposal(NamedTuple):
    """The proposal's constants as the compiled kernels take them (the arguments ``optimal``
    to ``log_norm`` of :func:`estimators._kernels.propose` and :func:`~estimators._kernels.step`).

    Attributes
    ----------
    optimal : bool
        The optimal proposal (else bootstrap).
    diag : bool
        Whether ``gain``, ``chol`` and ``prec`` are all diagonal.
    gain : (3, 3) ndarray
        ``Σ_k Σ_ν⁻¹`` (optimal; the identity, unused, for bootstrap).
    chol : (3, 3) ndarray
        Cholesky factor of the proposal's covariance.
    prec : (3, 3) ndarray
        Precision of the weight's Gaussian (``(Σ_η + Σ_ν)⁻¹`` optimal, ``Σ_ν⁻¹`` bootstrap).
    log_norm : float
        Its log normalising constant.
    """

    optimal: bool
    diag: bool
    gain: NDArray[np.floating]
    chol: NDArray[np.floating]
    prec: NDArray[np.floating]
    log_norm: float

    @classmethod
    def of(cls, prop: BootstrapProposal | OptimalGaussianProposal) -> _KernelProposal:
        """The constants of ``prop``."""
        if isinstance(prop, OptimalGaussianProposal):
            gain, prec = prop.gain, prop.pred_prec
        else:
            gain, prec = np.eye(3), prop.prec
        diag = all(_is_diag(m) for m in (gain, prop.chol, prec))
        return cls(isinstance(prop, OptimalGaussianProposal), diag, gain, prop.chol, prec,
                   float(prop.log_norm))  # fmt: skip


@dataclass
class _TrackLoss:
    """The outlier model's track-loss test (module docstring, Recovery) and its state.

    Attributes
    ----------
    lost_after : int
        Consecutive unexplained, mutually agreeing readings that make a filter lost.
    prec : (3, 3) ndarray
        ``(Σ_η + Σ_ν)⁻¹``.
    q_lost : float
        Squared distance beyond which even the best particle's odds of an inlier are below
        1:1000.
    jump2 : float
        Squared reach (``max_step`` plus 4σ) within which two readings agree.
    count : (B,) int64 ndarray
        Each filter's count of consecutive unexplained, agreeing readings.
    z_last : (B, 3) ndarray
        Each filter's previous reading.
    """

    lost_after: int
    prec: NDArray[np.floating]
    q_lost: float
    jump2: float
    count: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    z_last: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    @classmethod
    def build(cls, noise: PoseNoise, lost_after: int, max_step: float | None) -> _TrackLoss | None:
        """The test for ``noise`` (None unless outlier noise with ``lost_after > 0``)."""
        if not (noise.kind == "outliers" and noise.outlier_prob > 0 and lost_after > 0):
            return None
        log_in, log_out = noise.outlier_log_terms
        pair = 2.0 * noise.meas_cov[:2, :2] + noise.proc_cov[:2, :2]
        reach = (math.inf if max_step is None else float(max_step)) + 4.0 * math.sqrt(
            float(np.linalg.eigvalsh(pair)[-1])
        )
        return cls(
            lost_after=int(lost_after),
            prec=np.linalg.inv(noise.proc_cov + noise.meas_cov),
            q_lost=2.0 * (log_in - log_out) + 2.0 * math.log(1000.0),
            jump2=reach * reach,
        )

    def start(self, z: FloatArray) -> None:
        """Start ``B`` filters at their first readings ``z`` (B, 3)."""
        self.count = np.zeros(z.shape[0], np.int64)
        self.z_last = z.copy()

    def update(self, z: FloatArray, f: FloatArray) -> BoolArray:
        """Count this step's readings ``z`` (B, 3) against the predicted particles ``f``
        (B, 3, N); returns the ``(B,)`` mask of the filters that reach ``lost_after`` (their
        count restarts)."""
        e = z[:, :, None] - f
        wrap_angle(e[:, 2], out=e[:, 2])
        unexplained = _min(quad_form(e, self.prec), axis=-1) > self.q_lost
        d = z[:, :2] - self.z_last[:, :2]
        with np.errstate(over="ignore"):  # a reading ~1e154 away: inf, does not agree
            agree = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) <= self.jump2
        c = np.where(unexplained, np.where(agree & (self.count > 0), self.count + 1, 1), 0)
        lost = c >= self.lost_after
        c[lost] = 0
        self.count = c
        self.z_last = z.copy()
        return lost


@dataclass
class _Recovery:
    """When a filter has lost track, and how it starts again (module docstring, Recovery).

    Attributes
    ----------
    rec2 : float
        ``recovery_sigma²`` (``inf``: no Mahalanobis test).
    chol : (3, 3) ndarray
        Cholesky factor of ``Σ_ν``: a filter (re)starts from ``N(z, Σ_ν)``.
    track : _TrackLoss or None
        The outlier model's test of consecutive readings (None: off).
    """

    rec2: float
    chol: NDArray[np.floating]
    track: _TrackLoss | None

    def draw(
        self,
        rngs: Sequence[np.random.Generator],
        rows: NDArray[np.intp],
        z: FloatArray,
        target: FloatArray,
    ) -> None:
        """``target[rows] ~ N(z[rows], Σ_ν)``, drawn from ``rngs[b]`` for each ``b`` in ``rows``.

        Parameters
        ----------
        rngs : sequence of B Generators
        rows : (R,) intp ndarray
        z : (B, 3) ndarray
            Readings.
        target : (B, 3, N) ndarray
            Written in place (rows ``rows`` only).
        """
        eps = np.empty((len(rows), 3, target.shape[2]))
        for k, b in enumerate(rows):
            rngs[b].standard_normal(out=eps[k])
        x = mat_apply(self.chol, eps, diag_or_none(self.chol))
        x += z[rows][:, :, None]
        wrap_angle(x[:, 2], out=x[:, 2])
        target[rows] = x


class _BufferPool:
    """Arrays of the given shapes for :class:`FilterStep` to hand out, reused once nothing
    outside the pool references them.

    Used for the two large arrays a compiled step hands out (its particles and weights);
    everything else a step needs is either small or owned by the filter (:class:`_Work`).
    A fresh multi-megabyte array costs a page fault per 4 KiB page on first touch, more than
    the filter's arithmetic (numbers: :class:`ParticleFilter`). An array handed out before
    is handed out again only when ``sys.getrefcount`` shows that the pool holds the sole
    reference (no earlier ``FilterStep``, ``Estimate`` or view of it is alive), so nothing
    a caller holds is ever overwritten.
    """

    #: elements (float64); smaller arrays are not pooled
    MIN_SIZE = 8192

    def __init__(self) -> None:
        self._free: dict[tuple[int, ...], list[FloatArray]] = {}

    def empty(self, shape: tuple[int, ...]) -> FloatArray:
        """An uninitialised float64 array of ``shape`` that no one else references."""
        if math.prod(shape) < self.MIN_SIZE:
            return np.empty(shape)
        bufs = self._free.setdefault(shape, [])
        for i in range(len(bufs)):
            if sys.getrefcount(bufs[i]) == 2:  # the list's reference and the argument's
                return bufs[i]
        a = np.empty(shape)
        if len(bufs) < 6:
            bufs.append(a)
        return a


@dataclass
class _Work:
    """Per-batch arrays the filter owns and reuses at every step (never handed out), the
    handles that draw into them, and the pool of the large arrays a step hands out.

    Arrays a configuration does not use (the kernels' with the numpy backend, say) are
    empty. Built by :meth:`ParticleFilter.reset`.

    Attributes
    ----------
    eps : (B, 3, N) ndarray
        The proposal's standard normals.
    u : (B, N) ndarray or None
        The proposal's uniforms (outlier mixture only).
    g : (B, 3, N) ndarray or None
        The proposal's standard gammas (Student-t scale mixture only).
    fills : list of callables
        One bound ``standard_normal(out=eps[b])`` per filter (numpy draws).
    gens : numba.typed.List or None
        The generators for :func:`estimators._kernels.draw_normals` (numba draws).
    q : (B, N) ndarray
        Squared Mahalanobis distances (compiled proposal's scratch).
    mx : (B,) ndarray
        Each filter's largest log-weight (kernels).
    kmax : (B,) int64 ndarray
        Its particle (kernels).
    qmin : (B,) ndarray
        Each filter's smallest squared Mahalanobis distance (kernels).
    spare_lw : (B, N) ndarray
        The compiled proposal's log-weight output, swapped with ``ParticleFilter.logw`` at
        each step.
    spare_x : (B, 3, N) ndarray
        The compiled systematic resampler's output, the filter's ``x`` after a resampling
        step (written again only once the next step has proposed from it).
    uniforms : (B,) ndarray
        The systematic resampler's draws.
    thr_n : (1,) ndarray
        ``threshold · N``, the ESS below which a filter resamples (numpy compares an array
        with it faster than with a Python float).
    zero_d : (B, 3) ndarray
        Zeros: the kernels' displacement under the closed-loop model.
    all_rows : (B,) bool ndarray
        True.
    one_row : (1,) intp ndarray
        ``[0]``: the rows to resample of a single filter.
    marks : (N + 1,) int64 ndarray
        Scratch of :func:`estimators._kernels.resample_systematic`.
    pool : _BufferPool or None
        The compiled step's handed-out particles and weights when ``3·B·N`` reaches
        ``_BufferPool.MIN_SIZE`` (else None: new arrays).
    """

    eps: FloatArray
    u: FloatArray | None
    g: FloatArray | None
    q: FloatArray
    mx: FloatArray
    kmax: IntArray
    qmin: FloatArray
    spare_lw: FloatArray
    spare_x: FloatArray
    uniforms: FloatArray
    thr_n: FloatArray
    zero_d: FloatArray
    all_rows: BoolArray
    one_row: NDArray[np.intp]
    marks: IntArray
    pool: _BufferPool | None
    fills: list[Callable[[], Any]] = field(default_factory=list)
    gens: Any = None

    @classmethod
    def empty(cls, pf: ParticleFilter, b: int) -> _Work:
        """Arrays for ``b`` filters like ``pf`` (the draws not yet bound)."""
        n = pf.n
        compiled = pf._kprop is not None  # the compiled proposal
        ksys = pf._k is not None and pf.resampler.name == "systematic"
        bk, bn = (b if pf._k is not None else 0), (b if compiled else 0)
        return cls(
            eps=np.empty((b, 3, n)),
            u=np.empty((b, n)) if pf.proposal.n_uniforms else None,
            g=np.empty((b, 3, n)) if pf.proposal.gamma_shape is not None else None,
            q=np.empty((bn, n)),
            mx=np.empty(bk),
            kmax=np.empty(bk, np.int64),
            qmin=np.empty(bk),
            spare_lw=np.empty((bn, n)),
            spare_x=np.empty((b if ksys else 0, 3, n)),
            uniforms=np.empty(b if ksys else 0),
            thr_n=np.array([pf.threshold * n]),
            zero_d=np.zeros((bn, 3)),
            all_rows=np.ones(bk, np.bool_),
            one_row=np.zeros(1, np.intp),
            marks=np.empty(n + 1 if ksys else 0, np.int64),
            pool=_BufferPool() if compiled and 3 * b * n >= _BufferPool.MIN_SIZE else None,
        )

    def bind(self, rngs: Sequence[np.random.Generator], k: Any) -> None:
        """Bind the proposal's normals to the generators ``rngs``: one bound
        ``standard_normal`` per filter (numpy, ``k`` None), or numba's typed list of them for
        one kernel call (the same draws from the same generators; :mod:`estimators._kernels`)."""
        if k is None:
            self.fills = [
                functools.partial(g.standard_normal, out=self.eps[i]) for i, g in enumerate(rngs)
            ]
        else:
            self.gens = k.generator_list(rngs)

    def unbound(self) -> _Work:
        """A copy without the handles bound to the generators, and with an empty pool (for
        copy / pickle)."""
        return replace(self, fills=[], gens=None, pool=None if self.pool is None else _BufferPool())


class _Step:
    """One step's arrays as the stages of :meth:`ParticleFilter.step` fill them in.

    Attributes
    ----------
    x : (B, 3, N) ndarray
        The proposed particles (heading wrapped); re-initialised rows for lost filters.
    lw : (B, N) ndarray
        Log-weights: the previous ones plus the increment (``weight``), normalised by
        ``moments``; the filter's new ``logw``.
    inc : (B, N) ndarray or None
        The log-weight increments (numpy proposal; the kernels add them themselves).
    q : (B, N) ndarray or None
        Squared Mahalanobis distances of the reading (numpy proposal, Gaussian noise).
    fused : bool
        The fused kernel (:func:`estimators._kernels.step`) already did the weight and
        moments stages of every filter that did not lose track.
    mx : (B,) ndarray
        Largest log-weight per filter (0 for a re-initialised filter).
    kmax : (B,) int64 ndarray or None
        Its particle (the kernels' reference heading; numpy backend: None).
    lost : (B,) bool ndarray
        The filters that lost track (re-initialised).
    n_lost : int
        Their number.
    w, mean, cov, ess : (B, N), (B, 3), (B, 3, 3), (B,) ndarrays
        Normalised weights and the moments (handed out in :class:`FilterStep`).
    """

    __slots__ = ("cov", "ess", "fused", "inc", "kmax", "lost", "lw", "mean", "mx", "n_lost", "q",
                 "w", "x")  # fmt: skip
    x: FloatArray
    lw: FloatArray
    inc: FloatArray | None
    q: FloatArray | None
    fused: bool
    mx: FloatArray
    kmax: IntArray | None
    lost: BoolArray
    n_lost: int
    w: FloatArray
    mean: FloatArray
    cov: FloatArray
    ess: FloatArray

    def __init__(
        self,
        x: FloatArray,
        lw: FloatArray,
        inc: FloatArray | None = None,
        q: FloatArray | None = None,
        fused: bool = False,
    ) -> None:
        self.x = x
        self.lw = lw
        self.inc = inc
        self.q = q
        self.fused = fused
        self.kmax = None


class ParticleFilter:
    """``B`` robot-pose particle filters stepped as one ``(B, 3, N)`` computation.

    :meth:`step` runs six named stages, in this order, for every backend and batch size:
    :meth:`_predict` (the motion model), :meth:`_propose` (the proposal's draws, samples and
    log-weight increments), :meth:`_weight` (the log-weights, their maximum and the
    lost-track test), :meth:`_recover` (re-initialise the lost filters), :meth:`_moments`
    (normalised weights, ESS, mean and covariance) and :meth:`_resample`. A stage runs
    either the numpy reference or the compiled kernels (:mod:`estimators._kernels`); with
    the numba backend, Gaussian noise and ``N <= FUSED_MAX_N``, one kernel call
    (:func:`estimators._kernels.step`) does the propose, weight and moments stages of every
    filter that did not lose track, and the later stages do only what it left.

    Arrays: the arrays of the :class:`FilterStep` a step returns are the caller's to keep (no
    later step writes into one while anything references it). ``x`` and ``logw`` are the
    filter's state: read them between steps and copy what you keep (``logw`` is updated in
    place, or alternates between two buffers; ``x`` is replaced, after resampling by a
    buffer the filter reuses). Everything else a step needs (the proposal's draws, the
    kernels' reductions, the resampler's draws and output) is allocated by :meth:`reset`
    and reused by every step (``_Work``).

    One exception to plain ownership, kept for speed: the compiled step's two large
    handed-out arrays (particles and weights, ``3·B·N >= 8192``) come from a pool that hands
    an array out again once ``sys.getrefcount`` shows no one else references it
    (``_BufferPool``). Without it, at ``N = 10⁵`` (numba, ``B = 1``) every step page-faults
    its fresh 2.4 + 0.8 MB (~300 faults per step) and took 19-25 % longer (5.87 vs 4.87 ms
    per step, median of 9 interleaved runs on the 2-core development VM); with it, none.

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

    Attributes
    ----------
    x : (B, 3, N) ndarray
        The particles after the last step (after resampling).
    logw : (B, N) ndarray
        Their normalised log-weights.
    rngs : list of B Generators
        One per filter (RNG contract: module docstring).
    """

    #: numba backend: up to this N one fused kernel call per step (``math.exp``); above,
    #: propose / numpy ``exp`` / moments (numpy's SIMD exp is ~5x faster than libm's)
    FUSED_MAX_N = 2048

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
        _check_options(proposal, motion, threshold, recovery_sigma, lost_after, max_step)
        self.backend = resolve_backend(backend)
        self.noise = noise
        self.proposal = PROPOSALS[proposal](noise)
        self.motion = motion
        self.resampler: Resampler = get_resampler(resampler)
        self.threshold = float(threshold)
        self.recovery_sigma = recovery_sigma
        self.lost_after = int(lost_after)
        self.max_step = max_step
        self._recovery = _Recovery(
            rec2=math.inf if recovery_sigma is None else float(recovery_sigma) ** 2,
            chol=np.linalg.cholesky(noise.meas_cov),
            track=_TrackLoss.build(noise, self.lost_after, max_step),
        )
        self._maps: list[ClosedLoopMap | None] = []
        self.x = np.zeros((0, 3, self.n))
        self.logw = np.zeros((0, self.n))
        self.rngs: list[np.random.Generator] = []
        #: the kernels module (numba backend), else None
        self._k: Any = _kernels() if self.backend == "numba" else None
        #: the compiled proposal's constants (numba backend, Gaussian noise), else None
        self._kprop = (
            _KernelProposal.of(self.proposal)
            if self._k is not None and noise.kind == "gaussian"
            else None
        )
        self._work = _Work.empty(self, 0)

    def __getstate__(self) -> dict[str, Any]:
        # copy / pickle: the kernels module and the per-generator handles (bound methods,
        # numba's typed list) are rebuilt around the copied generators, never shared
        return {**self.__dict__, "_k": None, "_work": self._work.unbound()}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.backend == "numba":
            self._k = _kernels()
        if self.rngs:
            self._work.bind(self.rngs, self._k)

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

        Returns
        -------
        FilterStep
            The initial cloud (uniform weights, ``ess = N``).
        """
        z = self._check_z(z0)
        if len(rngs) != z.shape[0]:
            raise ValueError(f"need one generator per filter: B={z.shape[0]}, got {len(rngs)}")
        self.rngs = list(rngs)
        b, n = z.shape[0], self.n
        self._work = _Work.empty(self, b)
        self._work.bind(self.rngs, self._k)
        if self._recovery.track is not None:
            self._recovery.track.start(z)
        self.x = np.empty((b, 3, n))
        self._recovery.draw(self.rngs, np.arange(b), z, self.x)
        self.logw = np.full((b, n), -math.log(n))
        w = np.full((b, n), 1.0 / n)
        mean, cov = _weighted_moments(self.x, w)
        return FilterStep(mean, cov, self.x, w, np.full(b, float(n)), np.zeros(b, bool),
                          np.zeros(b, bool))  # fmt: skip

    def step(self, z: NDArray[np.floating], delta: NDArray[np.floating] | None) -> FilterStep:
        """One predict / propose / weight / recover / moments / resample step of all ``B``
        filters (the class docstring).

        Parameters
        ----------
        z : (B, 3) array_like
            Observations ``[x, y, θ]``.
        delta : (B, 3) array_like or None
            Command displacements ``τ·u_k`` (control-input model; ignored by closed-loop).

        Returns
        -------
        FilterStep
            The estimate before resampling; its arrays are new (the caller's).
        """
        zz = self._observations(z)
        f, d = self._predict(delta)
        s = self._propose(zz, f, d)
        if not s.fused:  # (the fused kernel weighs, and forms the moments where not lost)
            self._weight(zz, f, s)
        if s.n_lost:
            self._recover(zz, s)
        if s.n_lost or not s.fused:
            self._moments(s)
        return self._resample(s)

    def reweight(self, loglik: NDArray[np.floating]) -> None:
        """Multiply the current particles' weights by a likelihood, ``logw += loglik``, and
        renormalise: a measurement of the pose the particles hold now (before the next
        step's prediction), e.g. a grasp outcome (:mod:`estimators.grasp`). The next
        :meth:`step` weighs, resamples or not (by its ESS), and moves on from these weights.

        Parameters
        ----------
        loglik : (B, N) array_like
            Finite log-likelihoods.
        """
        ll = np.asarray(loglik, dtype=float)
        if ll.shape != self.logw.shape:
            raise ValueError(f"loglik must have shape {self.logw.shape}, got {ll.shape}")
        if not np.isfinite(ll).all():
            raise ValueError("loglik must be finite (floor the likelihood above zero)")
        lw = self.logw + ll
        mx = lw.max(axis=-1, keepdims=True)
        lw -= mx + np.log(np.exp(lw - mx).sum(axis=-1, keepdims=True))
        self.logw[...] = lw

    # -------------------------------------------------------------------- the stages
    def _predict(self, delta: NDArray[np.floating] | None) -> tuple[FloatArray, FloatArray | None]:
        """Stage 1, the motion model ``f = f(x_{k−1})`` (validated before any draw).

        Parameters
        ----------
        delta : (B, 3) array_like or None
            Command displacements (control-input model).

        Returns
        -------
        f : (B, 3, N) ndarray
            The predicted particles; or, for the compiled proposal under the control-input
            model, ``x`` itself, the kernel adding ``d``.
        d : (B, 3) ndarray or None
            The displacement left to the kernel (else None).
        """
        if self.motion == "control-input":
            if delta is None:
                raise ValueError("the control-input motion model needs the command displacement")
            d = np.asarray(delta, dtype=float)
            if d.shape != (self.x.shape[0], 3):
                raise ValueError(f"delta must have shape ({self.batch}, 3), got {d.shape}")
            if self._kprop is not None:
                return self.x, d
            return self.x + d[:, :, None], None
        return self._closed_loop(), None

    def _closed_loop(self) -> FloatArray:
        """The closed-loop model's predicted particles ``x + τ·u(x)`` (B, 3, N) from the
        bound maps (validated)."""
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
            if out.shape != (self.n, 3) or not np.isfinite(out).all():
                raise ValueError(
                    f"closed-loop map must return finite poses of shape ({self.n}, 3), "
                    f"got {out.shape}"
                )
            f[b] = out.T
        return f

    def _propose(self, zz: FloatArray, f: FloatArray, d: FloatArray | None) -> _Step:
        """Stage 2: the proposal's draws (RNG contract), new particles and, in numpy, the
        log-weight increments; the compiled proposal writes the log-weights, their maximum
        and the least Mahalanobis distance, and (``N <= FUSED_MAX_N``) goes on through the
        weight and moments stages of the filters that keep track.

        Parameters
        ----------
        zz : (B, 3) ndarray
            Observations.
        f, d : see :meth:`_predict`
        """
        work, k = self._work, self._k
        if work.gens is not None:
            k.draw_normals(work.gens, work.eps)
        else:
            for fill in work.fills:
                fill()
        if work.u is not None:
            for g, row in zip(self.rngs, work.u, strict=True):
                g.random(out=row)
        if work.g is not None:
            shape = self.proposal.gamma_shape
            assert shape is not None  # work.g exists only for a gamma-drawing proposal
            for g, block in zip(self.rngs, work.g, strict=True):
                g.standard_gamma(shape, out=block)
        kp = self._kprop
        if kp is None:
            x, inc, q = self.proposal.propose(f, zz, work.eps, work.u, work.g)
            wrap_angle(x[:, 2], out=x[:, 2])
            return _Step(x, self.logw, inc, q)
        bsz, n = zz.shape[0], self.n
        new = np.empty if work.pool is None else work.pool.empty  # (handed out)
        s = _Step(new((bsz, 3, n)), work.spare_lw, None, None, n <= self.FUSED_MAX_N)
        work.spare_lw = self.logw  # the kernels read the old log-weights, write the new
        s.mx, s.kmax, s.lost = work.mx, work.kmax, np.empty(bsz, np.bool_)
        s.w, s.mean, s.cov = new((bsz, n)), np.empty((bsz, 3)), np.empty((bsz, 3, 3))
        s.ess = np.empty(bsz)
        use_f = d is None
        if use_f:
            d = work.zero_d
        if s.fused:
            s.n_lost = k.step(self.x, f, d, use_f, zz, work.eps, *kp, self._recovery.rec2,
                              self.logw, s.x, s.lw, work.q, s.w, s.mx, s.kmax, work.qmin, s.lost,
                              s.mean, s.cov, s.ess)  # fmt: skip
        else:
            k.propose(self.x, f, d, use_f, zz, work.eps, *kp, self.logw, s.x, s.lw, work.q,
                      s.mx, s.kmax, work.qmin)  # fmt: skip
        return s

    def _weight(self, zz: FloatArray, f: FloatArray, s: _Step) -> None:
        """Stage 3: add the increments to the log-weights, take each filter's largest, and
        find the filters that lost track (``s.lost``, ``s.n_lost``): an all-zero or
        non-finite likelihood, no particle within ``recovery_sigma`` (Gaussian noise), or
        the outlier model's test of consecutive readings.

        Parameters
        ----------
        zz : (B, 3) ndarray
        f : (B, 3, N) ndarray
            The predicted particles (outlier test; see :meth:`_predict`).
        s : _Step
            From :meth:`_propose`; updated in place.
        """
        rec2 = self._recovery.rec2
        if s.inc is None:  # compiled: the kernel wrote the log-weights, mx and qmin
            lost = np.isfinite(s.mx, out=s.lost)
            if rec2 < math.inf:
                lost &= self._work.qmin <= rec2
            np.logical_not(lost, out=lost)
        else:
            lw = s.lw
            lw += s.inc
            if self._k is not None:  # the kernels' moments take the heaviest particle
                s.kmax = np.argmax(lw, axis=-1)
                s.mx = lw[np.arange(zz.shape[0]), s.kmax]
            else:
                s.mx = _max(lw, axis=-1)
            lost = ~np.isfinite(s.mx)
            if s.q is not None and rec2 < math.inf:
                lost |= _min(s.q, axis=-1) > rec2
            track = self._recovery.track
            if track is not None:
                lost |= track.update(zz, f)
            s.lost = lost
        s.n_lost = int(np.count_nonzero(lost))

    def _recover(self, zz: FloatArray, s: _Step) -> None:
        """Stage 4: re-initialise the lost filters around their readings, ``N(z, Σ_ν)``, with
        uniform weights (log-weights and their maximum 0).

        Parameters
        ----------
        zz : (B, 3) ndarray
        s : _Step
            Updated in place (``x``, ``lw``, ``mx``, ``kmax`` of the lost rows).
        """
        rows = np.flatnonzero(s.lost)
        self._recovery.draw(self.rngs, rows, zz, s.x)
        s.lw[rows] = 0.0
        s.mx[rows] = 0.0
        if s.kmax is not None:
            s.kmax[rows] = 0

    def _moments(self, s: _Step) -> None:
        """Stage 5: normalised weights ``w = exp(lw − mx) / Σ``, normalised log-weights,
        ``ESS = 1/Σw²``, the weighted mean (circular heading) and covariance.

        Parameters
        ----------
        s : _Step
            Updated in place (``w``, ``lw``, ``mean``, ``cov``, ``ess``).
        """
        k = self._k
        if s.fused:  # only the re-initialised filters are left: w = exp(0 − 0)
            if s.n_lost:
                s.w[s.lost] = 1.0
                k.moments(s.x, s.w, s.lw, s.mx, s.kmax, s.lost, s.mean, s.cov, s.ess)
            return
        if self._kprop is None:  # numpy proposal: new arrays
            w = s.w = np.subtract(s.lw, s.mx[:, None])
        else:  # compiled proposal: into the step's arrays
            w = np.subtract(s.lw, s.mx[:, None], out=s.w)
        np.exp(w, out=w)
        if k is not None:
            if self._kprop is None:
                bsz = w.shape[0]
                s.mean, s.cov, s.ess = np.empty((bsz, 3)), np.empty((bsz, 3, 3)), np.empty(bsz)
            k.moments(s.x, w, s.lw, s.mx, s.kmax, self._work.all_rows, s.mean, s.cov, s.ess)
            return
        t = _sum(w, axis=-1)[:, None]
        w /= t
        np.log(t, out=t)
        t += s.mx[:, None]
        s.lw -= t
        s.ess = 1.0 / np.einsum("bn,bn->b", w, w)
        s.mean, s.cov = _weighted_moments(s.x, w)

    def _resample(self, s: _Step) -> FilterStep:
        """Stage 6: keep the step's particles and log-weights as the filter's state, and
        resample the filters whose ``ESS < threshold · N`` (not those just re-initialised).

        Parameters
        ----------
        s : _Step
            The completed step.

        Returns
        -------
        FilterStep
            The step's estimate (before resampling).
        """
        resampled = s.ess < self._work.thr_n
        if s.n_lost:
            resampled &= ~s.lost
        self.x = s.x
        self.logw = s.lw
        if resampled.shape[0] == 1:
            if resampled[0]:
                self._resample_rows(s, resampled, None)
        elif np.count_nonzero(resampled):
            self._resample_rows(s, resampled, np.flatnonzero(resampled))
        return FilterStep(s.mean, s.cov, s.x, s.w, s.ess, resampled, s.lost)

    def _resample_rows(self, s: _Step, which: BoolArray, rows: NDArray[np.intp] | None) -> None:
        """Resample the filters ``which`` of the step ``s`` into a new ``self.x``; their
        log-weights ``s.lw`` become ``−log N``.

        Parameters
        ----------
        s : _Step
            The step's particles ``x`` (B, 3, N), weights ``w`` (B, N), log-weights ``lw``.
        which : (B,) bool ndarray
        rows : (R,) intp ndarray or None
            ``flatnonzero(which)``; None for the one filter of ``B = 1``.
        """
        k, n, work = self._k, self.n, self._work
        if k is not None and self.resampler.name == "systematic":
            u = work.uniforms  # u[b] = rngs[b].random(), read where which[b]
            if rows is None:  # numpy's draw: the same value, cheaper than a kernel call
                u[0] = self.rngs[0].random()
            else:  # numba's Generator.random on the same generators (_kernels)
                k.draw_uniforms(work.gens, rows, u)
            self.x = work.spare_x
            k.resample_systematic(s.x, s.w, u, which, self.x, work.marks)
        else:
            r = work.one_row if rows is None else rows
            draws = np.stack([self.resampler.draw(self.rngs[b], n) for b in r])
            idx = counts_to_indices(self.resampler.counts(s.w[r], draws))
            self.x = _gather(s.x, r, idx)
        if rows is None:
            s.lw.fill(-math.log(n))
        else:
            s.lw[rows] = -math.log(n)

    # -------------------------------------------------------------------- validation
    def _observations(self, z: NDArray[np.floating]) -> FloatArray:
        """``z`` as a validated ``(B, 3)`` float array (after :meth:`reset`)."""
        zz = np.asarray(z, dtype=float)
        bsz = self.x.shape[0]
        if bsz == 1 and zz.shape == (1, 3):  # one filter: test the reading as Python floats
            a, b, c = zz.tolist()[0]
            if math.isfinite(a + b + c):  # a finite sum proves each finite
                return zz
        if bsz == 0:
            raise RuntimeError("call reset(z0, rngs) before step()")
        zz = self._check_z(zz)
        if zz.shape[0] != bsz:
            raise ValueError(f"observations must have shape ({bsz}, 3), got {zz.shape}")
        return zz

    def _check_z(self, z: NDArray[np.floating]) -> FloatArray:
        """``z`` as a ``(B, 3)`` float array; ``ValueError`` for another shape or a
        non-finite entry."""
        zz = np.asarray(z, dtype=float)
        if zz.ndim != 2 or zz.shape[1] != 3:
            raise ValueError(f"observations must have shape (B, 3) [x, y, θ], got {zz.shape}")
        # a finite sum proves every entry finite (NaN / inf propagate); else check each
        if not math.isfinite(_sum(zz, axis=None)) and not np.isfinite(zz).all():
            raise ValueError(f"observation must be finite, got {zz.tolist()}")
        return zz

    @property
    def particles(self) -> FloatArray:
        """Current (post-resampling) particles as ``(B, N, 3)`` (a copy)."""
        return np.ascontiguousarray(self.x.transpose(0, 2, 1))

    @property
    def weights(self) -> FloatArray:
        """Current normalised weights ``(B, N)``."""
        return np.exp(self.logw)


def _check_options(
    proposal: str,
    motion: str,
    threshold: float,
    recovery_sigma: float | None,
    lost_after: int,
    max_step: float | None,
) -> None:
    """Validate :class:`ParticleFilter`'s options (``TypeError`` / ``ValueError``)."""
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
    if not (0.0 <= float(threshold) <= 1.0):
        raise ValueError(f"threshold must be in [0, 1] (a fraction of N), got {threshold!r}")
    if recovery_sigma is not None and not (recovery_sigma > 0):
        raise ValueError(f"recovery_sigma must be > 0 or None, got {recovery_sigma!r}")


def _weighted_moments(x: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted mean (circular heading) and covariance (wrapped heading residuals), numpy.

    Element-wise products and sums along the particle axis only (bit-stable rows);
    positions relative to the first particle (as the kernels): exact deviations for a cloud
    far from the origin.

    Parameters
    ----------
    x : (B, 3, N) ndarray
    w : (B, N) ndarray
        Normalised weights.

    Returns
    -------
    mean : (B, 3) ndarray
    cov : (B, 3, 3) ndarray
    """
    ref = x[:, :, 0].copy()
    ref[:, 2] = 0.0
    mean = np.einsum("bn,bin->bi", w, x - ref[:, :, None]) + ref
    th = x[:, 2]
    mean[:, 2] = np.arctan2(
        np.einsum("bn,bn->b", w, np.sin(th)), np.einsum("bn,bn->b", w, np.cos(th))
    )
    d = x - mean[:, :, None]
    wrap_angle(d[:, 2], out=d[:, 2])
    wd = d * w[:, None, :]
    cov = np.einsum("bin,bjn->bij", wd, d)
    cov += cov.transpose(0, 2, 1)
    cov *= 0.5
    return mean, cov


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
    carry_model : {"rigid", "joint"}
        Model of the carried part (:class:`estimators.parts.PartsTracker`): rigid with the
        robot's estimate (default), or the joint filter of the gripper and the grasp arm
        that reads the robot and the part.
    grasp_update : bool
        Weigh the particles by each grasp outcome (part taken or not) as a measurement of
        the pose at the closing (:mod:`estimators.grasp`; default False, the seed's filter).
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
    The returned covariance's diagonal is floored at
    :data:`~estimators.model.VARIANCE_FLOOR` (a one-particle filter has zero spread).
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
        carry_model: str = "rigid",
        grasp_update: bool = False,
        recovery_sigma: float | None = 100.0,
        lost_after: int = 3,
        backend: str = "auto",
    ) -> None:
        self.grasp_update = check_grasp_update(grasp_update)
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
        PartsTracker.check_arguments(part_model, part_process_var, carry_model=carry_model)
        self.part_model = part_model
        self.part_process_var = part_process_var
        self.carry_model = carry_model
        self.motion = motion
        self._map: ClosedLoopMap | None = None
        self._filter: ParticleFilter | None = None
        self._task: Task | None = None
        self._parts: PartsTracker | None = None
        self._closed = False
        self._last_parts: tuple[FloatArray, FloatArray] | None = None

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
            task,
            model=self.part_model,
            part_process_var=self.part_process_var,
            carry_model=self.carry_model,
        )
        cov = self._floor(res.cov[0])
        pm, pc = self._parts.reset(o, res.mean[0], cov)
        self._closed, self._last_parts = o.gripper_closed, (pm, pc)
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
        attempted, taken = grasp_attempt(action, self._closed, o.held)
        if self.grasp_update and attempted and self._last_parts is not None:
            pm0, pc0 = self._last_parts
            x = self._filter.x[0].T  # the poses at the closing (before this step's motion)
            self._filter.reweight(grasp_log_likelihood(x, pm0, pc0, task, taken)[None, :])
        res = self._filter.step(o.robot[None, :], delta)
        cov = self._floor(res.cov[0])
        pm, pc = self._parts.step(o, res.mean[0], cov, None if delta is None else delta[0])
        self._closed, self._last_parts = o.gripper_closed, (pm, pc)
        return self._estimate(res, cov, pm, pc)

    def _floor(self, cov: FloatArray) -> FloatArray:
        assert self._task is not None
        return floored_cov(cov, VARIANCE_FLOOR)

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
