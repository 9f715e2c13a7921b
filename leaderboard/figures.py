"""The paper's figures, drawn from result records (docs/MODEL.md §8, seed Figs 1–6).

* Figs 1–3 (:func:`plot_task_figure`), one per noise level (low, medium, high): ``dry`` and
  ``kh``, each divided by the noise-free run of the same arrangement (``dry_ratio``,
  ``kh_ratio``; 1 = as good as without noise), against the task difficulty (easy 23,
  medium 26, hard 30), one line per method with 95 % bootstrap CIs as error bars. A point
  whose cell has more than half of its episodes truncated (the step limit came first,
  :mod:`leaderboard.outcome`) is drawn with an open marker and a '†', explained in a
  caption line.
* Figs 4–6 (:func:`plot_crlb_figure`), one per noise level of ``crlb-v3``: the position
  CRLB (the full posterior bound and the seed's eq. 10) and the particle filter's
  Monte-Carlo RMSE per step, against the step index (the move phase shaded where most runs
  are in it) and against phase-aligned time (runs aligned at their first engage→move
  switch). Per-step values combine runs in the squared domain:
  ``RMSE_k = sqrt(mean_runs sq_err_k)``, ``CRLB_k = sqrt(mean_runs bound_k²)``.

The curves of Figs 4–6 come from :func:`crlb_curves`, which reads the per-step lists of an
eq. 9 record's metrics (``sq_err``, ``bound_full_sq``, ``bound_seed_sq``, ``seed_valid``,
``phase``). Drawing uses matplotlib's object API on an Agg canvas
(:class:`matplotlib.backends.backend_agg.FigureCanvasAgg`), so importing or calling this
module never changes pyplot's global backend.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from leaderboard.stats import CI

__all__ = [
    "CRLB_KEYS",
    "DIFFICULTY_X",
    "NOISE_LEVELS",
    "TRUNCATED_CAPTION",
    "TRUNCATED_MARK",
    "CrlbCurves",
    "crlb_curves",
    "first_switch",
    "plot_crlb_figure",
    "plot_task_figure",
    "step_array",
]

FloatArray = NDArray[np.float64]

#: x position of each named difficulty (docs/MODEL.md §1.2: easy 23, medium 26, hard 30).
DIFFICULTY_X: dict[str, float] = {"easy": 23.0, "medium": 26.0, "hard": 30.0}
#: Noise levels in figure order (fig1/fig4 = low, fig2/fig5 = medium, fig3/fig6 = high).
NOISE_LEVELS: tuple[str, ...] = ("low", "medium", "high")
#: Per-step keys an eq. 9 (``crlb-v3``) record must carry for Figs 4–6.
CRLB_KEYS: tuple[str, ...] = ("sq_err", "bound_full_sq", "bound_seed_sq", "seed_valid", "phase")

_TASK_PANELS: tuple[tuple[str, str], ...] = (
    ("dry_ratio", "dry / dry (noise-free)"),
    ("kh_ratio", "kh / max(kh (noise-free), ε_g/ρ)"),
)
#: The mark of a Figs 1–3 point whose cell is dominated by truncated episodes, and its caption.
TRUNCATED_MARK: str = "†"
TRUNCATED_CAPTION: str = (
    "† open marker: more than half of the cell's episodes were truncated (step limit reached)"
)


def step_array(values: Sequence[Any] | None) -> FloatArray:
    """A per-step list of a record (JSON ``null`` for a non-finite value) as floats.

    ``None`` entries become ``nan``; booleans become 0/1.
    """
    if values is None:
        return np.zeros(0)
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


def first_switch(phase: Sequence[str]) -> int | None:
    """Index ``k`` of the first engage→move switch (``phase[k-1] == "engage"``,
    ``phase[k] == "move"``), or None when the run never switches."""
    for k in range(1, len(phase)):
        if phase[k - 1] == "engage" and phase[k] == "move":
            return k
    return None


@dataclass(frozen=True)
class CrlbCurves:
    """Monte-Carlo curves of one noise level of ``crlb-v3`` (the data of one of Figs 4–6).

    Arrays indexed by step ``k`` (``steps``) or by aligned time ``t = k − k_switch``
    (``aligned_t``) hold, at each index, the statistic over the runs that have it.

    Attributes
    ----------
    noise : str
    n_runs : int
        Runs with the per-step keys.
    n_aligned : int
        Runs with an engage→move switch (the aligned curves use only these).
    steps, rmse, full, seed, move_frac, count : (K,) ndarray
        Step index; ``sqrt(mean sq_err)``; ``sqrt(mean bound_full_sq)``; ``sqrt(mean
        bound_seed_sq)`` over the runs whose seed bound is valid at that step (``nan`` where
        none is); the fraction of runs in the move phase; the number of runs alive.
    seed_count : (K,) ndarray
        Runs whose seed bound is valid at each step.
    aligned_t, aligned_rmse, aligned_full, aligned_seed, aligned_move_frac,
    aligned_count : (T,) ndarray
        The same against phase-aligned time.
    min_runs : int
        Indices with fewer runs alive than this are cut from the plots (not from the data).
    """

    noise: str
    n_runs: int
    n_aligned: int
    steps: FloatArray
    rmse: FloatArray
    full: FloatArray
    seed: FloatArray
    move_frac: FloatArray
    count: FloatArray
    seed_count: FloatArray
    aligned_t: FloatArray
    aligned_rmse: FloatArray
    aligned_full: FloatArray
    aligned_seed: FloatArray
    aligned_move_frac: FloatArray
    aligned_count: FloatArray
    min_runs: int


def _run_arrays(m: Mapping[str, Any]) -> dict[str, FloatArray] | None:
    if any(m.get(k) is None for k in CRLB_KEYS):
        return None
    phase = [str(p) for p in m["phase"]]
    arrs = {
        "sq_err": step_array(m["sq_err"]),
        "full": step_array(m["bound_full_sq"]),
        "seed": step_array(m["bound_seed_sq"]),
        "valid": step_array(m["seed_valid"]),
        "move": np.array([p == "move" for p in phase], dtype=float),
    }
    n = min(a.size for a in arrs.values())
    if n == 0:
        return None
    out = {k: a[:n] for k, a in arrs.items()}
    valid = (out["valid"] > 0.5) & np.isfinite(out["seed"])
    out["seed"] = np.where(valid, out["seed"], np.nan)
    out["valid"] = valid.astype(float)
    sw = first_switch(phase[:n])
    out["switch"] = np.array([-1.0 if sw is None else float(sw)])
    return out


def _stack(
    runs: Sequence[dict[str, FloatArray]], offsets: Sequence[int], length: int
) -> dict[str, FloatArray]:
    """Sum over runs of each per-step array placed at ``offset`` in a ``length`` axis."""
    keys = ("sq_err", "full", "seed", "valid", "move")
    sums = {k: np.zeros(length) for k in keys}
    count = np.zeros(length)
    for run, off in zip(runs, offsets, strict=True):
        n = run["sq_err"].size
        sl = slice(off, off + n)
        count[sl] += 1.0
        for k in keys:
            v = run[k]
            sums[k][sl] += np.where(np.isfinite(v), v, 0.0)
    sums["count"] = count
    return sums


def _curves(sums: dict[str, FloatArray]) -> tuple[FloatArray, ...]:
    count = sums["count"]
    alive = np.maximum(count, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rmse = np.sqrt(sums["sq_err"] / alive)
        full = np.sqrt(sums["full"] / alive)
        seed = np.where(sums["valid"] > 0, np.sqrt(sums["seed"] / sums["valid"]), np.nan)
        move = sums["move"] / alive
    dead = count == 0
    for a in (rmse, full, move):
        a[dead] = np.nan
    return rmse, full, seed, move, count, sums["valid"]


def crlb_curves(
    metrics: Sequence[Mapping[str, Any]], noise: str, *, min_runs: int | None = None
) -> CrlbCurves | None:
    """Monte-Carlo RMSE and bounds per step from the metrics of ``crlb-v3`` runs.

    Parameters
    ----------
    metrics : sequence of dict
        The ``metrics`` of the ok records of one noise level (one method).
    noise : str
        Its noise level (a label only).
    min_runs : int, optional
        Plot cut (default ``max(2, 10 % of the runs)``, or 1 for a single run).

    Returns
    -------
    CrlbCurves or None
        None when no record has all of :data:`CRLB_KEYS`.
    """
    runs = [r for r in (_run_arrays(m) for m in metrics) if r is not None]
    if not runs:
        return None
    length = max(r["sq_err"].size for r in runs)
    by_step = _curves(_stack(runs, [0] * len(runs), length))
    aligned = [r for r in runs if r["switch"][0] >= 0]
    if aligned:
        sw = [int(r["switch"][0]) for r in aligned]
        lead = max(sw)
        span = max(lead - s + r["sq_err"].size for s, r in zip(sw, aligned, strict=True))
        by_t = _curves(_stack(aligned, [lead - s for s in sw], span))
        t = np.arange(span, dtype=float) - lead
    else:
        empty = np.zeros(0)
        by_t = (empty,) * 6
        t = empty
    if min_runs is None:
        min_runs = 1 if len(runs) == 1 else max(2, math.ceil(0.1 * len(runs)))
    return CrlbCurves(
        noise=noise,
        n_runs=len(runs),
        n_aligned=len(aligned),
        steps=np.arange(length, dtype=float),
        rmse=by_step[0],
        full=by_step[1],
        seed=by_step[2],
        move_frac=by_step[3],
        count=by_step[4],
        seed_count=by_step[5],
        aligned_t=t,
        aligned_rmse=by_t[0],
        aligned_full=by_t[1],
        aligned_seed=by_t[2],
        aligned_move_frac=by_t[3],
        aligned_count=by_t[4],
        min_runs=int(min_runs),
    )


def _new_figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    # a fixed layout: constrained/tight layout doubles the drawing time
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.17, top=0.86, wspace=0.26)
    FigureCanvasAgg(fig)
    return fig


def _x_of(difficulty: Any) -> float:
    if isinstance(difficulty, str):
        if difficulty not in DIFFICULTY_X:
            raise ValueError(
                f"difficulty must be one of {sorted(DIFFICULTY_X)} or a number, got {difficulty!r}"
            )
        return DIFFICULTY_X[difficulty]
    return float(difficulty)


def _color(i: int) -> tuple[float, float, float, float]:
    """The ``i``-th of ten distinct colours (matplotlib's ``tab10``)."""
    from matplotlib import colormaps

    r, g, b, a = colormaps["tab10"](i % 10)
    return (float(r), float(g), float(b), float(a))


@dataclass
class _MethodPoints:
    """One method's points in one Figs 1–3 panel (x shifted so the methods do not overlap)."""

    xs: list[float] = field(default_factory=list)
    ys: list[float] = field(default_factory=list)  # means
    lo: list[float] = field(default_factory=list)  # mean − CI low
    hi: list[float] = field(default_factory=list)  # CI high − mean
    #: (x, mean, top of the CI) of the points whose cell is dominated by truncation
    flagged: list[tuple[float, float, float]] = field(default_factory=list)


def _method_points(
    pts: Mapping[Any, CI], i: int, n_labels: int, marked: Collection[Any], width: float = 0.5
) -> _MethodPoints:
    """The finite points of method ``i`` of ``n_labels``, sorted by difficulty.

    Returns
    -------
    _MethodPoints
        With the points of the difficulties in ``marked`` also in ``flagged``.
    """
    out = _MethodPoints()
    for d, ci in sorted(pts.items(), key=lambda kv: _x_of(kv[0])):
        if not math.isfinite(ci.estimate):
            continue
        shift = (i - (n_labels - 1) / 2) * width / max(n_labels, 1)
        out.xs.append(_x_of(d) + shift)
        out.ys.append(ci.estimate)
        out.lo.append(ci.estimate - ci.low)
        out.hi.append(ci.high - ci.estimate)
        if d in marked:
            top = ci.high if math.isfinite(ci.high) else ci.estimate
            out.flagged.append((out.xs[-1], ci.estimate, top))
    return out


def _draw_method(ax: Any, p: _MethodPoints, label: str, i: int) -> None:
    """Draw one method's error bars, and an open marker and :data:`TRUNCATED_MARK` at each
    flagged point."""
    # one distinct colour per method (tab10), whatever the style's cycle holds
    bar = ax.errorbar(
        p.xs, p.ys, yerr=[p.lo, p.hi], marker="o", capsize=3, label=label, color=_color(i)
    )
    color = bar.lines[0].get_color()
    if p.flagged:
        ax.margins(y=0.1)  # room for the marks above the CIs
    for fx, fy, top in p.flagged:
        # an open (white-filled) marker over the filled one, and the mark above the CI
        ax.plot([fx], [fy], marker="o", ls="none", mfc="white", mec=color, zorder=3)
        ax.annotate(
            TRUNCATED_MARK,
            (fx, top),
            xytext=(0, 3),
            textcoords="offset points",
            ha="center",
            va="bottom",
            color=color,
            fontsize=11,
            gid="truncated-mark",
        )


def _draw_task_panel(
    ax: Any,
    metric: str,
    ylabel: str,
    series: Mapping[str, Mapping[str, Mapping[Any, CI]]],
    marks: Mapping[str, set[Any]],
) -> bool:
    """Draw one metric's panel of a Figs 1–3 figure: every method, the axes, the legend.

    Returns
    -------
    bool
        Whether some point was flagged as truncation-dominated.
    """
    labels = list(series)
    drawn = any_mark = False
    for i, label in enumerate(labels):
        p = _method_points(series[label].get(metric, {}), i, len(labels), marks.get(label, ()))
        if not p.xs:
            continue
        drawn = True
        any_mark = any_mark or bool(p.flagged)
        _draw_method(ax, p, label, i)
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set_xticks(sorted(DIFFICULTY_X.values()))
    ax.set_xticklabels([f"{v:g}\n{k}" for k, v in DIFFICULTY_X.items()])
    ax.set_xlabel("difficulty (100·C(p,2) / ln β_g)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if not drawn:
        ax.text(0.5, 0.5, f"no {metric} in the records", ha="center", transform=ax.transAxes)
    elif metric == _TASK_PANELS[0][0]:
        ax.legend(fontsize=8)
    return any_mark


def plot_task_figure(
    path: str | Path,
    noise: str,
    series: Mapping[str, Mapping[str, Mapping[Any, CI]]],
    *,
    title: str | None = None,
    truncated: Mapping[str, Collection[Any]] | None = None,
) -> Path:
    """One of Figs 1–3: ``dry_ratio`` and ``kh_ratio`` against difficulty at one noise level.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    noise : str
        The noise level (title).
    series : mapping method label -> metric -> difficulty -> CI
        Means and 95 % CIs; metrics ``dry_ratio`` and ``kh_ratio`` (a missing one leaves
        its panel with a note). Difficulty is a name (``easy``/``medium``/``hard``) or a
        value.
    title : str, optional
        Figure title (default names the noise level).
    truncated : mapping method label -> difficulties, optional
        The points whose cell has more than half of its episodes truncated: drawn with an
        open marker and :data:`TRUNCATED_MARK`, with :data:`TRUNCATED_CAPTION` below the
        axes (text artists with ``gid="truncated-mark"`` / ``"truncated-caption"``).

    Returns
    -------
    Path
    """
    marks = {lbl: set(ds) for lbl, ds in (truncated or {}).items() if ds}
    any_mark = False
    fig = _new_figure(10.0, 4.2)
    axes = fig.subplots(1, 2)
    for ax, (metric, ylabel) in zip(axes, _TASK_PANELS, strict=True):
        any_mark = _draw_task_panel(ax, metric, ylabel, series, marks) or any_mark
    fig.suptitle(title or f"noise {noise}: mean and 95 % bootstrap CI over arrangements")
    if any_mark:
        fig.subplots_adjust(bottom=0.21)
        fig.text(
            0.5,
            0.01,
            TRUNCATED_CAPTION,
            ha="center",
            va="bottom",
            fontsize=8,
            gid="truncated-caption",
        )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def _shade(ax: Any, x: FloatArray, move_frac: FloatArray) -> None:
    """Shade the spans of ``x`` where more than half of the runs are in the move phase."""
    inside = np.nan_to_num(move_frac) > 0.5
    if x.size == 0 or not inside.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
    first = True
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(
            x[a] - 0.5,
            x[b - 1] + 0.5,
            color="tab:orange",
            alpha=0.12,
            lw=0,
            label="move phase (most runs)" if first else None,
        )
        first = False


def _bound_panel(
    ax: Any,
    x: FloatArray,
    rmse: FloatArray,
    full: FloatArray,
    seed: FloatArray,
    move: FloatArray,
    count: FloatArray,
    min_runs: int,
    xlabel: str,
) -> None:
    keep = count >= min_runs
    if not keep.any():
        ax.text(0.5, 0.5, "no runs", ha="center", transform=ax.transAxes)
        return
    xs = x[keep]
    _shade(ax, xs, move[keep])
    ax.plot(xs, rmse[keep], color="tab:blue", lw=1.2, label="PF RMSE (Monte Carlo)")
    ax.plot(xs, full[keep], color="k", lw=1.2, label="CRLB, full (Tichavský 1998)")
    s = seed[keep]
    if np.isfinite(s).any():
        ax.plot(xs, s, color="tab:red", lw=1.0, ls="--", label="CRLB, seed eq. 10")
    vals = np.concatenate([rmse[keep], full[keep], s])
    pos = vals[np.isfinite(vals) & (vals > 0)]
    if pos.size:
        from matplotlib import ticker

        ax.set_yscale("log")
        plain = ticker.FuncFormatter(lambda v, _: f"{v:.3g}")
        ax.yaxis.set_major_formatter(plain)
        # label the minor ticks only when the axis spans less than about a decade
        # the seed's bound can collapse by many decades: keep the axis on the other curves
        ref = np.concatenate([rmse[keep], full[keep]])
        ref = ref[np.isfinite(ref) & (ref > 0)]
        if ref.size:
            bottom = max(float(pos.min()), 0.01 * float(ref.min()))
            ax.set_ylim(bottom=0.8 * bottom, top=1.25 * float(pos.max()))
            pos = pos[pos >= bottom]
        narrow = float(pos.max()) / float(pos.min()) < 20.0
        ax.yaxis.set_minor_formatter(plain if narrow else ticker.NullFormatter())
    ax.set_xlabel(xlabel)
    ax.set_ylabel("position error (workspace units)")
    ax.grid(alpha=0.3, which="both")


def plot_crlb_figure(path: str | Path, curves: CrlbCurves, *, title: str | None = None) -> Path:
    """One of Figs 4–6: bounds and PF RMSE against step and against phase-aligned time.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    curves : CrlbCurves
        From :func:`crlb_curves`.
    title : str, optional

    Returns
    -------
    Path
    """
    c = curves
    fig = _new_figure(11.0, 4.4)
    ax1, ax2 = fig.subplots(1, 2)
    _bound_panel(ax1, c.steps, c.rmse, c.full, c.seed, c.move_frac, c.count, c.min_runs, "step k")
    ax1.set_title(f"against step ({c.n_runs} runs)", fontsize=10)
    ax1.legend(fontsize=8)
    _bound_panel(
        ax2,
        c.aligned_t,
        c.aligned_rmse,
        c.aligned_full,
        c.aligned_seed,
        c.aligned_move_frac,
        c.aligned_count,
        c.min_runs,
        "steps since the first engage→move switch",
    )
    if c.aligned_t.size:
        ax2.axvline(0.0, color="0.3", lw=0.8, ls=":")
    ax2.set_title(f"phase-aligned ({c.n_aligned} runs with a switch)", fontsize=10)
    fig.suptitle(
        title
        or f"crlb-v3, noise {c.noise}: CRLB vs particle-filter RMSE (hard, p = 3); "
        f"steps with < {c.min_runs} runs left out"
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out
