"""Statistics for the board: point estimates, bootstrap CIs, paired comparisons, ranks.

All resampling uses a fixed, seeded ``numpy.random.Generator`` (``seed=0`` unless given),
so a board rebuilt from the same records is identical. Intervals are percentile bootstrap
intervals (Efron & Tibshirani 1993, §13.3) over episodes; paired statistics resample the
*pairs* (episode indices shared by both methods: the same arrangement and noise).

Every metric has a direction (:data:`METRIC_DIRECTIONS`): "better" below means lower for
``dry``, ``kh``, collisions, RMSE and ``crlb_gap``, higher for ``success``.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CI",
    "DEFAULT_N_BOOT",
    "METRIC_DIRECTIONS",
    "RankEntry",
    "bootstrap_ci",
    "iqm",
    "lower_is_better",
    "paired_difference",
    "paired_ratio",
    "probability_of_improvement",
    "tie_groups",
    "unpaired_ratio",
]

FloatArray = NDArray[np.float64]
Statistic = Literal["mean", "iqm"] | Callable[[FloatArray], FloatArray]

#: Bootstrap resamples per interval.
DEFAULT_N_BOOT: int = 2000

#: ``"lower"`` or ``"higher"`` is better, per metric name.
METRIC_DIRECTIONS: dict[str, Literal["lower", "higher"]] = {
    "dry": "lower",
    "dry_ratio": "lower",
    "kh": "lower",
    "kh_ratio": "lower",
    "collisions": "lower",
    "steps": "lower",
    "rmse_robot": "lower",
    "rmse_parts": "lower",
    "crlb_gap": "lower",
    "crlb_gap_parts": "lower",
    "success": "higher",
    # the share of steps inside the per-step 95 % χ² interval of the NEES (0.95 for a
    # consistent filter; too small or too large covariances both lower it)
    "nees_robot_inside": "higher",
    "nees_parts_inside": "higher",
}


def lower_is_better(metric: str) -> bool:
    """Direction of ``metric`` (see :data:`METRIC_DIRECTIONS`).

    Raises
    ------
    ValueError
        For an unknown metric, with a did-you-mean hint.
    """
    try:
        return METRIC_DIRECTIONS[metric] == "lower"
    except KeyError:
        hint = difflib.get_close_matches(metric, list(METRIC_DIRECTIONS), n=2)
        extra = f"; did you mean {hint}?" if hint else ""
        raise ValueError(
            f"unknown metric {metric!r}{extra} Known: {sorted(METRIC_DIRECTIONS)} "
            "(add it to leaderboard.stats.METRIC_DIRECTIONS)"
        ) from None


@dataclass(frozen=True)
class CI:
    """A point estimate with a two-sided confidence interval.

    Attributes
    ----------
    estimate, low, high : float
        ``nan`` when there are no data.
    n : int
        Number of observations (or pairs) it is based on.
    level : float
        Coverage, e.g. 0.95.
    """

    estimate: float
    low: float
    high: float
    n: int
    level: float = 0.95

    def contains(self, value: float) -> bool:
        """Whether ``low <= value <= high`` (False when the interval is undefined)."""
        return bool(self.low <= value <= self.high)

    def fmt(self, digits: int = 3) -> str:
        """``"est [low, high]"`` with ``digits`` significant digits."""
        if not np.isfinite(self.estimate):
            return "–"
        f = f"{{:.{digits}g}}"
        return f"{f.format(self.estimate)} [{f.format(self.low)}, {f.format(self.high)}]"


def _clean(x: ArrayLike, name: str = "x") -> FloatArray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of per-episode values, got shape {a.shape}")
    return a[np.isfinite(a)]


def iqm(x: ArrayLike, axis: int = -1) -> FloatArray:
    """Interquartile mean: the mean of the middle half (``scipy.stats.trim_mean(x, 0.25)``).

    ``⌊n/4⌋`` values are cut from each end after sorting (as ``scipy`` and ``rliable`` do),
    so for ``n < 4`` it is the mean.

    Parameters
    ----------
    x : array_like
        Values; reduced along ``axis``.

    Examples
    --------
    >>> float(iqm([1.0, 2.0, 3.0, 4.0, 100.0, 5.0, 6.0, 7.0]))
    4.5
    """
    a = np.sort(np.asarray(x, dtype=float), axis=axis)
    n = a.shape[axis]
    cut = n // 4
    mid = np.take(a, np.arange(cut, n - cut), axis=axis)
    out: FloatArray = np.mean(mid, axis=axis)
    return out


def _stat_fn(stat: Statistic) -> Callable[[FloatArray], FloatArray]:
    if stat == "mean":
        return lambda a: np.mean(a, axis=-1)
    if stat == "iqm":
        return lambda a: iqm(a, axis=-1)
    if callable(stat):
        return stat
    raise ValueError(f"stat must be 'mean', 'iqm' or a callable reducing axis -1, got {stat!r}")


def _percentile_ci(point: float, boot: FloatArray, n: int, level: float) -> CI:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
    return CI(float(point), float(lo), float(hi), n, level)


def _check_level(level: float, n_boot: int) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be a positive int, got {n_boot!r}")


def bootstrap_ci(
    x: ArrayLike,
    stat: Statistic = "mean",
    *,
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> CI:
    """Percentile bootstrap CI of a statistic of one sample.

    Parameters
    ----------
    x : (n,) array_like
        Per-episode values; non-finite entries are dropped.
    stat : {"mean", "iqm"} or callable
        The statistic; a callable maps ``(B, n)`` to ``(B,)`` (and ``(n,)`` to a scalar).
    n_boot : int
        Number of resamples.
    level : float
        Coverage.
    seed : int
        Seed of the resampling ``Generator`` (fixed: reproducible boards).

    Returns
    -------
    CI
        ``n = 0`` gives all-``nan``; ``n = 1`` a zero-width interval.
    """
    _check_level(level, n_boot)
    a = _clean(x)
    n = a.size
    if n == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0, level)
    fn = _stat_fn(stat)
    point = float(fn(a[None, :])[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(n_boot), n))
    return _percentile_ci(point, fn(a[idx]), n, level)


def _pairs(x: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    a = np.asarray(x, dtype=float)
    b = np.asarray(y, dtype=float)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(
            f"paired samples must be 1-D arrays of equal length (one entry per shared "
            f"episode), got shapes {a.shape} and {b.shape}"
        )
    keep = np.isfinite(a) & np.isfinite(b)
    return a[keep], b[keep]


def paired_difference(
    x: ArrayLike,
    y: ArrayLike,
    stat: Statistic = "mean",
    *,
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> CI:
    """Bootstrap CI of ``stat(x − y)`` over paired episodes.

    Parameters
    ----------
    x, y : (n,) array_like
        Values of two methods on the same episodes (entry ``i`` of both is episode ``i``);
        pairs with a non-finite member are dropped.
    stat, n_boot, level, seed
        As in :func:`bootstrap_ci`.

    Returns
    -------
    CI
        Of the difference ``x − y`` (negative: ``x`` lower).
    """
    a, b = _pairs(x, y)
    return bootstrap_ci(a - b, stat, n_boot=n_boot, level=level, seed=seed)


def paired_ratio(
    x: ArrayLike,
    y: ArrayLike,
    *,
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> CI:
    """Bootstrap CI of ``mean(x) / mean(y) − 1`` over paired episodes (a relative
    difference that cannot fall below −100 % for positive metrics: both means are taken on
    the same resample of pairs).

    Parameters
    ----------
    x, y : (n,) array_like
        Values of two methods on the same episodes; pairs with a non-finite member are
        dropped. ``y``'s resampled means must be non-zero.
    n_boot, level, seed
        As in :func:`bootstrap_ci`.

    Returns
    -------
    CI
        Of the relative difference (negative: ``x`` lower).
    """
    _check_level(level, n_boot)
    a, b = _pairs(x, y)
    n = a.size
    if n == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0, level)
    if not np.mean(b) != 0:
        raise ValueError("paired_ratio needs mean(y) != 0")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(n_boot), n))
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = a[idx].mean(axis=1) / b[idx].mean(axis=1) - 1.0
    boot = boot[np.isfinite(boot)]
    return _percentile_ci(float(np.mean(a) / np.mean(b) - 1.0), boot, n, level)


def unpaired_ratio(
    x: ArrayLike,
    y: ArrayLike,
    *,
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> CI:
    """Bootstrap CI of ``mean(x) / mean(y) − 1`` for two independent samples (each resampled
    on its own: different episodes, no pairing); :func:`paired_ratio` for shared ones.

    Parameters
    ----------
    x, y : (n_x,), (n_y,) array_like
        Non-finite entries are dropped.
    n_boot, level, seed
        As in :func:`bootstrap_ci`.

    Returns
    -------
    CI
        ``n`` is the size of ``x``; all-``nan`` when a sample is empty or ``mean(y)`` is 0.
    """
    _check_level(level, n_boot)
    a, b = _clean(x, "x"), _clean(y, "y")
    if a.size == 0 or b.size == 0 or np.mean(b) == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0, level)
    rng = np.random.default_rng(seed)
    ba = a[rng.integers(0, a.size, (int(n_boot), a.size))].mean(axis=1)
    bb = b[rng.integers(0, b.size, (int(n_boot), b.size))].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = ba / bb - 1.0
    boot = boot[np.isfinite(boot)]
    return _percentile_ci(float(np.mean(a) / np.mean(b) - 1.0), boot, int(a.size), level)


def probability_of_improvement(
    x: ArrayLike,
    y: ArrayLike,
    *,
    lower_is_better: bool,
    paired: bool = True,
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> CI:
    """Probability that method X beats method Y, with a bootstrap CI.

    Paired (default): ``P = mean_i [1(x_i better than y_i) + ½·1(x_i = y_i)]`` over shared
    episodes, resampling the pairs. Unpaired: the Mann–Whitney form over all ``(i, j)``,
    ``P = U / (n m)`` (Agarwal et al. 2021, "probability of improvement"), resampling each
    sample independently.

    Parameters
    ----------
    x, y : (n,) and (n,) or (m,) array_like
        Values of X and Y (equal length and aligned when paired).
    lower_is_better : bool
        The metric's direction (:func:`lower_is_better`).
    paired : bool
        Paired (same episodes) or unpaired comparison.
    n_boot, level, seed
        As in :func:`bootstrap_ci`.

    Returns
    -------
    CI
        ``0.5`` means no difference; ``n`` is the number of pairs (paired) or ``n·m``.
    """
    _check_level(level, n_boot)
    sign = -1.0 if lower_is_better else 1.0
    rng = np.random.default_rng(seed)
    if paired:
        a, b = _pairs(x, y)
        n = a.size
        if n == 0:
            return CI(float("nan"), float("nan"), float("nan"), 0, level)
        score = 0.5 * (1.0 + np.sign(sign * (a - b)))
        idx = rng.integers(0, n, size=(int(n_boot), n))
        return _percentile_ci(float(score.mean()), score[idx].mean(axis=1), n, level)
    a, b = _clean(x, "x"), _clean(y, "y")
    if a.size == 0 or b.size == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0, level)

    def pi(u: FloatArray, v: FloatArray) -> float:
        s = np.sign(sign * (u[:, None] - v[None, :]))
        return float(np.mean(0.5 * (1.0 + s)))

    point = pi(a, b)
    boot = np.empty(int(n_boot))
    for i in range(int(n_boot)):
        boot[i] = pi(a[rng.integers(0, a.size, a.size)], b[rng.integers(0, b.size, b.size)])
    return _percentile_ci(point, boot, a.size * b.size, level)


@dataclass(frozen=True)
class RankEntry:
    """One method's place in :func:`tie_groups`.

    Attributes
    ----------
    label : str
        Method label.
    rank : int
        Competition rank ("1, 1, 3"): 1 + the number of methods in better groups.
    group : int
        0-based tie-group index (0 = best).
    estimate : float
        The method's point estimate of ``stat``.
    diff_to_leader : CI or None
        Paired CI of ``stat(method − leader)``; None for the group's leader.
    """

    label: str
    rank: int
    group: int
    estimate: float
    diff_to_leader: CI | None


def tie_groups(
    samples: Mapping[str, Mapping[Any, float]],
    *,
    lower_is_better: bool,
    stat: Statistic = "mean",
    n_boot: int = DEFAULT_N_BOOT,
    level: float = 0.95,
    seed: int = 0,
) -> list[RankEntry]:
    """Rank methods, sharing a place while the paired CI to the group's best contains 0.

    Methods are ordered by their point estimate (best first). The best unplaced method
    leads a group; each next method joins it while the paired bootstrap CI of
    ``stat(method − leader)`` (over the episodes both have) contains 0; the first that does
    not starts the next group. Methods sharing no episode with the leader start a new group.

    Parameters
    ----------
    samples : mapping label -> mapping episode key -> value
        Per-method values keyed by episode (e.g. ``(split, index)``) so pairs can be formed.
    lower_is_better : bool
        Metric direction.
    stat, n_boot, level, seed
        As in :func:`bootstrap_ci`.

    Returns
    -------
    list of RankEntry
        In rank order; methods without finite values are omitted.

    Examples
    --------
    >>> r = tie_groups({"a": {0: 1.0, 1: 2.0}, "b": {0: 5.0, 1: 6.0}}, lower_is_better=True)
    >>> [(e.label, e.rank) for e in r]
    [('a', 1), ('b', 2)]
    """
    fn = _stat_fn(stat)
    est: dict[str, float] = {}
    for label, vals in samples.items():
        v = _clean(np.fromiter(vals.values(), dtype=float, count=len(vals)))
        if v.size:
            est[label] = float(fn(v[None, :])[0])
    sign = 1.0 if lower_is_better else -1.0
    order: Sequence[str] = sorted(est, key=lambda m: (sign * est[m], m))
    out: list[RankEntry] = []
    group = -1
    leader: str | None = None
    rank = 0
    for pos, label in enumerate(order):
        diff: CI | None = None
        joined = False
        if leader is not None:
            keys = sorted(set(samples[label]) & set(samples[leader]), key=repr)
            if keys:
                x = np.array([samples[label][k] for k in keys], dtype=float)
                y = np.array([samples[leader][k] for k in keys], dtype=float)
                diff = paired_difference(x, y, stat, n_boot=n_boot, level=level, seed=seed)
                joined = diff.n > 0 and diff.contains(0.0)
        if not joined:
            group += 1
            leader = label
            rank = pos + 1
            diff = None
        out.append(RankEntry(label, rank, group, est[label], diff))
    return out
