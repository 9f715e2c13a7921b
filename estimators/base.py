"""The estimator record, protocol and registry (docs/MODEL.md §5.1, §9).

An estimator is any object with ``reset(obs, task, *, rng) -> Estimate`` and
``step(action, obs) -> Estimate``. Built-ins are named by short strings (``raw``,
``kalman``, ``sir-pf``, ``opt-pf``); third-party estimators by ``"package.module:Class"``
(importable) or ``"path/to/file.py:Class"``. :func:`make_estimator` resolves all three.
"""

from __future__ import annotations

import difflib
import inspect
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from parts_env.plugins import load_object

if TYPE_CHECKING:
    from parts_env.task import Task

__all__ = [
    "ESTIMATORS",
    "Estimate",
    "Estimator",
    "accepted_keywords",
    "make_estimator",
    "resolve_estimator_class",
    "validate_estimate",
]

FloatArray = NDArray[np.float64]


@dataclass
class Estimate:
    """What an estimator believes after one observation.

    Attributes
    ----------
    robot_mean : (3,) ndarray
        Robot pose ``[x, y, θ]``; ``θ`` wrapped to ``(-π, π]``.
    robot_cov : (3, 3) ndarray
        Pose covariance (heading residuals taken on the circle).
    parts_mean : (p, 2) ndarray
        Part centres.
    parts_cov : (p, 2, 2) ndarray
        Part covariances.
    particles : (N, 3) ndarray or None
        Robot particles *before* resampling (the ones the mean was computed from).
    weights : (N,) ndarray or None
        Their normalised weights.
    ess : float or None
        Effective sample size ``1 / Σ w²`` (seed eq. 6) before resampling.
    resampled : bool or None
        Whether this step resampled.
    recovered : bool
        True when the filter had lost track (no particle explains the observation, or all
        likelihoods underflowed) and re-initialised around the observation this step.
    """

    robot_mean: FloatArray
    robot_cov: FloatArray
    parts_mean: FloatArray
    parts_cov: FloatArray
    particles: FloatArray | None = None
    weights: FloatArray | None = None
    ess: float | None = None
    resampled: bool | None = None
    recovered: bool = False

    def validate(self, n_parts: int) -> Estimate:
        """Check shapes, finiteness and that the covariances are symmetric PSD; return ``self``.

        Parameters
        ----------
        n_parts : int
            ``p``, the number of parts of the task.

        Raises
        ------
        ValueError
            Naming the field, its actual shape and the expected one, the non-finite entry,
            or the covariance that is not symmetric positive semi-definite (within
            :data:`COV_TOL` of its scale).
        """
        expected: dict[str, tuple[int, ...]] = {
            "robot_mean": (3,),
            "robot_cov": (3, 3),
            "parts_mean": (n_parts, 2),
            "parts_cov": (n_parts, 2, 2),
        }
        arrays = {name: np.asarray(getattr(self, name)) for name in expected}
        if not _core_ok(arrays, expected):  # the precise check, only for a suspect estimate
            for name, shape in expected.items():
                _check_array(name, arrays[name], shape)
            _check_covariance("robot_cov", arrays["robot_cov"].astype(float)[None])
            _check_covariance("parts_cov", arrays["parts_cov"].astype(float))
        if (self.particles is None) != (self.weights is None):
            raise ValueError(
                "Estimate.particles and Estimate.weights must both be set or both be None, "
                f"got particles={'None' if self.particles is None else 'array'}, "
                f"weights={'None' if self.weights is None else 'array'}"
            )
        if self.particles is not None and self.weights is not None:
            parts = np.asarray(self.particles)
            if parts.ndim != 2 or parts.shape[1] != 3:
                raise ValueError(
                    f"Estimate.particles has shape {parts.shape}, expected (N, 3) [x, y, θ]"
                )
            n = parts.shape[0]
            _check_array("particles", parts, (n, 3))
            _check_array("weights", self.weights, (n,))
            w = np.asarray(self.weights, dtype=float)
            if np.any(w < 0) or abs(float(w.sum()) - 1.0) > 1e-6:
                raise ValueError(
                    f"Estimate.weights must be >= 0 and sum to 1, got sum {float(w.sum())!r} "
                    f"and min {float(w.min())!r}"
                )
        if self.ess is not None and not np.isfinite(self.ess):
            raise ValueError(f"Estimate.ess must be finite, got {self.ess!r}")
        return self


def _check_array(name: str, value: Any, shape: tuple[int, ...]) -> None:
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ValueError(f"Estimate.{name} has shape {arr.shape}, expected {shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"Estimate.{name} must be numeric, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"Estimate.{name} has a non-finite entry at index {bad}: {arr[bad]!r}")


#: Relative tolerance of the symmetry and PSD checks (round-off of a covariance built from
#: weighted outer products is ~1e-16 of its scale).
COV_TOL = 1e-9


def _psd_2x2_ok(cov: list[list[float]]) -> bool:
    """Whether the 2×2 matrix ``cov`` (nested floats) is symmetric PSD within
    :data:`COV_TOL` of its largest absolute entry ``s``: ``|b − c| <= t s``, the diagonal
    ``>= −t s`` and the determinant ``>= −t s²`` (a symmetric 2×2 matrix is PSD exactly when
    its principal minors are non-negative). NaN entries fail. In plain floats: a loop over
    ``p`` of these is ~4× cheaper than the vectorised form at p = 6."""
    (a, b), (c, d) = cov
    ts = COV_TOL * max(abs(a), abs(b), abs(c), abs(d))
    return abs(b - c) <= ts and a >= -ts and d >= -ts and a * d - b * c >= -ts * ts / COV_TOL


def _psd_3x3_ok(cov: list[list[float]]) -> bool:
    """Whether ``cov`` (3×3 nested floats) is finite, symmetric and PSD within
    :data:`COV_TOL` of its largest absolute entry (every principal minor of order k at least
    ``-t s^k``)."""
    (a, b, c), (d, e, f), (g, h, i) = cov
    s = max(abs(a), abs(b), abs(c), abs(d), abs(e), abs(f), abs(g), abs(h), abs(i))
    ts = COV_TOL * s
    if not (abs(b - d) <= ts and abs(c - g) <= ts and abs(f - h) <= ts):
        return False
    minors1 = (a, e, i)
    minors2 = (a * e - b * d, a * i - c * g, e * i - f * h)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return (
        all(m >= -ts for m in minors1)
        and all(m >= -ts * s for m in minors2)
        and det >= -ts * s * s
        and math.isfinite(s)
    )


def _core_ok(arrays: dict[str, NDArray[Any]], expected: dict[str, tuple[int, ...]]) -> bool:
    """The cheap screen of :meth:`Estimate.validate` (a few µs): True only when every core
    field has its shape, a real dtype and finite values and both covariances pass the
    minors test. False sends the estimate to the precise checks, which name the problem."""
    for name, shape in expected.items():
        arr = arrays[name]
        if arr.shape != shape or arr.dtype.kind not in "fiu":
            return False
    total = sum(float(arr.sum()) for arr in arrays.values())
    if not math.isfinite(total):  # a non-finite entry (or an overflowing sum: re-checked)
        return False
    return _psd_3x3_ok(arrays["robot_cov"].tolist()) and all(
        _psd_2x2_ok(c) for c in arrays["parts_cov"].tolist()
    )


def _check_covariance(name: str, cov: FloatArray) -> None:
    """Raise ``ValueError`` naming the first matrix of ``cov`` ``(m, n, n)`` (finite) that is
    not symmetric, or not PSD, within :data:`COV_TOL` times its largest absolute entry."""
    scale = np.max(np.abs(cov), axis=(1, 2))
    asym = np.max(np.abs(cov - np.swapaxes(cov, 1, 2)), axis=(1, 2))
    where = (lambda i: "") if name == "robot_cov" else (lambda i: f"[{i}]")
    bad = np.flatnonzero(asym > COV_TOL * scale)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"Estimate.{name}{where(i)} is not symmetric: |C - C^T| = {asym[i]:.3g} for "
            f"entries of size {scale[i]:.3g}; got {cov[i].tolist()}"
        )
    ok = _psd_2x2_ok if cov.shape[1] == 2 else _psd_3x3_ok
    bad_psd = [k for k, c in enumerate(cov.tolist()) if not ok(c)]
    if bad_psd:
        i = bad_psd[0]
        low = float(np.linalg.eigvalsh(0.5 * (cov[i] + cov[i].T))[0])
        raise ValueError(
            f"Estimate.{name}{where(i)} is not positive semi-definite: smallest eigenvalue "
            f"{low:.3g}; got {cov[i].tolist()}"
        )


def validate_estimate(estimate: Any, n_parts: int) -> Estimate:
    """Check that a (possibly third-party) estimator returned a valid :class:`Estimate`.

    The environment harness (:func:`leaderboard.episode.run_episode`) calls it on every
    estimate (the one ``reset`` returns included) and re-raises a failure naming the step;
    in a suite run the episode then gets an ``error`` record.

    Parameters
    ----------
    estimate : Any
        What the estimator returned.
    n_parts : int
        ``p``, the number of parts of the task.

    Returns
    -------
    Estimate
        ``estimate`` itself, unchanged.

    Raises
    ------
    TypeError
        If ``estimate`` is not an :class:`Estimate`.
    ValueError
        If a field has the wrong shape or is not finite, or a covariance is not symmetric
        PSD (see :meth:`Estimate.validate`).
    """
    if not isinstance(estimate, Estimate):
        raise TypeError(
            f"an estimator must return estimators.Estimate, got {type(estimate).__name__}"
        )
    return estimate.validate(n_parts)


@runtime_checkable
class Estimator(Protocol):
    """Anything that turns observations and commanded actions into estimates."""

    def reset(self, obs: dict[str, Any], task: Task, *, rng: np.random.Generator) -> Estimate:
        """Start an episode from its first observation.

        Parameters
        ----------
        obs : dict
            The env's Dict observation after ``reset``: ``"observation"`` ``(4 + 3p,)``
            float32 (:func:`estimators.model.parse_observation` splits it),
            ``"achieved_goal"`` and ``"desired_goal"`` ``(2p,)``.
        task : Task
            The episode's constants (goals set).
        rng : numpy.random.Generator
            The estimator's own random stream.

        Returns
        -------
        Estimate
            The estimate of step 0.
        """
        ...

    def step(self, action: NDArray[np.floating], obs: dict[str, Any]) -> Estimate:
        """Advance by the commanded ``action`` and absorb the next observation.

        Parameters
        ----------
        action : (4,) ndarray
            ``[vx, vy, ω, grip]``, the action the environment executed this step
            (:func:`estimators.model.command_displacement` decodes it); ``None`` in the
            suites that withhold the command (the eq. 9 truth).
        obs : dict
            The Dict observation after the step.

        Returns
        -------
        Estimate
            The estimate of this step.
        """
        ...


#: Built-in estimators by name (lazy ``module:Class`` targets).
ESTIMATORS: dict[str, str] = {
    "raw": "estimators.raw:RawEstimator",
    "kalman": "estimators.kalman:KalmanEstimator",
    "sir-pf": "estimators.particle:SIRParticleEstimator",
    "opt-pf": "estimators.particle:OptimalParticleEstimator",
}


def _load_target(target: str) -> Any:
    module_name, _, attr = target.rpartition(":")
    if not module_name or not attr:
        raise ValueError(
            f"estimator spec {target!r} must be a built-in name {sorted(ESTIMATORS)}, "
            "'package.module:Class' or 'path/to/file.py:Class'"
        )
    return load_object(target)


def resolve_estimator_class(spec: str) -> Any:
    """Resolve a name, ``"package.module:Class"`` or ``"path/to/file.py:Class"``.

    Raises
    ------
    ValueError
        For an unknown built-in name (with a did-you-mean hint), a module that cannot be
        imported, or a missing attribute.
    """
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"estimator spec must be a non-empty string, got {spec!r}")
    if spec in ESTIMATORS:
        return _load_target(ESTIMATORS[spec])
    if ":" not in spec:
        hint = difflib.get_close_matches(spec, list(ESTIMATORS), n=3, cutoff=0.4)
        extra = f"; did you mean {' or '.join(repr(h) for h in hint)}?" if hint else ""
        raise ValueError(
            f"unknown estimator {spec!r}{extra} Built-ins: {sorted(ESTIMATORS)}; or give "
            "'package.module:Class' or 'path/to/file.py:Class'"
        )
    return _load_target(spec)


def _parameters(fn: Any) -> Mapping[str, inspect.Parameter] | None:
    """``inspect.signature(fn).parameters``, or None where it has no signature to read."""
    try:
        return inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return None


def accepted_keywords(cls: Any, *, strict: bool = False) -> set[str] | None:
    """Keyword names ``cls(...)`` accepts; ``None`` when it cannot be told (any may be).

    A constructor with ``**kwargs`` is taken to forward them to the next ``__init__`` in the
    MRO (the usual subclassing idiom, ``super().__init__(**kwargs)``), whose names are added
    in turn; the walk stops at the first constructor without ``**kwargs``. So a suite's
    ``n_particles`` reaches a particle-filter subclass and not a Kalman-filter subclass.

    With ``strict=True`` only a definite answer counts: ``None`` as soon as a constructor
    takes ``**kwargs`` (it may keep them rather than forward them, so no keyword can be
    called unknown); without, such a chain gives the names it provably uses.
    """
    names: set[str] = set()
    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    if not isinstance(cls, type):  # a factory function
        params = _parameters(cls)
        if params is None:
            return None
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            return None
        return {n for n, p in params.items() if p.kind in keyword}
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None:
            continue
        if klass is object:
            return names
        params = _parameters(init)
        if params is None:
            return None
        names |= {n for i, (n, p) in enumerate(params.items()) if i > 0 and p.kind in keyword}
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            return names
        if strict:
            return None
    return None


def make_estimator(spec: str, **kwargs: Any) -> Estimator:
    """Build an estimator from its spec string and keyword arguments.

    Parameters
    ----------
    spec : str
        ``"raw" | "kalman" | "sir-pf" | "opt-pf"``, ``"package.module:Class"`` or
        ``"path/to/file.py:Class"``.
    **kwargs
        Passed to the class (e.g. ``n_particles=1000``).

    Returns
    -------
    Estimator

    Raises
    ------
    ValueError
        Unknown name (with a did-you-mean hint) or an unloadable spec.
    TypeError
        A keyword the class does not take (the message lists those it does), or the object
        built lacks ``reset`` or ``step``.

    Examples
    --------
    >>> type(make_estimator("opt-pf", n_particles=50)).__name__
    'OptimalParticleEstimator'
    """
    cls = resolve_estimator_class(spec)
    names = accepted_keywords(cls, strict=True)
    unknown = sorted(set(kwargs) - names) if names is not None else []
    if unknown:
        raise TypeError(
            f"{spec!r} ({getattr(cls, '__name__', cls)}) takes no keyword(s) {unknown}; it "
            f"takes {sorted(names) if names else 'none'}"
        )
    est = cls(**kwargs)
    if not isinstance(est, Estimator):
        raise TypeError(
            f"{spec!r} built a {type(est).__name__}, which lacks reset(obs, task, *, rng) "
            "and/or step(action, obs)"
        )
    return est
