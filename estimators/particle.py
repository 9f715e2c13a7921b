"""One particle filter for the robot pose, with pluggable proposal and motion model.

The filter (:class:`ParticleFilter`) steps ``B`` independent filters of ``N`` particles as
one array computation. Particles are stored structure-of-arrays, shape ``(B, 3, N)``, so
every reduction runs along the contiguous particle axis and a row of a batch is computed
with exactly the operations it would see alone: **batched stepping equals one-by-one
stepping bit for bit** given the same per-filter generators. RNG: filter ``b`` owns
``rngs[b]`` and draws, per step and in this order, ``(3, N)`` standard normals for the
proposal, ``(3, N)`` more if it re-initialises (recovery), then its resampler's block
(:mod:`estimators.resampling`) if it resamples.

Per step (SPEC.md §4, seed Table 1; PAPER_NOTES.md §5):

1. ``f^i = f(x^i_{k−1})`` from the motion model: ``control-input`` ``f(x) = x + τ·u_k``,
   or ``closed-loop`` ``f(x) = x + τ·u(x)`` from a bound callable.
2. Propose and weight (log domain). ``bootstrap``: ``x ~ N(f, Σ_η)``,
   ``Δlog w = log p(z | x)``. ``optimal`` (Doucet et al. 2000):
   ``Σ_k = (Σ_η⁻¹ + Σ_ν⁻¹)⁻¹``, ``m = Σ_k(Σ_η⁻¹ f + Σ_ν⁻¹ z) = f + Σ_k Σ_ν⁻¹ e`` with
   ``e = z − f`` (heading wrapped first), ``x ~ N(m, Σ_k)``,
   ``Δlog w = log N(e; 0, Σ_η + Σ_ν)`` (seed eq. 4-5 with the ``Σ_k`` correction). Under a
   non-Gaussian noise model the same Gaussian proposal is used with the exact weight
   ``p(z|x) p(x|x') / q(x|x', z)``.
3. Normalise with log-sum-exp; ``ESS = 1/Σ w²`` (eq. 6).
4. Estimate *before* resampling: weighted mean (heading: circular mean
   ``atan2(Σ w sin θ, Σ w cos θ)``), weighted covariance with wrapped heading residuals.
5. Resample the filters whose ``ESS < threshold·N`` (weights reset to ``1/N``).

Recovery: if every likelihood of a filter is zero or non-finite, or (Gaussian noise only)
no particle explains the reading within ``recovery_sigma`` standard deviations
(Mahalanobis), that filter re-initialises around the observation, ``N(z, Σ_ν)``, and flags
``recovered``. A non-finite observation raises ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.model import command_displacement, parse_observation
from estimators.noise import PoseNoise, diag_or_none, mat_apply, quad_form
from estimators.parts import PartsTracker
from estimators.resampling import Resampler, counts_to_indices, get_resampler
from parts_env.task import Task

__all__ = [
    "MOTION_MODELS",
    "PROPOSALS",
    "BootstrapProposal",
    "FilterStep",
    "OptimalGaussianProposal",
    "OptimalParticleEstimator",
    "ParticleEstimator",
    "ParticleFilter",
    "SIRParticleEstimator",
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

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
        self.chol = np.linalg.cholesky(noise.proc_cov)
        self.prec = np.linalg.inv(noise.meas_cov)
        self.log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(noise.meas_cov)[1])
        self._chol_d = diag_or_none(self.chol)

    def propose(
        self, f: FloatArray, z: FloatArray, eps: FloatArray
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
    """The optimal importance density for ``z = x + ν`` (SPEC.md §4; module docstring)."""

    name = "optimal"

    def __init__(self, noise: PoseNoise) -> None:
        self.noise = noise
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

    def propose(
        self, f: FloatArray, z: FloatArray, eps: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Sample and weight; same contract as :meth:`BootstrapProposal.propose`."""
        e = z[:, :, None] - f
        _wrap_inplace(e[:, 2])
        x = mat_apply(self.gain, e, self._gain_d)
        x += f
        x += mat_apply(self.chol, eps, self._chol_d)
        if self.noise.kind == "gaussian":
            q = quad_form(e, self.pred_prec)
            return x, self.log_norm - 0.5 * q, q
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
        Resample when ``ESS < threshold · N`` (default 0.5, SPEC.md §4); in ``[0, 1]``.
    recovery_sigma : float or None
        Re-initialise when no particle explains a reading within this many standard
        deviations (Gaussian noise); ``None`` only recovers from all-zero likelihoods.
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
    ) -> None:
        self.n = _check_positive_int("n_particles", n_particles)
        if proposal not in PROPOSALS:
            raise ValueError(f"proposal must be one of {sorted(PROPOSALS)}, got {proposal!r}")
        if motion not in MOTION_MODELS:
            raise ValueError(f"motion must be one of {list(MOTION_MODELS)}, got {motion!r}")
        thr = float(threshold)
        if not (0.0 <= thr <= 1.0):
            raise ValueError(f"threshold must be in [0, 1] (a fraction of N), got {threshold!r}")
        if recovery_sigma is not None and not (recovery_sigma > 0):
            raise ValueError(f"recovery_sigma must be > 0 or None, got {recovery_sigma!r}")
        self.noise = noise
        self.proposal = PROPOSALS[proposal](noise)
        self.motion = motion
        self.resampler: Resampler = get_resampler(resampler)
        self.threshold = thr
        self.recovery_sigma = recovery_sigma
        self._rec2 = math.inf if recovery_sigma is None else float(recovery_sigma) ** 2
        self._init_chol = np.linalg.cholesky(noise.meas_cov)
        self._maps: list[ClosedLoopMap | None] = []
        self.x = np.zeros((0, 3, self.n))
        self.logw = np.zeros((0, self.n))
        self.rngs: list[np.random.Generator] = []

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
        self.x = np.empty((b, 3, self.n))
        self._init_rows(np.arange(b), z)
        self.logw = np.full((b, self.n), -math.log(self.n))
        w = np.full((b, self.n), 1.0 / self.n)
        mean, cov = self._moments(self.x, w)
        return FilterStep(
            mean, cov, self.x, w, np.full(b, float(self.n)), np.zeros(b, bool), np.zeros(b, bool)
        )

    def _init_rows(self, rows: NDArray[np.intp], z: FloatArray) -> None:
        eps = np.empty((len(rows), 3, self.n))
        for k, b in enumerate(rows):
            self.rngs[b].standard_normal(out=eps[k])
        x = mat_apply(self._init_chol, eps, diag_or_none(self._init_chol))
        x += z[rows][:, :, None]
        _wrap_inplace(x[:, 2])
        self.x[rows] = x

    def _check_z(self, z: NDArray[np.floating]) -> FloatArray:
        zz = np.asarray(z, dtype=float)
        if zz.ndim != 2 or zz.shape[1] != 3:
            raise ValueError(f"observations must have shape (B, 3) [x, y, θ], got {zz.shape}")
        if not np.all(np.isfinite(zz)):
            raise ValueError(f"observation must be finite, got {zz.tolist()}")
        return zz

    def _predict(self, delta: NDArray[np.floating] | None) -> FloatArray:
        if self.motion == "control-input":
            if delta is None:
                raise ValueError("the control-input motion model needs the command displacement")
            d = np.asarray(delta, dtype=float)
            if d.shape != (self.batch, 3):
                raise ValueError(f"delta must have shape ({self.batch}, 3), got {d.shape}")
            return self.x + d[:, :, None]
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

    def step(self, z: NDArray[np.floating], delta: NDArray[np.floating] | None) -> FilterStep:
        """One predict / weight / estimate / resample step of all ``B`` filters.

        Parameters
        ----------
        z : (B, 3) array_like
            Observations ``[x, y, θ]``.
        delta : (B, 3) array_like or None
            Command displacements ``τ·u_k`` (control-input model; ignored by closed-loop).
        """
        if self.batch == 0:
            raise RuntimeError("call reset(z0, rngs) before step()")
        zz = self._check_z(z)
        if zz.shape[0] != self.batch:
            raise ValueError(f"observations must have shape ({self.batch}, 3), got {zz.shape}")
        n, bsz = self.n, self.batch
        f = self._predict(delta)
        eps = np.empty((bsz, 3, n))
        for b in range(bsz):
            self.rngs[b].standard_normal(out=eps[b])
        x, inc, mahal2 = self.proposal.propose(f, zz, eps)
        _wrap_inplace(x[:, 2])
        lw = self.logw + inc
        mx = _max(lw, axis=-1)
        lost = ~np.isfinite(mx)
        if mahal2 is not None and self._rec2 < math.inf:
            lost |= _min(mahal2, axis=-1) > self._rec2
        any_lost = bool(lost.any())
        if any_lost:
            lw[lost] = 0.0
            mx = np.where(lost, 0.0, mx)
        mx = mx[:, None]
        w = np.subtract(lw, mx)
        np.exp(w, out=w)
        s = _sum(w, axis=-1)[:, None]
        w /= s
        np.log(s, out=s)
        s += mx
        lw -= s
        if any_lost:
            rows = np.flatnonzero(lost)
            self.x = x
            self._init_rows(rows, zz)
            x = self.x
            lw[rows] = -math.log(n)
            w[rows] = 1.0 / n
        ess = 1.0 / np.einsum("bn,bn->b", w, w)
        mean, cov = self._moments(x, w)
        resampled = ess < self.threshold * n
        if any_lost:
            resampled &= ~lost
        self.x, self.logw = x, lw
        if resampled.any():
            rows = np.flatnonzero(resampled)
            draws = np.stack([self.resampler.draw(self.rngs[b], n) for b in rows])
            idx = counts_to_indices(self.resampler.counts(w[rows], draws))
            if len(rows) == bsz:
                self.x = np.take_along_axis(x, idx[:, None, :], axis=-1)
                self.logw = np.full((bsz, n), -math.log(n))
            else:
                new_x = x.copy()
                new_x[rows] = np.take_along_axis(x[rows], idx[:, None, :], axis=-1)
                new_lw = lw.copy()
                new_lw[rows] = -math.log(n)
                self.x, self.logw = new_x, new_lw
        return FilterStep(mean, cov, x, w, ess, resampled, lost)

    @staticmethod
    def _moments(x: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        # element-wise products and sums along the particle axis only (bit-stable rows)
        mean = np.einsum("bn,bin->bi", w, x)
        th = x[:, 2]
        mean[:, 2] = np.arctan2(
            np.einsum("bn,bn->b", w, np.sin(th)), np.einsum("bn,bn->b", w, np.cos(th))
        )
        d = x - mean[:, :, None]
        _wrap_inplace(d[:, 2])
        wd = d * w[:, None, :]
        cov = np.einsum("bin,bjn->bij", wd, d)
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        return mean, cov

    @property
    def particles(self) -> FloatArray:
        """Current (post-resampling) particles as ``(B, N, 3)`` (a copy)."""
        return np.ascontiguousarray(self.x.transpose(0, 2, 1))

    @property
    def weights(self) -> FloatArray:
        """Current normalised weights ``(B, N)``."""
        return np.exp(self.logw)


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
    part_process_var : float, optional
        Static-model process variance of the parts' Kalman filters (default
        ``task.proc_var``).
    recovery_sigma : float or None
        See :class:`ParticleFilter`.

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
        part_process_var: float | None = None,
        recovery_sigma: float | None = 100.0,
    ) -> None:
        self.n_particles = _check_positive_int("n_particles", n_particles)
        self.proposal = self.proposal_name if proposal is None else proposal
        self.options: dict[str, Any] = dict(
            proposal=self.proposal,
            motion=motion,
            resampler=resampler,
            threshold=threshold,
            recovery_sigma=recovery_sigma,
        )
        # validate now (fail at construction, not at reset)
        ParticleFilter(
            self.n_particles,
            PoseNoise(np.eye(3), np.eye(3)),
            **self.options,
        )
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
        self._filter = ParticleFilter(self.n_particles, PoseNoise.from_task(task), **self.options)
        if self._map is not None:
            self._filter.bind_closed_loop(self._map)
        res = self._filter.reset(o.robot[None, :], [rng])
        self._parts = PartsTracker(task, part_process_var=self.part_process_var)
        pm, pc = self._parts.reset(o, res.mean[0], self._floor(res.cov[0]))
        return self._estimate(res, pm, pc)

    def step(self, action: NDArray[np.floating], obs: dict[str, Any]) -> Estimate:
        """Propagate with the commanded ``action`` (4,), weight by ``obs``, resample."""
        if self._filter is None or self._task is None or self._parts is None:
            raise RuntimeError("call reset(obs, task, rng=...) before step()")
        task = self._task
        o = parse_observation(obs, task.n_parts)
        delta = command_displacement(action, task)[None, :]
        res = self._filter.step(o.robot[None, :], delta)
        cov = self._floor(res.cov[0])
        pm, pc = self._parts.step(o, res.mean[0], cov)
        return self._estimate(res, pm, pc)

    def _floor(self, cov: FloatArray) -> FloatArray:
        assert self._task is not None
        c = cov.copy()
        idx = np.arange(3)
        c[idx, idx] = np.maximum(c[idx, idx], self._task.variance_floor)
        return c

    def _estimate(self, res: FilterStep, pm: FloatArray, pc: FloatArray) -> Estimate:
        return Estimate(
            robot_mean=res.mean[0],
            robot_cov=self._floor(res.cov[0]),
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
