"""The estimator record, protocol and registry (docs/MODEL.md §5.1, §9).

An estimator is any object with ``reset(obs, task, *, rng) -> Estimate`` and
``step(action, obs) -> Estimate``. Built-ins are named by short strings (``raw``,
``kalman``, ``sir-pf``, ``opt-pf``); third-party estimators by ``"package.module:Class"``
(importable) or ``"path/to/file.py:Class"``. :func:`make_estimator` resolves all three.
"""

from __future__ import annotations

import difflib
import inspect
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
        """Check shapes and finiteness; return ``self``.

        Parameters
        ----------
        n_parts : int
            ``p``, the number of parts of the task.

        Raises
        ------
        ValueError
            Naming the field, its actual shape and the expected one, or the non-finite
            entry.
        """
        expected: dict[str, tuple[int, ...]] = {
            "robot_mean": (3,),
            "robot_cov": (3, 3),
            "parts_mean": (n_parts, 2),
            "parts_cov": (n_parts, 2, 2),
        }
        for name, shape in expected.items():
            _check_array(name, getattr(self, name), shape)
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


def validate_estimate(estimate: Any, n_parts: int) -> Estimate:
    """Check that a (possibly third-party) estimator returned a valid :class:`Estimate`.

    Raises
    ------
    TypeError
        If ``estimate`` is not an :class:`Estimate`.
    ValueError
        If a field has the wrong shape or is not finite (see :meth:`Estimate.validate`).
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
        """Start an episode from its first observation."""
        ...

    def step(self, action: NDArray[np.floating], obs: dict[str, Any]) -> Estimate:
        """Advance by the commanded ``action`` (4,) and absorb the next observation."""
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
        try:
            params = inspect.signature(cls).parameters
        except (TypeError, ValueError):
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
        try:
            params = inspect.signature(init).parameters
        except (TypeError, ValueError):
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
