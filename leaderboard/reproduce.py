"""``parts-bench reproduce``: the paper's experiments, figures and claims from records.

:func:`reproduce` runs ``paper-v3`` (seed Figs 1–3) for the paper's methods and the two
that answer the motion-model question, with the suite's noise-free reference runs, and
``crlb-v3`` (seed Figs 4–6, the eq. 9 truth of :mod:`leaderboard.eq9`) for the seed's
particle filter; then :func:`summarize` derives, from the records only,

* ``figures/fig1.png`` … ``fig3.png`` (``dry`` and ``kh`` ratios against difficulty per
  noise level) and ``fig4.png`` … ``fig6.png`` (CRLB and PF RMSE against step and
  phase-aligned time), with the curves of Figs 4–6 as ``fig4.csv`` … ``fig6.csv``;
* ``summary.md``: the numbers behind every figure, the posterior (excess) kurtosis, each
  claim of docs/MODEL.md §8 marked **held**, **not held** or **inconclusive** with paired
  bootstrap evidence (:mod:`leaderboard.stats`), and the answer to "with the commanded
  velocity known, does the seed's closed-loop motion model beat a Kalman filter with the
  control input?";
* how the episodes ended (:mod:`leaderboard.outcome`): outcome shares per cell and method
  of both suites, and a caveat on every claim resting on ``dry``/``kh`` of paper-v3 cells
  in which truncated episodes are more than half (marked † in Figs 1–3 too).

:func:`summarize` is deterministic (fixed bootstrap seeds, records sorted by episode), so
running it again on the same records writes the same ``summary.md``. Records already
present are reused (the runner resumes), so an interrupted reproduction is continued by
running it again.

Decision rules (stated in the summary too): a paired difference is *significant* when its
95 % CI excludes 0; "markedly" means a relative reduction of at least :data:`MARKED`
(20 %) of the baseline's mean on the same pairs.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from leaderboard import crlb, stats
from leaderboard.board import DEFAULT_KH_FLOOR, add_reference_ratios
from leaderboard.consistency import chi2_interval
from leaderboard.eq9 import DECAYED_BOUND
from leaderboard.figures import (
    CRLB_KEYS,
    DIFFICULTY_X,
    NOISE_LEVELS,
    CrlbCurves,
    crlb_curves,
    plot_crlb_figure,
    plot_task_figure,
    step_array,
)
from leaderboard.markdown import md_table
from leaderboard.outcome import (
    OUTCOME_NAMES,
    OUTCOMES,
    outcome_counts,
    share_columns,
    truncation_dominated,
)
from leaderboard.records import MethodSpec, latest_records, read_records

if TYPE_CHECKING:
    from leaderboard.runner import RunSummary

__all__ = [
    "CRLB_METHODS",
    "EPISODE_FN",
    "KURTOSIS_RANGE",
    "MARKED",
    "PAPER_METHODS",
    "Verdict",
    "add_reproduce_parser",
    "crlb_unavailable",
    "reproduce",
    "summarize",
]

#: The episode function of both suites (it hands eq. 9 suites to :mod:`leaderboard.eq9`).
EPISODE_FN = "leaderboard.evaluate:evaluate_episode"

RAW = MethodSpec(policy="nav", estimator="raw")
PF = MethodSpec(policy="nav", estimator="opt-pf", estimator_kwargs={"motion": "closed-loop"})
KALMAN = MethodSpec(policy="nav", estimator="kalman")
PF_CI = MethodSpec(policy="nav", estimator="opt-pf", estimator_kwargs={"motion": "control-input"})

#: ``paper-v3`` methods: the paper's two, and the two that answer the motion-model question.
PAPER_METHODS: tuple[MethodSpec, ...] = (RAW, PF, KALMAN, PF_CI)
#: ``crlb-v3`` methods: the seed's particle filter.
CRLB_METHODS: tuple[MethodSpec, ...] = (PF,)
SIR_CL = MethodSpec(policy="nav", estimator="sir-pf", estimator_kwargs={"motion": "closed-loop"})
KALMAN_RW = MethodSpec(policy="nav", estimator="kalman", estimator_kwargs={"motion": "random-walk"})
EKF = MethodSpec(policy="nav", estimator="kalman", estimator_kwargs={"motion": "closed-loop"})
#: The command-withheld comparison (suite withheld-v2; run by benchmarks/regenerate.py, read
#: by :func:`summarize` when its records are in the folder).
WITHHELD_METHODS: tuple[MethodSpec, ...] = (PF, SIR_CL, KALMAN_RW, EKF)
#: A relative reduction at least this large (of the baseline's mean) counts as "marked".
MARKED: float = 0.20
#: The seed's claimed range of the posterior kurtosis (read here as *excess* kurtosis).
KURTOSIS_RANGE: tuple[float, float] = (1.5, 2.0)

HELD, NOT_HELD, INCONCLUSIVE = "held", "not held", "inconclusive"
_PAPER, _CRLB, _WITHHELD = "paper-v3", "crlb-v3", "withheld-v2"
_TABLE_METRICS = ("dry_ratio", "kh_ratio", "collisions", "rmse_robot", "crlb_gap", "success")

Rec = dict[str, Any]


# ---------------------------------------------------------------------------------------
# running


def crlb_unavailable() -> str | None:
    """Why ``crlb-v3`` cannot run here (``leaderboard.eq9`` missing or incomplete), or None."""
    if importlib.util.find_spec("leaderboard.eq9") is None:
        return "leaderboard.eq9 (the eq. 9 truth process) is not installed in this checkout"
    try:
        mod = importlib.import_module("leaderboard.eq9")
    except Exception as exc:  # a half-written module must not stop the paper-v3 part
        return f"leaderboard.eq9 fails to import: {type(exc).__name__}: {exc}"
    if not callable(getattr(mod, "evaluate_eq9", None)):
        return "leaderboard.eq9 has no evaluate_eq9(method, episode)"
    return None


def _episode_seconds(path: Path) -> dict[str, float]:
    """Sum of the episodes' worker wall time per method label in one records file."""
    out: dict[str, float] = defaultdict(float)
    if path.exists():
        for r in latest_records(read_records(path).records):
            out[r["method"]["label"]] += float(r.get("wall_time") or 0.0)
    return dict(sorted(out.items()))


def _suite_plan(timing: dict[str, Any]) -> list[tuple[str, tuple[MethodSpec, ...]]]:
    """The suites :func:`reproduce` runs, with their methods: paper-v3, and crlb-v3 unless
    :func:`crlb_unavailable` says why not (then a message, and the reason in ``timing``)."""
    plan: list[tuple[str, tuple[MethodSpec, ...]]] = [(_PAPER, PAPER_METHODS)]
    reason = crlb_unavailable()
    if reason is None:
        plan.append((_CRLB, CRLB_METHODS))
    else:
        print(f"reproduce: skipping {_CRLB} (Figs 4-6): {reason}", file=sys.stderr)
        timing["suites"][_CRLB] = {"skipped": reason}
    return plan


def _suite_timing(s: RunSummary) -> dict[str, Any]:
    """The timing entry of one suite's run: wall time, episode counts by status and the
    episodes' worker seconds per method (from its records file)."""
    return {
        "wall_s": round(s.wall_time, 3),
        "episodes": s.total,
        "run": s.total - s.skipped,
        "resumed": s.skipped,
        "ok": s.ok,
        "error": s.error,
        "timeout": s.timeout,
        "episode_seconds_by_method": {k: round(v, 3) for k, v in _episode_seconds(s.path).items()},
    }


def reproduce(
    out_dir: str | Path,
    *,
    quick: bool = False,
    workers: int = 2,
    progress: bool = True,
) -> Path:
    """Run the paper's experiments, then write the figures and ``summary.md``.

    Parameters
    ----------
    out_dir : path-like
        Records go to ``OUT_DIR/paper-v3-dev.jsonl`` and ``OUT_DIR/crlb-v3-dev.jsonl``
        (``-quick`` in the names with ``quick``), the figures to ``OUT_DIR/figures/``, the
        summary to ``OUT_DIR/summary.md`` and the timing split to ``OUT_DIR/timing.json``.
        Records already there are reused (resume).
    quick : bool
        The suites' ``[quick]`` reductions (2 arrangements per cell; 10 Monte-Carlo runs).
    workers : int
        Worker processes of the runner.
    progress : bool
        Progress bars (stderr) and the timing split (stdout).

    Returns
    -------
    Path
        ``OUT_DIR/summary.md``.

    Notes
    -----
    ``crlb-v3`` is skipped, with a message, when :func:`crlb_unavailable` says why; the
    summary then marks the claims that need it as inconclusive (not measured).
    """
    from leaderboard.runner import run_suite

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say: Callable[[str], None] = print if progress else (lambda s: None)
    timing: dict[str, Any] = {"quick": bool(quick), "workers": int(workers), "suites": {}}
    t_all = time.perf_counter()
    for suite, methods in _suite_plan(timing):
        s = run_suite(
            suite, methods, EPISODE_FN, out_dir=out, quick=quick, workers=workers, progress=progress
        )
        timing["suites"][suite] = _suite_timing(s)
        if s.error or s.timeout:
            print(
                f"reproduce: {suite}: {s.error} error and {s.timeout} timeout records "
                f"in {s.path}; they are left out of the summary (a rerun keeps them; "
                "`parts-bench run --retry-errors` retries them)",
                file=sys.stderr,
            )
    t0 = time.perf_counter()
    path = summarize(out, out, quick=quick)
    timing["summary_s"] = round(time.perf_counter() - t0, 3)
    timing["total_s"] = round(time.perf_counter() - t_all, 3)
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n", encoding="utf-8")
    say(_format_timing(timing))
    say(f"wrote {path} and {out / 'figures'}/")
    return path


def _format_timing(timing: Mapping[str, Any]) -> str:
    lines = [f"timing (wall, {timing['workers']} workers, quick={timing['quick']}):"]
    for suite, t in timing["suites"].items():
        if "skipped" in t:
            lines.append(f"  {suite:<9} skipped ({t['skipped']})")
            continue
        lines.append(
            f"  {suite:<9} {t['wall_s']:8.1f} s  ({t['run']} episodes run, {t['resumed']} "
            f"resumed; {t['error']} error, {t['timeout']} timeout)"
        )
        for label, sec in t["episode_seconds_by_method"].items():
            lines.append(f"      {label:<30} {sec:8.1f} episode-seconds (all workers)")
    lines.append(f"  {'summary':<9} {timing['summary_s']:8.1f} s  (tables, claims, figures)")
    lines.append(f"  {'total':<9} {timing['total_s']:8.1f} s")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# record selection and sample extraction


def _select(records: Sequence[Rec], base: str, quick: bool | None) -> tuple[str | None, list[Rec]]:
    """The records of suite ``base`` (a quick run's records are a subset of the full run's,
    under the same name: ``quick`` only labels them), dev split preferred, sorted by
    (method label, episode index)."""
    names = {r["suite"] for r in records}
    if base not in names:
        return None, []
    name = base
    recs = [r for r in records if r["suite"] == name]
    splits = sorted({r["split"] for r in recs})
    split = "dev" if "dev" in splits else splits[0]
    recs = [r for r in recs if r["split"] == split]
    recs.sort(key=lambda r: (r["method"]["label"], int(r["episode"]["index"])))
    return f"{name} ({split})", recs


def _num(v: Any) -> float:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(float(v)):
        return float(v)
    return math.nan


def _ok(recs: Iterable[Rec], *, reference: bool | None = False) -> list[Rec]:
    out = [r for r in recs if r["status"] == "ok"]
    if reference is not None:
        out = [r for r in out if bool(r["episode"].get("reference")) == reference]
    return out


def _by_label(recs: Iterable[Rec]) -> dict[str, dict[int, Rec]]:
    out: dict[str, dict[int, Rec]] = defaultdict(dict)
    for r in recs:
        out[r["method"]["label"]][int(r["episode"]["index"])] = r
    return dict(out)


def _order_labels(labels: Iterable[str]) -> list[str]:
    present = set(labels)
    canon = [m.label for m in PAPER_METHODS]
    return [c for c in canon if c in present] + sorted(present - set(canon))


def _levels(recs: Iterable[Rec], axis: str, order: Sequence[str]) -> list[Any]:
    return _ordered({r["episode"]["cell"].get(axis) for r in recs}, order)


def _ordered(present: Iterable[Any], order: Sequence[Any]) -> list[Any]:
    """The values of ``present`` in ``order`` first, then the others sorted by ``repr``."""
    have = set(present)
    known = [v for v in order if v in have]
    return known + sorted((v for v in have if v not in set(order)), key=repr)


def _kurtosis_values(m: Mapping[str, Any]) -> list[float]:
    v = m.get("kurtosis_excess")
    if isinstance(v, list):
        a = step_array(v)
        return [float(x) for x in a[np.isfinite(a)]]
    x = _num(v)
    return [] if math.isnan(x) else [x]


def _pct(c: stats.CI) -> str:
    """A relative difference ``est [low, high]`` in percent."""
    return f"{100 * c.estimate:+.1f} % [{100 * c.low:+.1f}, {100 * c.high:+.1f}]"


@dataclass(frozen=True)
class Paired:
    """A paired comparison ``x − y`` of one metric on shared episodes."""

    metric: str
    diff: stats.CI
    base_mean: float  # mean of y over the pairs
    pi: stats.CI  # probability that x is better than y
    ratio: stats.CI | None = None  # mean(x)/mean(y) − 1, paired ratio bootstrap

    @property
    def rel(self) -> tuple[float, float, float]:
        """``(estimate, low, high)`` of the relative difference ``mean(x)/mean(y) − 1``: a
        paired ratio bootstrap (both means on the same resample of pairs, so the interval
        cannot fall below −100 % for a positive metric); nan when ``mean(y)`` is 0."""
        r = self.ratio
        if r is None or not (math.isfinite(self.base_mean) and self.base_mean != 0):
            return (math.nan, math.nan, math.nan)
        return (r.estimate, r.low, r.high)

    @property
    def better(self) -> bool:
        """x significantly better (direction of the metric)."""
        low = stats.lower_is_better(self.metric)
        return bool(self.diff.n and (self.diff.high < 0 if low else self.diff.low > 0))

    @property
    def worse(self) -> bool:
        """x significantly worse."""
        low = stats.lower_is_better(self.metric)
        return bool(self.diff.n and (self.diff.low > 0 if low else self.diff.high < 0))

    def fmt(self) -> str:
        rel = f"; relative {_pct(self.ratio)}" if self.ratio and math.isfinite(self.rel[0]) else ""
        return (
            f"`{self.metric}` Δ = {self.diff.fmt()} (n = {self.diff.n} pairs{rel}; "
            f"P(better) = {self.pi.fmt(2)})"
        )


def _paired(
    by_label: Mapping[str, Mapping[int, Rec]],
    x: str,
    y: str,
    metric: str,
    keep: Callable[[Rec], bool] = lambda r: True,
) -> Paired | None:
    if x not in by_label or y not in by_label:
        return None
    xs, ys = by_label[x], by_label[y]
    idx = sorted(i for i in set(xs) & set(ys) if keep(xs[i]))
    a = np.array([_num(xs[i]["metrics"].get(metric)) for i in idx], dtype=float)
    b = np.array([_num(ys[i]["metrics"].get(metric)) for i in idx], dtype=float)
    fin = np.isfinite(a) & np.isfinite(b)
    if not fin.any():
        return None
    diff = stats.paired_difference(a, b)
    pi = stats.probability_of_improvement(a, b, lower_is_better=stats.lower_is_better(metric))
    base = float(np.mean(b[fin]))
    ratio = stats.paired_ratio(a, b) if base != 0 else None
    return Paired(metric, diff, base, pi, ratio)


def _cell_is(**want: Any) -> Callable[[Rec], bool]:
    return lambda r: all(r["episode"]["cell"].get(k) == v for k, v in want.items())


# ---------------------------------------------------------------------------------------
# verdicts


@dataclass
class Verdict:
    """A claim's status with its evidence (markdown lines)."""

    claim: str
    status: str
    reason: str
    evidence: list[str] = field(default_factory=list)
    #: a note on the episodes the verdict rests on (e.g. mostly truncated ones), or None
    caveat: str | None = None

    def markdown(self) -> str:
        out = [f"- **{self.status}**: {self.reason}"]
        out += [f"  - {e}" for e in self.evidence]
        if self.caveat:
            out.append(f"  - **caveat**: {self.caveat}")
        return "\n".join(out)


def _combine(statuses: Sequence[str]) -> str:
    """All held → held; any not held → not held; otherwise (or none) inconclusive."""
    if statuses and all(s == HELD for s in statuses):
        return HELD
    if any(s == NOT_HELD for s in statuses):
        return NOT_HELD
    return INCONCLUSIVE


def _ratio_metrics(by_label: Mapping[str, Mapping[int, Rec]]) -> tuple[str, str]:
    has = any("dry_ratio" in r["metrics"] for recs in by_label.values() for r in recs.values())
    return ("dry_ratio", "kh_ratio") if has else ("dry", "kh")


def _pf_raw_pairs(
    by_label: Mapping[str, Mapping[int, Rec]], noises: Sequence[str], metrics: Sequence[str]
) -> dict[str, dict[str, Paired]]:
    """Paired ``PF − RAW`` comparisons per noise level and metric (those with pairs).

    Returns
    -------
    dict
        Noise level -> metric -> :class:`Paired`; levels without any pair are absent.
    """
    comps: dict[str, dict[str, Paired]] = {}
    for noise in noises:
        for metric in metrics:
            p = _paired(by_label, PF.label, RAW.label, metric, _cell_is(noise=noise))
            if p is not None:
                comps.setdefault(noise, {})[metric] = p
    return comps


def _mean_reduction(comps: Mapping[str, Mapping[str, Paired]], noise: str) -> float:
    """The mean relative reduction over the metrics at ``noise`` (positive: the PF better);
    nan without a finite one."""
    vals = [-p.rel[0] for p in comps.get(noise, {}).values() if math.isfinite(p.rel[0])]
    return float(np.mean(vals)) if vals else math.nan


def _verdict_a(
    comps: Mapping[str, Mapping[str, Paired]], metrics: Sequence[str], head: str
) -> Verdict:
    """Claim (a): at low noise the PF helps a little (better, by less than :data:`MARKED`
    and less than at medium and high noise)."""
    ev_a = [f"{head} at low noise, over all difficulties:"]
    low = comps.get("low", {})
    ev_a += [f"{p.fmt()}" for p in low.values()]
    if not low:
        return Verdict("a", INCONCLUSIVE, "no paired low-noise records of both methods", ev_a)
    better = [p.better for p in low.values()]
    worse = [p.worse for p in low.values()]
    r_low, r_mid, r_high = (_mean_reduction(comps, n) for n in ("low", "medium", "high"))
    ev_a.append(
        "mean relative reduction (over "
        + ", ".join(f"`{m}`" for m in metrics)
        + f"): low {100 * r_low:.1f} %, medium {100 * r_mid:.1f} %, high {100 * r_high:.1f} %"
    )
    little = all(-p.rel[0] < MARKED for p in low.values() if math.isfinite(p.rel[0]))
    smaller = all(math.isfinite(r) and r_low < r for r in (r_mid, r_high))
    if any(better) and not any(worse) and little and smaller:
        return Verdict(
            "a",
            HELD,
            "the PF is significantly better on at least one metric and worse on none, by "
            f"less than {100 * MARKED:.0f} % and less than at medium and high noise",
            ev_a,
        )
    if any(worse) and not any(better):
        return Verdict("a", NOT_HELD, "the PF is significantly worse at low noise", ev_a)
    if all(better) and all(-p.rel[0] >= MARKED for p in low.values()):
        return Verdict(
            "a",
            NOT_HELD,
            f"the PF helps markedly (≥ {100 * MARKED:.0f} % on every metric), not a little",
            ev_a,
        )
    why = (
        "no significant difference at low noise"
        if not any(better) and not any(worse)
        else "the differences do not fit 'a little better' (see the numbers)"
    )
    return Verdict("a", INCONCLUSIVE, why, ev_a)


def _verdict_b(
    comps: Mapping[str, Mapping[str, Paired]], metrics: Sequence[str], head: str
) -> Verdict:
    """Claim (b): at medium and high noise every metric drops by at least :data:`MARKED`."""
    ev_b = [head + f"; marked = a relative reduction ≥ {100 * MARKED:.0f} %:"]
    parts: list[str] = []
    for noise in ("medium", "high"):
        for metric in metrics:
            p = comps.get(noise, {}).get(metric)
            if p is None:
                parts.append(INCONCLUSIVE)
                ev_b.append(f"{noise} `{metric}`: no paired records → inconclusive")
                continue
            if p.better and -p.rel[0] >= MARKED:
                s = HELD
            elif not math.isfinite(p.rel[1]) or -p.rel[1] < MARKED:
                # even the PF-favourable end of the CI is a reduction under the threshold
                s = NOT_HELD
            else:
                s = INCONCLUSIVE
            parts.append(s)
            ev_b.append(f"{noise}: {p.fmt()} → {s}")
    sb = _combine(parts)
    reason_b = {
        HELD: "dry and kh drop markedly with the PF at both medium and high noise",
        NOT_HELD: "at least one of dry/kh at medium or high noise does not drop markedly "
        "(its whole 95 % CI is short of the threshold, or the PF is worse)",
        INCONCLUSIVE: "the CIs are too wide to decide for at least one metric and level",
    }[sb]
    return Verdict("b", sb, reason_b, ev_b)


def _claim_pf_vs_raw(
    by_label: Mapping[str, Mapping[int, Rec]], noises: Sequence[str]
) -> tuple[Verdict, Verdict]:
    """(a) low noise: the PF helps a little; (b) medium/high: dry and kh drop markedly."""
    metrics = _ratio_metrics(by_label)
    comps = _pf_raw_pairs(by_label, noises, metrics)
    head = f"`{PF.label}` − `{RAW.label}` (negative: the PF lower)"
    return _verdict_a(comps, metrics, head), _verdict_b(comps, metrics, head)


def _decide(
    name: str, statuses: Sequence[str], reasons: Mapping[str, str], evidence: list[str]
) -> Verdict:
    """A verdict from its parts' statuses (:func:`_combine`; none: inconclusive), with the
    reason for the combined status."""
    status = _combine(statuses) if statuses else INCONCLUSIVE
    return Verdict(name, status, reasons[status], evidence)


#: The reasons of verdicts (f)-(h), by status.
_UNCHECKED_REASONS: dict[str, dict[str, str]] = {
    "f": {
        HELD: "no significant change of dry or kh with difficulty at low noise (the CIs "
        "bound how large a change could be)",
        NOT_HELD: "at low noise the PF's dry or kh changes significantly with difficulty",
        INCONCLUSIVE: "no low-noise records at two difficulties",
    },
    "g": {
        HELD: "the PF's relative improvement over raw at medium and high noise is at least "
        "its improvement at low noise",
        NOT_HELD: "the improvement is significantly smaller at a higher noise level",
        INCONCLUSIVE: "the intervals overlap too much to order the improvements",
    },
    "h": {
        HELD: "the PF has significantly fewer collisions than raw at every noise level",
        NOT_HELD: "the PF has significantly more collisions than raw at some noise level",
        INCONCLUSIVE: "no significant difference in collisions at some noise level",
    },
}


def _claims_unchecked(
    by_label: Mapping[str, Mapping[int, Rec]], noises: Sequence[str]
) -> tuple[Verdict, Verdict, Verdict]:
    """The seed's three claims that round one did not check, on paper-v3:

    (f) at low noise the PF's performance does not change with difficulty (``dry``/``kh`` or
    their ratios, hard and medium against easy; unpaired: the arrangements differ);
    (g) the PF's improvement over raw does not fall as noise rises (the paired relative
    reduction at medium and high against low);
    (h) the filter lowers the collision count (paired, PF − raw, per noise level).
    """
    metrics = _ratio_metrics(by_label)
    pf = by_label.get(PF.label, {})
    # (f)
    ev_f: list[str] = [f"`{PF.label}` at low noise, relative to easy (unpaired bootstrap):"]
    st_f: list[str] = []
    for metric in metrics:
        vals: dict[str, list[float]] = {}
        for r in pf.values():
            c = r["episode"]["cell"]
            if c.get("noise") == "low":
                vals.setdefault(str(c.get("difficulty")), []).append(_num(r["metrics"].get(metric)))
        for diff in ("medium", "hard"):
            if "easy" not in vals or diff not in vals:
                continue
            ci = stats.unpaired_ratio(vals[diff], vals["easy"])
            changed = ci.n and (ci.low > 0 or ci.high < 0)
            st_f.append(NOT_HELD if changed else HELD)
            ev_f.append(
                f"{diff} vs easy, `{metric}`: {_pct(ci)} → "
                + ("changes" if changed else "no significant change")
            )
    vf = _decide("f", st_f, _UNCHECKED_REASONS["f"], ev_f)
    # (g)
    ev_g = [f"`{PF.label}` − `{RAW.label}`, paired relative difference per noise level:"]
    st_g: list[str] = []
    for metric in metrics:
        rel = {}
        for noise in noises:
            p = _paired(by_label, PF.label, RAW.label, metric, _cell_is(noise=noise))
            if p is not None and p.ratio is not None:
                rel[noise] = p.ratio
        if "low" not in rel:
            continue
        ev_g.append(f"`{metric}`: " + ", ".join(f"{n} {_pct(c)}" for n, c in rel.items()))
        for noise in ("medium", "high"):
            if noise not in rel:
                continue
            # the improvement is −rel; it falls when the whole CI at this level is above low's
            fell = rel[noise].low > rel["low"].high
            rose_or_same = rel[noise].high <= rel["low"].high
            st_g.append(NOT_HELD if fell else HELD if rose_or_same else INCONCLUSIVE)
    vg = _decide("g", st_g, _UNCHECKED_REASONS["g"], ev_g)
    # (h)
    ev_h = [f"`{PF.label}` − `{RAW.label}`, collisions per episode (paired):"]
    st_h: list[str] = []
    for noise in noises:
        p = _paired(by_label, PF.label, RAW.label, "collisions", _cell_is(noise=noise))
        if p is None:
            continue
        st_h.append(HELD if p.better else NOT_HELD if p.worse else INCONCLUSIVE)
        ev_h.append(f"{noise}: {p.fmt()}")
    vh = _decide("h", st_h, _UNCHECKED_REASONS["h"], ev_h)
    return vf, vg, vh


def _gap_pairs(recs: Sequence[Rec], label: str) -> dict[str, dict[tuple[Any, ...], float]]:
    out: dict[str, dict[tuple[Any, ...], float]] = defaultdict(dict)
    for r in recs:
        if r["method"]["label"] != label:
            continue
        g = _num(r["metrics"].get("crlb_gap"))
        if math.isfinite(g):
            cell = r["episode"]["cell"]
            key = (cell.get("difficulty"), *r["episode"]["seed_key"])
            out[cell.get("noise")][key] = g
    return dict(out)


def _gap_verdict(recs: Sequence[Rec], source: str) -> tuple[str | None, list[str]]:
    gaps = _gap_pairs(recs, PF.label)
    ev: list[str] = []
    for noise in NOISE_LEVELS:
        if noise in gaps:
            ci = stats.bootstrap_ci(np.array(list(gaps[noise].values())))
            ev.append(f"{source}, noise {noise}: mean `crlb_gap` {ci.fmt()} (n = {ci.n})")
    if "low" not in gaps or "high" not in gaps:
        return None, ev
    keys = sorted(set(gaps["low"]) & set(gaps["high"]), key=repr)
    if not keys:
        return None, ev
    hi = np.array([abs(gaps["high"][k] - 1.0) for k in keys])
    lo = np.array([abs(gaps["low"][k] - 1.0) for k in keys])
    d = stats.paired_difference(hi, lo)
    s = HELD if d.high < 0 else NOT_HELD if d.low > 0 else INCONCLUSIVE
    ev.append(
        f"{source}: |gap − 1| at high − at low, paired on the arrangement and noise seeds: "
        f"{d.fmt()} (n = {d.n}) → {s}"
    )
    return s, ev


def _seed_gap(m: Mapping[str, Any]) -> float:
    """RMSE over the bound of the seed's eq. 10 on the steps where that bound is valid."""
    sq = step_array(m.get("sq_err"))
    b = step_array(m.get("bound_seed_sq"))
    ok = step_array(m.get("seed_valid")) > 0.5
    n = min(sq.size, b.size, ok.size)
    sel = ok[:n] & (b[:n] > 0)
    if not sel.any():
        return math.nan
    return float(np.sqrt(np.mean(sq[:n][sel])) / np.sqrt(np.mean(b[:n][sel])))


def _seed_failures(crlb: Sequence[Rec]) -> list[str]:
    """eq. 10's steps by outcome, pooled over the runs of each noise level."""
    keys = ("seed_singular_steps", "seed_overflow_steps", "seed_decayed_steps", "seed_valid_steps")
    out = []
    for noise in NOISE_LEVELS:
        ms = [
            r["metrics"]
            for r in crlb
            if r["method"]["label"] == PF.label
            and r["episode"]["cell"].get("noise") == noise
            and all(k in r["metrics"] for k in keys)
        ]
        if not ms:
            continue
        sing, over, dec, val = (sum(int(m[k]) for m in ms) for k in keys)
        total = sing + over + val
        if not total:
            continue
        out.append(
            f"eq. 10 at {noise} noise ({len(ms)} runs, {total} steps): {100 * sing / total:.1f} % "
            f"invalid because F̃ is singular or ill-conditioned, {100 * over / total:.1f} % "
            f"because the information overflowed after the bound decayed, "
            f"{100 * val / total:.1f} % valid, of which {100 * dec / max(val, 1):.0f} % have "
            f"decayed below {DECAYED_BOUND:.0e}".replace("e-0", "e-")
        )
    return out


def _seed_gap_evidence(crlb: Sequence[Rec]) -> tuple[str | None, list[str]]:
    """(c) against the seed's own bound (what the seed plotted): RMSE / eq. 10 per run."""
    by_noise: dict[str, dict[tuple[Any, ...], float]] = {}
    for r in crlb:
        if r["method"]["label"] == PF.label:
            g = _seed_gap(r["metrics"])
            if math.isfinite(g):
                key = tuple(r["episode"]["seed_key"])
                by_noise.setdefault(str(r["episode"]["cell"].get("noise")), {})[key] = g
    if "low" not in by_noise or "high" not in by_noise:
        return None, []
    cis = {n: stats.bootstrap_ci(list(v.values())) for n, v in by_noise.items()}
    # paired on the seeds: the noise levels share them (seed_axes = [])
    keys = sorted(set(by_noise["low"]) & set(by_noise["high"]))
    lo = np.abs(np.array([by_noise["low"][k] for k in keys]) - 1.0)
    hi = np.abs(np.array([by_noise["high"][k] for k in keys]) - 1.0)
    d = stats.paired_difference(hi, lo)
    s = HELD if d.high < 0 else NOT_HELD if d.low > 0 else INCONCLUSIVE
    ev = _seed_failures(crlb)
    ev += [
        "against the seed's own eq. 10 bound (valid steps only; it drops the process noise, "
        "so it is not a bound, docs/MODEL.md §6.3): RMSE / bound "
        + ", ".join(f"{k} {c.fmt()}" for k, c in cis.items())
        + f"; |ratio − 1| at high − at low {d.fmt()} → {s} against that bound"
    ]
    return s, ev


def _claim_gap(paper: Sequence[Rec], crlb: Sequence[Rec]) -> Verdict:
    """(c) the PF comes closer to the bound at high noise than at low: decided against the
    full bound; the seed's own eq. 10 bound is shown beside it (the claim holds there, because
    that bound is invalid and shrinks relative to the error as the noise falls)."""
    s_c, ev_c = _gap_verdict(crlb, f"{_CRLB} (eq. 9 truth, Figs 4–6)")
    s_p, ev_p = _gap_verdict(paper, "paper-v3 (env truth, F̃ = I)")
    s_s, ev_s = _seed_gap_evidence(crlb)
    ev = ev_c + ev_s + ev_p
    if s_c is not None:
        status = s_c
        src = f"{_CRLB}, the paper's setting (paper-v3 shown as a second check)"
    elif s_p is not None:
        status = s_p
        src = f"paper-v3 only (no {_CRLB} gaps in the records)"
    else:
        return Verdict("c", INCONCLUSIVE, "no crlb_gap at both low and high noise", ev)
    word = {
        HELD: "closer to 1 at high noise than at low",
        NOT_HELD: "farther from 1 at high noise than at low",
        INCONCLUSIVE: "not distinguishably closer or farther at high noise",
    }[status]
    seed_txt = (
        f"; against the seed's own (invalid) eq. 10 bound the claim is {s_s}"
        if s_s is not None
        else ""
    )
    return Verdict("c", status, f"the PF's crlb_gap is {word}; from {src}{seed_txt}", ev)


#: Steps of the start-up transient (the bound falling from the prior) left out by the second
#: reading of claim (d).
TRANSIENT_STEPS = 30


def _roughness(
    m: Mapping[str, Any], key: str = "bound_full_sq", skip: int = 0
) -> dict[str, tuple[float, float]]:
    """Per phase: (mean |ΔB_k|, mean |ΔB_k| / B_{k−1}) over consecutive steps in that phase,
    ``B = sqrt(key)``; for the seed bound only where both steps are valid; the first ``skip``
    steps left out."""
    b = np.sqrt(np.maximum(step_array(m.get(key)), 0.0))
    phase = [str(p) for p in (m.get("phase") or [])]
    n = min(b.size, len(phase))
    if skip:
        b = b[skip:n]
        phase = phase[skip:n]
        m = {**m, "seed_valid": list(step_array(m.get("seed_valid"))[skip:n])}
        n = max(n - skip, 0)
    if key == "bound_seed_sq":
        valid = step_array(m.get("seed_valid")) > 0.5
        n = min(n, valid.size)
        b = np.where(valid[:n], b[:n], np.nan)
    out: dict[str, tuple[float, float]] = {}
    if n < 2:
        return out
    ph = np.array(phase[:n])
    d = np.abs(np.diff(b[:n]))
    prev = b[: n - 1]
    for name in ("engage", "move"):
        sel = (ph[1:] == name) & (ph[:-1] == name) & np.isfinite(d)
        if sel.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = d[sel] / prev[sel]
            rel = rel[np.isfinite(rel)]
            out[name] = (float(d[sel].mean()), float(rel.mean()) if rel.size else math.nan)
    return out


def _move_minus_engage(rows: Sequence[Mapping[str, tuple[float, float]]]) -> stats.CI | None:
    """Paired move − engage roughness over the runs that have both phases (None: no run)."""
    both = [x for x in rows if "move" in x and "engage" in x]
    if not both:
        return None
    return stats.paired_difference(
        np.array([x["move"][0] for x in both]), np.array([x["engage"][0] for x in both])
    )


def _claim_rough(crlb_by_noise: Mapping[str, Sequence[Rec]]) -> Verdict:
    """(d) the bound is rougher in the move phase than in the engage phase."""
    if not crlb_by_noise:
        return Verdict(
            "d",
            INCONCLUSIVE,
            f"not measured: no {_CRLB} records with per-step bounds and phases",
        )
    parts: list[str] = []
    late_parts: dict[str, str] = {}
    ev = [
        "roughness = mean |CRLB_k − CRLB_{k−1}| over consecutive steps within a phase "
        "(full bound; per run, then paired move − engage over runs):"
    ]
    for noise, recs in crlb_by_noise.items():
        rows = [_roughness(r["metrics"]) for r in recs]
        both = [x for x in rows if "move" in x and "engage" in x]
        if not both:
            parts.append(INCONCLUSIVE)
            ev.append(f"noise {noise}: no run with both phases → inconclusive")
            continue
        mv = np.array([x["move"][0] for x in both])
        en = np.array([x["engage"][0] for x in both])
        d = stats.paired_difference(mv, en)
        rel_d = stats.paired_difference(
            np.array([x["move"][1] for x in both]), np.array([x["engage"][1] for x in both])
        )
        s = HELD if d.low > 0 else NOT_HELD if d.high < 0 else INCONCLUSIVE
        parts.append(s)
        sd = _move_minus_engage([_roughness(r["metrics"], "bound_seed_sq") for r in recs])
        seed_txt = (
            "" if sd is None else f"; seed eq. 10 bound (valid steps): move − engage {sd.fmt()}"
        )
        ld = _move_minus_engage([_roughness(r["metrics"], skip=TRANSIENT_STEPS) for r in recs])
        late_txt = ""
        if ld is not None:
            ls = HELD if ld.low > 0 else NOT_HELD if ld.high < 0 else INCONCLUSIVE
            late_parts[noise] = ls
            late_txt = (
                f"; without the first {TRANSIENT_STEPS} steps (the start-up transient, which "
                f"sits in engage): move − engage {ld.fmt()} → {ls}"
            )
        ev.append(
            f"noise {noise}: move {stats.bootstrap_ci(mv).fmt()}, engage "
            f"{stats.bootstrap_ci(en).fmt()}, move − engage {d.fmt()} (n = {d.n} runs) → {s}; "
            f"relative (|ΔB|/B) move − engage {rel_d.fmt()}{seed_txt}{late_txt}"
        )
    status = _combine(parts)
    reason = {
        HELD: "the full bound changes more from step to step in move than in engage at every "
        "noise level",
        NOT_HELD: "at some noise level the full bound is not rougher in move (its move − engage "
        "CI lies below 0)",
        INCONCLUSIVE: "move − engage roughness CIs contain 0 for some noise level",
    }[status]
    if late_parts:
        held_at = [n for n, s in late_parts.items() if s == HELD]
        reason += f"; without the first {TRANSIENT_STEPS} steps it holds at " + (
            ", ".join(held_at) if held_at else "no noise level"
        )
    else:
        reason += f"; without the first {TRANSIENT_STEPS} steps no run has both phases left"
    return Verdict("d", status, reason, ev)


def _claim_kurtosis(kurt: Mapping[str, Sequence[float]], where: str) -> Verdict:
    """(e) posterior kurtosis 1.5–2 per step, read as excess kurtosis."""
    lo_r, hi_r = KURTOSIS_RANGE
    if not kurt:
        return Verdict("e", INCONCLUSIVE, "no kurtosis_excess in the PF's records")
    parts = []
    ev = [
        f"`kurtosis_excess` is the EXCESS kurtosis (Pearson − 3; 0 for a Gaussian) of the "
        f"weighted particle positions, from {where}:"
    ]
    for noise, vals in kurt.items():
        a = np.asarray(vals, dtype=float)
        ci = stats.bootstrap_ci(a)
        inside = int(np.sum((a >= lo_r) & (a <= hi_r)))
        s = (
            HELD
            if lo_r <= ci.low and ci.high <= hi_r
            else NOT_HELD
            if ci.high < lo_r or ci.low > hi_r
            else INCONCLUSIVE
        )
        parts.append(s)
        ev.append(
            f"noise {noise}: mean {ci.fmt()} (n = {ci.n}); {inside} of {a.size} values in "
            f"[{lo_r:g}, {hi_r:g}] → {s}"
        )
    status = _combine(parts)
    reason = {
        HELD: f"the mean excess kurtosis lies within [{lo_r:g}, {hi_r:g}] at every noise level",
        NOT_HELD: f"the mean excess kurtosis is outside [{lo_r:g}, {hi_r:g}] (its CI does not "
        "reach the range) at some noise level",
        INCONCLUSIVE: "the CIs straddle the range's edges",
    }[status]
    return Verdict("e", status, reason, ev)


def _rel_txt(p: Paired) -> str:
    if p.ratio is None or not math.isfinite(p.rel[0]):
        return p.diff.fmt()
    return _pct(p.ratio)


@dataclass
class _QuestionTally:
    """What :func:`_question` gathers from the comparisons before it answers."""

    lines: list[str] = field(default_factory=list)  # per-level comparison lines
    #: other method's label -> noise level -> robot-RMSE outcome (win / loss / tie)
    outcomes: dict[str, dict[str, str]] = field(default_factory=dict)
    #: other method's label -> significant dry/kh differences, as text
    task_notes: dict[str, list[str]] = field(default_factory=dict)
    #: other method's label -> True when a task metric is significantly worse somewhere
    task_worse: dict[str, bool] = field(default_factory=dict)


def _question_compare(
    by_label: Mapping[str, Mapping[int, Rec]],
    noises: Sequence[str],
    other: MethodSpec,
    tally: _QuestionTally,
) -> None:
    """Compare the closed-loop PF with ``other`` per noise level (and over all levels) on
    rmse_robot, dry and kh; record the lines and outcomes in ``tally``."""
    metrics = ("rmse_robot", "dry", "kh")
    tally.lines.append(f"`{PF.label}` − `{other.label}` (negative: closed-loop lower = better):")
    for noise in [*noises, None]:
        keep = _cell_is(noise=noise) if noise else (lambda r: True)
        ps = [_paired(by_label, PF.label, other.label, m, keep) for m in metrics]
        got = [p for p in ps if p is not None]
        name = noise or "all noise levels"
        if not got:
            tally.lines.append(f"  - {name}: no paired records")
            continue
        rm = next((p for p in got if p.metric == "rmse_robot"), None)
        o = "tie" if rm is None else "win" if rm.better else "loss" if rm.worse else "tie"
        if noise:
            tally.outcomes.setdefault(other.label, {})[noise] = o
            for p in got:
                if p.metric != "rmse_robot" and (p.better or p.worse):
                    word = "lower" if p.diff.estimate < 0 else "higher"
                    tally.task_notes.setdefault(other.label, []).append(
                        f"`{p.metric}` {word} at {noise} ({_rel_txt(p)})"
                    )
                if p.metric != "rmse_robot" and p.worse:
                    tally.task_worse[other.label] = True
        tally.lines.append(f"  - {name} (robot RMSE: {o}): " + "; ".join(p.fmt() for p in got))


def _rmse_desc(
    by_label: Mapping[str, Mapping[int, Rec]], outcomes: Mapping[str, str], label: str
) -> str:
    """``"NOISE REL (OUTCOME), ..."``: closed-loop PF vs ``label`` robot RMSE per level."""
    parts = []
    for noise, o in outcomes.items():
        p = _paired(by_label, PF.label, label, "rmse_robot", _cell_is(noise=noise))
        parts.append(f"{noise} {_rel_txt(p) if p is not None else '–'} ({o})")
    return ", ".join(parts)


def _task_notes_txt(notes: Sequence[str]) -> str:
    """The significant dry/kh differences as one clause (or that there are none)."""
    return (
        "task metrics, closed-loop significantly " + "; ".join(notes)
        if notes
        else "no significant difference in dry or kh at any noise level"
    )


def _question_head(kf: Mapping[str, str], kf_task_worse: bool) -> str:
    """The answer's first sentence from the outcomes against the Kalman filter."""
    vals = list(kf.values())
    if all(v == "win" for v in vals) and not kf_task_worse:
        return (
            "**Yes**: the closed-loop PF's robot RMSE is significantly lower than the Kalman "
            "filter's with the control input at every noise level"
        )
    if "loss" in vals and "win" not in vals:
        return (
            "**No**: with the command known, the Kalman filter with the control input "
            "estimates the robot at least as well at every noise level and significantly "
            "better at " + ", ".join(n for n, v in kf.items() if v == "loss")
        )
    if all(v == "tie" for v in vals):
        return (
            "**Inconclusive**: no significant difference in robot RMSE at any noise level; "
            "the closed-loop model shows no detectable advantage"
        )
    return "**Mixed**: the robot-RMSE comparison depends on the noise level"


def _question(
    by_label: Mapping[str, Mapping[int, Rec]], noises: Sequence[str]
) -> tuple[str, list[str]]:
    """Closed-loop PF vs Kalman (and vs the control-input PF) on rmse_robot, dry, kh.

    Per noise level the estimate decides (``rmse_robot``: win = significantly lower, loss =
    significantly higher, tie = CI contains 0); significant differences in ``dry`` and
    ``kh`` are reported with it. "Yes" needs a win at every level and no task metric
    significantly worse; "No" a loss at some level and a win at none.
    """
    tally = _QuestionTally()
    for other in (KALMAN, PF_CI):
        _question_compare(by_label, noises, other, tally)
    kf = tally.outcomes.get(KALMAN.label, {})
    if not kf:
        return (
            "**Inconclusive**: no paired records of the closed-loop PF and the Kalman filter.",
            tally.lines,
        )
    head = _question_head(kf, bool(tally.task_worse.get(KALMAN.label)))
    answer = (
        f"{head}. Closed-loop − Kalman robot RMSE, relative to the Kalman filter's: "
        f"{_rmse_desc(by_label, kf, KALMAN.label)}; "
        f"{_task_notes_txt(tally.task_notes.get(KALMAN.label, []))}."
    )
    ci_out = tally.outcomes.get(PF_CI.label)
    if ci_out:
        answer += (
            f" Against the same PF with the control-input model (isolating the motion "
            f"model): robot RMSE {_rmse_desc(by_label, ci_out, PF_CI.label)}; "
            f"{_task_notes_txt(tally.task_notes.get(PF_CI.label, []))}."
        )
    return answer, tally.lines


# ---------------------------------------------------------------------------------------
# tables


def _ci_of(recs: Iterable[Rec], metric: str) -> stats.CI:
    return stats.bootstrap_ci(np.array([_num(r["metrics"].get(metric)) for r in recs], float))


def _g(v: float, digits: int = 4) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{digits}g}"


def _task_section(
    recs: Sequence[Rec], name: str
) -> tuple[list[str], dict[str, dict[str, dict[str, dict[Any, stats.CI]]]]]:
    """Tables behind Figs 1–3 and the series the figures draw."""
    ok = _ok(recs)
    refs = _ok(recs, reference=True)
    labels = _order_labels(r["method"]["label"] for r in ok)
    noises = _levels(ok, "noise", NOISE_LEVELS)
    diffs = _levels(ok, "difficulty", list(DIFFICULTY_X))
    failed: dict[tuple[str, Any, Any], int] = defaultdict(int)
    for r in recs:
        if r["status"] != "ok":
            c = r["episode"]["cell"]
            failed[(r["method"]["label"], c.get("noise"), c.get("difficulty"))] += 1
    series: dict[str, dict[str, dict[str, dict[Any, stats.CI]]]] = {}
    out = [
        f"Records: `{name}`. Ratios divide by the noise-free reference run of the same "
        f"arrangement (`kh` by max(kh_ref, ε_g/ρ) = max(kh_ref, {DEFAULT_KH_FLOOR:g})); "
        "cells: mean [95 % bootstrap CI] over arrangements; `fail` = error/timeout records "
        "(left out).",
        "",
    ]
    head = ["noise", "difficulty", "method", "n", "fail", *_TABLE_METRICS]
    rows = []
    for noise in noises:
        for d in diffs:
            for label in labels:
                cell = [
                    r
                    for r in ok
                    if r["method"]["label"] == label
                    and r["episode"]["cell"].get("noise") == noise
                    and r["episode"]["cell"].get("difficulty") == d
                ]
                nf = failed.get((label, noise, d), 0)
                if not cell and not nf:
                    continue
                cis = {m: _ci_of(cell, m) for m in _TABLE_METRICS}
                for m in ("dry_ratio", "kh_ratio"):
                    series.setdefault(str(noise), {}).setdefault(label, {}).setdefault(m, {})[d] = (
                        cis[m]
                    )
                xd = DIFFICULTY_X.get(str(d))
                dname = f"{d} ({xd:g})" if xd is not None else str(d)
                rows.append(
                    [str(noise), dname, label, str(len(cell)), str(nf)]
                    + [cis[m].fmt() for m in _TABLE_METRICS]
                )
    out += md_table(head, rows)
    if refs:
        out += ["", "Noise-free reference runs (the denominators):", ""]
        rrows = []
        for d in _levels(refs, "difficulty", list(DIFFICULTY_X)):
            sel = [r for r in refs if r["episode"]["cell"].get("difficulty") == d]
            rrows.append(
                [
                    str(d),
                    sel[0]["method"]["label"],
                    str(len(sel)),
                    _ci_of(sel, "dry").fmt(),
                    _ci_of(sel, "kh").fmt(),
                    _ci_of(sel, "success").fmt(),
                    _ci_of(sel, "steps").fmt(),
                ]
            )
        out += md_table(["difficulty", "method", "n", "dry", "kh", "success", "steps"], rrows)
    else:
        out += ["", "No noise-free reference records: the ratios could not be formed."]
    return out, series


def _ensemble_table(by_noise: Mapping[str, Sequence[Rec]]) -> list[str]:
    """The bound in its expectation form (over the ensemble of runs) beside the
    per-trajectory one, and the share of steps where the Monte-Carlo RMSE falls below each."""
    rows = []
    for noise, rs in by_noise.items():
        ms = [
            r["metrics"] for r in rs if r["metrics"].get("jacobian") and "proc_cov" in r["metrics"]
        ]
        if len(ms) < 2:
            continue
        f_runs = [np.asarray(m["jacobian"], dtype=float).reshape(-1, 3, 3) for m in ms]
        J = crlb.ensemble_crlb(f_runs, ms[0]["proc_cov"], ms[0]["meas_cov"])
        k = len(J)
        expect = crlb.crlb_position(J)
        sq = np.array([m["sq_err"][:k] for m in ms], dtype=float)
        traj = np.sqrt(np.mean(np.array([m["bound_full_sq"][:k] for m in ms], dtype=float), 0))
        rmse = np.sqrt(np.mean(sq, axis=0))
        late = slice(k // 2, k)
        rows.append(
            [
                noise,
                f"{len(ms)} × {k - 1}",
                f"{np.mean(expect[1:] / traj[1:]):.3f}",
                f"{np.mean(rmse[1:] < expect[1:]):.0%}",
                f"{np.mean(rmse[1:] < traj[1:]):.0%}",
                f"{np.mean(rmse[late] < expect[late]):.0%}",
                f"{np.mean(rmse[late] < traj[late]):.0%}",
            ]
        )
    if not rows:
        return []
    head = [
        "noise",
        "runs × steps",
        "expectation / per-trajectory (mean)",
        "RMSE below expectation form",
        "below per-trajectory",
        "late half: below expectation",
        "below per-trajectory",
    ]
    return [
        "",
        "The bound in its original expectation form (Tichavský et al.: the `D` terms are "
        "expectations over the truths, here Monte-Carlo means over the runs at each step, "
        "`leaderboard.crlb:ensemble_crlb`), beside the per-trajectory bound (each run's own "
        "recursion along its truth, RMS over the runs). Steps up to the shortest run; RMSE is "
        "the Monte-Carlo RMSE over the runs at each step. A valid bound has the RMSE above it "
        "(up to Monte-Carlo error): the share of steps below is where the bound fails or the "
        "sample is too small.",
        "",
        *md_table(head, rows),
        "",
    ]


def _invalid_by_phase(rs: Sequence[Rec]) -> tuple[dict[str, list[int]], list[int]]:
    """Where the seed's eq. 10 bound is invalid in the runs ``rs``.

    Returns
    -------
    inval : dict
        Phase (``engage``, ``move``) -> ``[invalid steps, steps]`` over the runs.
    firsts : list of int
        The first invalid step of each run that has one.
    """
    inval = {"engage": [0, 0], "move": [0, 0]}
    firsts = []
    for r in rs:
        m = r["metrics"]
        valid = step_array(m.get("seed_valid")) > 0.5
        ph = [str(p) for p in (m.get("phase") or [])]
        n = min(valid.size, len(ph))
        for k in range(n):
            if ph[k] in inval:
                inval[ph[k]][0] += int(not valid[k])
                inval[ph[k]][1] += 1
        bad = np.flatnonzero(~valid[:n])
        if bad.size:
            firsts.append(int(bad[0]))
    return inval, firsts


def _crlb_row(noise: str, c: CrlbCurves, rs: Sequence[Rec]) -> list[str]:
    """One row of the Figs 4–6 table: runs, per-run CIs, the curves' RMS, eq. 10 validity.

    Returns
    -------
    list of str
        The columns of :func:`_crlb_table`'s head.
    """
    keep = c.count >= c.min_runs

    def rms(a: np.ndarray) -> float:
        v = a[keep]
        v = v[np.isfinite(v)]
        return float(np.sqrt(np.mean(v**2))) if v.size else math.nan

    inval, firsts = _invalid_by_phase(rs)

    def frac(p: str) -> str:
        a, b = inval[p]
        return f"{100 * a / b:.1f} % of {b}" if b else "–"

    return [
        noise,
        str(c.n_runs),
        str(c.n_aligned),
        _ci_of(rs, "rmse_robot").fmt(),
        _ci_of(rs, "crlb_gap").fmt(),
        _g(rms(c.rmse)),
        _g(rms(c.full)),
        _g(rms(c.seed)),
        frac("engage"),
        frac("move"),
        f"{np.median(firsts):g} ({len(firsts)} runs)" if firsts else "never",
    ]


def _crlb_samples(curves: Mapping[str, CrlbCurves]) -> list[str]:
    """Up to 12 sampled steps of each noise level's curves, as markdown tables."""
    out = ["", "Sampled points of the curves (full series in `figures/fig4.csv` … `fig6.csv`):"]
    for noise, c in curves.items():
        alive = np.flatnonzero(c.count >= c.min_runs)
        if not alive.size:
            continue
        pick = np.unique(np.linspace(alive[0], alive[-1], num=min(12, alive.size)).astype(int))
        out += ["", f"noise {noise}, against step:", ""]
        out += md_table(
            ["step", "runs", "in move", "RMSE", "CRLB full", "CRLB seed"],
            [
                [
                    str(int(c.steps[k])),
                    str(int(c.count[k])),
                    f"{100 * c.move_frac[k]:.0f} %",
                    _g(float(c.rmse[k])),
                    _g(float(c.full[k])),
                    _g(float(c.seed[k])),
                ]
                for k in pick
            ],
        )
    return out


def _crlb_table(curves: Mapping[str, CrlbCurves], recs: Mapping[str, Sequence[Rec]]) -> list[str]:
    """The Figs 4–6 table per noise level and the curves' sampled points (markdown lines)."""
    out = [
        "Per noise level (runs of `nav(opt-pf, closed-loop)`): per-run `rmse_robot` and "
        "`crlb_gap` (mean [95 % CI] over runs); the curves' RMS over steps with at least the "
        "plot's minimum number of runs; where the seed's eq. 10 bound is invalid "
        "(`seed_valid` false: F̃ singular or ill-conditioned, or, on nearly every such step, "
        "the information overflowing after the bound has decayed; the shares are under claim "
        "(c)), by phase.",
        "",
    ]
    head = [
        "noise",
        "runs",
        "with switch",
        "rmse_robot",
        "crlb_gap",
        "RMS RMSE_k",
        "RMS CRLB_k full",
        "RMS CRLB_k seed (valid)",
        "seed invalid: engage",
        "seed invalid: move",
        "first invalid step (median)",
    ]
    out += md_table(head, [_crlb_row(noise, c, recs[noise]) for noise, c in curves.items()])
    return out + _crlb_samples(curves)


def _write_curves_csv(path: Path, c: CrlbCurves) -> None:
    cols = ("axis", "x", "runs", "move_frac", "rmse", "crlb_full", "crlb_seed", "seed_runs")
    lines = [",".join(cols)]

    def f(v: float) -> str:
        return repr(float(v)) if math.isfinite(v) else ""

    for k in range(c.steps.size):
        lines.append(
            ",".join(
                [
                    "step",
                    str(int(c.steps[k])),
                    str(int(c.count[k])),
                    f(c.move_frac[k]),
                    f(c.rmse[k]),
                    f(c.full[k]),
                    f(c.seed[k]),
                    str(int(c.seed_count[k])),
                ]
            )
        )
    for k in range(c.aligned_t.size):
        lines.append(
            ",".join(
                [
                    "aligned",
                    str(int(c.aligned_t[k])),
                    str(int(c.aligned_count[k])),
                    f(c.aligned_move_frac[k]),
                    f(c.aligned_rmse[k]),
                    f(c.aligned_full[k]),
                    f(c.aligned_seed[k]),
                    "",
                ]
            )
        )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------------------
# how the episodes ended

#: (method label, noise, difficulty, reference) -> outcome counts (:func:`outcome_counts`)
CellKey = tuple[str, Any, Any, bool]


def _outcome_cells(recs: Iterable[Rec]) -> dict[CellKey, dict[str, int]]:
    """Outcome counts per method and (noise, difficulty) cell; non-ok records as ``failed``."""
    groups: dict[CellKey, list[Rec]] = defaultdict(list)
    for r in recs:
        c = r["episode"]["cell"]
        key = (
            r["method"]["label"],
            c.get("noise"),
            c.get("difficulty"),
            bool(r["episode"].get("reference")),
        )
        groups[key].append(r)
    out: dict[CellKey, dict[str, int]] = {}
    for key, g in groups.items():
        counts = outcome_counts(g)
        counts["failed"] = sum(r["status"] != "ok" for r in g)
        out[key] = counts
    return out


def _cell_name(key: CellKey) -> str:
    label, noise, d, ref = key
    where = f"noise-free reference, {d}" if ref else f"noise {noise}, {d}"
    return f"`{label}` {where}"


def _cell_order(keys: Iterable[CellKey]) -> Callable[[CellKey], tuple[int, int, int, int]]:
    """Sort key of cells: main before reference, then noise, difficulty, method order."""
    keys = list(keys)
    noise_order = _ordered((k[1] for k in keys), NOISE_LEVELS)
    diff_order = _ordered((k[2] for k in keys), list(DIFFICULTY_X))
    label_order = _order_labels(k[0] for k in keys)

    def order(k: CellKey) -> tuple[int, int, int, int]:
        return (int(k[3]), noise_order.index(k[1]), diff_order.index(k[2]), label_order.index(k[0]))

    return order


def _outcome_table(cells: Mapping[CellKey, Mapping[str, int]], name: str) -> list[str]:
    """The outcome-share table of one suite's records (rows: noise, difficulty, method)."""
    if not cells:
        return []
    order = _cell_order(cells)
    unknown = any(c["unknown"] for c in cells.values())
    head = ["noise", "difficulty", "method", "n", *(OUTCOME_NAMES[o] for o in OUTCOMES)]
    head += ["unknown"] if unknown else []
    head.append("fail")
    rows = []
    for k in sorted(cells, key=order):
        c = cells[k]
        n = int(c["n"])
        label = k[0] + (" [noise-free reference]" if k[3] else "")
        row = [str(k[1]), str(k[2]), label, str(n), *share_columns(c, unknown=unknown)]
        row.append(str(c["failed"]))
        rows.append(row)
    return [
        f"How the episodes of `{name}` ended (`leaderboard.outcome`), as shares of the "
        "ok episodes of each method and cell: `success` (every part at its goal), `policy "
        "stop` (the controller reported done: every part looks placed on its estimate), "
        "`give up` (it stopped after giving up on a part), `truncated` (the step limit came "
        "first). Records without an `outcome` field are read from `success` and "
        "`policy_done`; `fail` = error/timeout records (not in the shares). † = truncated "
        "episodes are more than half of the cell.",
        "",
        *md_table(head, rows),
    ]


def _truncation_caveat(
    cells: Mapping[CellKey, Mapping[str, int]],
    labels: Iterable[str],
    noises: Iterable[Any] | None,
    *,
    references: bool,
) -> str | None:
    """A note naming the cells of ``labels`` at ``noises`` (None: all) in which truncated
    episodes are more than half (and, with ``references``, such noise-free reference cells:
    the ratios' denominators); None when there are none."""
    want = set(labels)
    levels = None if noises is None else set(noises)
    hits = [
        k
        for k, c in cells.items()
        if truncation_dominated(c)
        and (
            (not k[3] and k[0] in want and (levels is None or k[1] in levels))
            or (k[3] and references)
        )
    ]
    if not hits:
        return None
    hits.sort(key=_cell_order(cells))
    x = sum(int(cells[k]["truncated"]) for k in hits)
    y = sum(int(cells[k]["n"]) for k in hits)
    where = ", ".join(f"{_cell_name(k)} ({cells[k]['truncated']}/{cells[k]['n']})" for k in hits)
    return (
        f"rests on truncated episodes: {x} of {y} in cells {where} (in each, more than half "
        "of the episodes ran to the step limit without finishing)"
    )


def _truncated_marks(
    cells: Mapping[CellKey, Mapping[str, int]],
) -> dict[str, dict[str, set[Any]]]:
    """noise -> method label -> difficulties whose cell is dominated by truncation."""
    out: dict[str, dict[str, set[Any]]] = {}
    for (label, noise, d, ref), c in cells.items():
        if not ref and truncation_dominated(c):
            out.setdefault(str(noise), {}).setdefault(label, set()).add(d)
    return out


def _time_table(groups: Mapping[str, Sequence[Rec]]) -> list[str]:
    rows = []
    for name, recs in groups.items():
        per: dict[str, list[Rec]] = defaultdict(list)
        for r in recs:
            ref = " [noise-free reference]" if r["episode"].get("reference") else ""
            per[r["method"]["label"] + ref].append(r)
        for label in _order_labels(per):
            rs = per[label]
            wt = np.array([float(r.get("wall_time") or 0.0) for r in rs])
            steps = np.array([_num(r["metrics"].get("steps")) for r in rs])
            ms = float(np.nanmean(steps)) if np.isfinite(steps).any() else math.nan
            rows.append(
                [name, label, str(len(rs)), f"{wt.mean():.3g}", f"{wt.sum():.4g}", _g(ms, 4)]
            )
    return md_table(
        ["records", "method", "episodes", "s / episode", "total episode-s", "mean steps"], rows
    )


# ---------------------------------------------------------------------------------------
# summarize


def _buys(rels: Mapping[str, Mapping[str, stats.CI]]) -> str:
    """One sentence per comparison of the closed-loop PF with the command withheld.

    ``rels[label][noise]`` is the paired CI of ``mean(label)/mean(PF) − 1`` (robot RMSE):
    above 0 the PF is lower (better)."""

    def side(ci: stats.CI) -> str:
        return "PF lower" if ci.low > 0 else "PF higher" if ci.high < 0 else "no difference"

    def desc(label: str) -> str:
        got = rels.get(label, {})
        return ", ".join(f"{nz} {_pct(c)} ({side(c)})" for nz, c in got.items())

    out = []
    rw = rels.get(KALMAN_RW.label, {})
    pf_wins = any(c.low > 0 for c in rw.values())
    if rw:
        groups = {
            "better": [nz for nz, c in rw.items() if c.low > 0],
            "worse": [nz for nz, c in rw.items() if c.high < 0],
            "not distinguishable": [nz for nz, c in rw.items() if c.low <= 0 <= c.high],
        }
        lead = "against a Kalman filter that must treat the motion as a random walk, the "
        whole = [word for word, levels in groups.items() if len(levels) == len(rw)]
        if whole and whole[0] != "not distinguishable":
            head = f"{lead}closed-loop PF is significantly {whole[0]} at every noise level"
        elif whole:
            head = f"{lead}closed-loop PF is not distinguishable from it at any noise level"
        else:
            head = (
                "against the random-walk Kalman filter the result depends on the noise level "
                "(the closed-loop PF is "
                + "; ".join(
                    f"{'significantly ' if w != 'not distinguishable' else ''}{w} at "
                    + ", ".join(levels)
                    for w, levels in groups.items()
                    if levels
                )
                + ")"
            )
        out.append(f"{head} (random-walk KF relative to the PF: {desc(KALMAN_RW.label)})")
    ekf = rels.get(EKF.label, {})
    if ekf:
        if not any(c.low > 0 for c in ekf.values()):
            head = (
                "a Kalman filter on the same closed-loop map (an EKF) does as well or "
                "better at every noise level"
            )
            if pf_wins:
                head += ": the gain is the motion model's, not the particle filter's"
        else:
            head = "the EKF on the same closed-loop map is worse at some noise level"
        out.append(f"{head} (EKF relative to the PF: {desc(EKF.label)})")
    if rels.get(SIR_CL.label):
        out.append(f"the bootstrap PF with the same model: {desc(SIR_CL.label)}")
    return "; ".join(out) + "." if out else "no paired records."


def _plan_lines(recs: Iterable[Rec], noises: Sequence[str]) -> list[str]:
    """Why the closed-loop model can lose without the truth's plan: the share of steps on
    which the plan of the controller run on the filter's estimate (its motion model) is not
    the truth's (``plan_differs`` of the eq. 9 records)."""
    recs = list(recs)
    cells = []
    for noise in noises:
        vals = [_num(r["metrics"].get("plan_differs")) for r in recs if _cell_is(noise=noise)(r)]
        if vals and all(np.isfinite(vals)):
            ci = stats.bootstrap_ci([100.0 * v for v in vals])
            cells.append(f"{noise} {ci.estimate:.0f} % [{ci.low:.0f}, {ci.high:.0f}]")
    if not cells:
        return []
    return [
        "The closed-loop model is the truth's only while the filter's controller, which "
        "plans on the filter's estimate, follows the truth's plan. Steps on which it plans "
        "another subtask (another target part or phase, or the law against a grip-only "
        f"step), mean over `{PF.label}`'s runs: " + "; ".join(cells) + ". On those steps the "
        "closed-loop model predicts a motion the truth does not make.",
        "",
    ]


def _withheld_intro(known: str) -> list[str]:
    """The two parts of the central finding, as the section's opening (markdown lines)."""
    return [
        "## The central finding, in two parts",
        "",
        "1. **With the command known** (paper-v3, the environment's truth `r + τu + η`, in "
        "the closed loop: `u` is the command the controller computed from the estimator's own "
        "estimate, and the estimator is handed it): the control-input Kalman filter is the "
        "exact filter between contacts, by construction, so the seed's closed-loop model "
        f"cannot beat it there. Measured (the question above): {known}",
        f"2. **With the command withheld** ({_WITHHELD}: the seed's eq. 9 truth, whose "
        "command is the control law at the true state, so the estimator is handed none): each "
        "filter must model the motion itself. The closed-loop particle filters evaluate, at "
        "each particle, the plan of a controller run on their own estimate; the Kalman filter "
        'models the motion as a random walk (`motion = "random-walk"`, the actuation noise '
        "plus the spread of an unknown full-speed step) or linearises the closed-loop map (an "
        'EKF, `motion = "closed-loop"`).',
        "",
    ]


def _withheld_records_note(ok: Sequence[Rec], name: str | None, noises: Sequence[str]) -> str:
    """What the withheld-v2 records are (runs per level, arrangements × replicates) and how
    the relative differences are formed."""
    pf_recs = [r for r in ok if r["method"]["label"] == PF.label]
    n_runs = sorted(
        {sum(r["episode"]["cell"].get("noise") == nz for r in pf_recs) for nz in noises}
    )
    n_arr = len({r["episode"]["arrangement"] for r in pf_recs})
    n_rep = len({r["episode"]["replicate"] for r in pf_recs})
    return (
        f"Records `{name}`: {', '.join(str(n) for n in n_runs)} runs per noise level "
        f"({n_arr} arrangements × {n_rep} noise replicates, hard, p = 3), every method on the "
        "same runs. Relative differences are paired ratio-bootstrap CIs of "
        f"`mean(x)/mean(y) − 1` against `{PF.label}` ({stats.DEFAULT_N_BOOT} resamples of the "
        "runs; they cannot fall below −100 %). RMSE per phase is the run's RMS error over its "
        "engage (or move) steps."
    )


def _withheld_rows(
    by_label: Mapping[str, Mapping[int, Rec]], labels: Sequence[str], noises: Sequence[str]
) -> tuple[list[list[str]], list[str], dict[str, dict[str, stats.CI]]]:
    """The withheld-v2 table: each method's robot RMSE per level, against the closed-loop PF.

    Returns
    -------
    rows : list of list of str
        Noise, method, n, robot RMSE, vs closed-loop PF, RMSE engage, RMSE move, crlb_gap,
        NEES / 3 (a method without a paired ratio against the PF is left out).
    verdicts : list of str
        One significance sentence per (noise, method other than the PF).
    rels : dict
        Method label -> noise -> paired CI of ``mean(label)/mean(PF) − 1`` (robot RMSE).
    """
    rows = []
    verdicts = []
    rels: dict[str, dict[str, stats.CI]] = {}
    for noise in noises:
        keep = _cell_is(noise=noise)
        for label in labels:
            rs = [r for r in by_label[label].values() if keep(r)]
            if not rs:
                continue
            rel = "–"
            if label != PF.label:
                p = _paired(by_label, label, PF.label, "rmse_robot", keep)
                if p is None or p.ratio is None:
                    continue
                ci = p.ratio
                rels.setdefault(label, {})[noise] = ci
                rel = _pct(ci)
                sig = (
                    "the closed-loop PF significantly lower"
                    if ci.low > 0
                    else "the closed-loop PF significantly higher"
                    if ci.high < 0
                    else "no significant difference"
                )
                verdicts.append(f"{noise}: `{label}` − `{PF.label}` robot RMSE {rel}: {sig}")
            eng = stats.bootstrap_ci([_num(r["metrics"].get("rmse_engage")) for r in rs])
            mov = stats.bootstrap_ci([_num(r["metrics"].get("rmse_move")) for r in rs])
            rows.append(
                [
                    noise,
                    f"`{label}`",
                    str(len(rs)),
                    _ci_of(rs, "rmse_robot").fmt(),
                    rel,
                    eng.fmt(),
                    mov.fmt(),
                    _ci_of(rs, "crlb_gap").fmt(),
                    _ci_of(rs, "nees_robot").fmt(),
                ]
            )
    return rows, verdicts, rels


def _withheld_bounds(by_label: Mapping[str, Mapping[int, Rec]], noises: Sequence[str]) -> list[str]:
    """Both bounds per phase along the true trajectories of the PF's runs (markdown lines).

    The bounds depend on the true trajectory only: the same for every method of a run.
    """
    brows = []
    for noise in noises:
        rs = [r for r in by_label.get(PF.label, {}).values() if _cell_is(noise=noise)(r)]
        if not rs:
            continue
        cells = [noise]
        for key in ("bound_full_engage", "bound_full_move", "bound_seed_valid"):
            cells.append(stats.bootstrap_ci([_num(r["metrics"].get(key)) for r in rs]).fmt())
        brows.append(cells)
    return [
        "Both bounds along the true trajectories (RMS over the phase's steps; the seed's "
        "eq. 10 over its valid steps only, docs/MODEL.md §6.3):",
        "",
        *md_table(
            ["noise", "full bound, engage", "full bound, move", "eq. 10 (valid steps)"], brows
        ),
        "",
    ]


def _withheld_section(recs: Sequence[Rec], name: str | None, known: str) -> list[str]:
    """The central finding in two parts: the command known (paper-v3: the Kalman filter is
    exact by construction) and withheld (withheld-v2: what the closed-loop model buys)."""
    md = _withheld_intro(known)
    ok = _ok(recs)
    if not ok:
        return [
            *md,
            f"(no {_WITHHELD} records in this folder: `python benchmarks/regenerate.py "
            "--only withheld` runs them)",
            "",
        ]
    by_label = _by_label(ok)
    labels = [m.label for m in WITHHELD_METHODS if m.label in by_label]
    noises = [str(n) for n in _levels(ok, "noise", NOISE_LEVELS)]
    md += [_withheld_records_note(ok, name, noises), ""]
    rows, verdicts, rels = _withheld_rows(by_label, labels, noises)
    md += md_table(
        [
            "noise",
            "method",
            "n",
            "robot RMSE",
            "vs closed-loop PF",
            "RMSE engage",
            "RMSE move",
            "crlb_gap",
            "NEES / 3",
        ],
        rows,
    )
    md += ["", *[f"- {v}" for v in verdicts], ""]
    md += [f"**What the seed's closed-loop model buys** (robot RMSE, paired): {_buys(rels)}", ""]
    md += _plan_lines(by_label.get(PF.label, {}).values(), noises)
    return md + _withheld_bounds(by_label, noises)


def _consistency_section(paper: Sequence[Rec]) -> list[str]:
    """Mean NEES (divided by the dimension) and share of steps inside the per-step 95 % χ²
    interval, per method and noise level, from the paper-v3 records that carry them."""
    recs = [r for r in _ok(paper) if "nees_robot" in r["metrics"]]
    md = ["## Consistency: NEES of the robot pose and of the parts (paper-v3)", ""]
    if not recs:
        return [*md, "(no record carries a NEES)", ""]
    lo3, hi3 = chi2_interval(3)
    lo2, hi2 = chi2_interval(2)
    md += [
        "Per episode the NEES `eᵀP⁻¹e` of the robot pose (3-D) and of each part (2-D), "
        "divided by the dimension (1 for a filter whose covariance matches its errors; above "
        "1 overconfident, below 1 underconfident), averaged over the episode's steps; and "
        "the share of steps (part-steps) whose NEES lies inside the per-step 95 % interval "
        f"of χ²ₙ/n ([{lo3:.3f}, {hi3:.2f}] for the robot, [{lo2:.3f}, {hi2:.2f}] for a "
        "part; 0.95 for a consistent filter). Means over episodes with 95 % CIs. The "
        "`oracle` reference has no NEES (a point mass). Contact steps are included: the "
        "Gaussian pushes of the parts model are approximations there (the records also "
        "carry `*_free`, contact-free steps only).",
        "",
    ]
    rows = []
    for label in _order_labels({r["method"]["label"] for r in recs}):
        for noise in _levels(recs, "noise", NOISE_LEVELS):
            rs = [
                r
                for r in recs
                if r["method"]["label"] == label and r["episode"]["cell"].get("noise") == noise
            ]
            if not rs:
                continue
            rows.append(
                [
                    f"`{label}`",
                    str(noise),
                    str(len(rs)),
                    _ci_of(rs, "nees_robot").fmt(),
                    _ci_of(rs, "nees_robot_inside").fmt(),
                    _ci_of(rs, "nees_parts").fmt(),
                    _ci_of(rs, "nees_parts_inside").fmt(),
                ]
            )
    md += md_table(
        ["method", "noise", "n", "NEES robot / 3", "inside", "NEES parts / 2", "inside"], rows
    )
    return [*md, ""]


@dataclass(frozen=True)
class _Selected:
    """The records :func:`summarize` reads, selected per suite (:func:`_select`)."""

    truncated: list[str]  # "path:line" of skipped incomplete lines
    paper_name: str | None
    paper: list[Rec]  # with dry_ratio/kh_ratio (add_reference_ratios)
    crlb_name: str | None
    crlb: list[Rec]
    withheld_name: str | None
    withheld: list[Rec]


def _load_selected(src: Path, quick: bool | None) -> _Selected:
    """Read the records under ``src``, keep the latest of each, select the three suites.

    Returns
    -------
    _Selected
        paper-v3 (with the reference ratios added), crlb-v3 and withheld-v2 records.
    """
    res = read_records(src)
    allrecs = latest_records(res.records)
    paper_name, paper = _select(allrecs, _PAPER, quick)
    crlb_name, crlb = _select(allrecs, _CRLB, quick)
    withheld_name, withheld = _select(allrecs, _WITHHELD, quick)
    return _Selected(
        truncated=list(res.truncated),
        paper_name=paper_name,
        paper=add_reference_ratios(paper),
        crlb_name=crlb_name,
        crlb=crlb,
        withheld_name=withheld_name,
        withheld=withheld,
    )


def _summary_header(sel: _Selected, quick: bool | None) -> list[str]:
    """The title, the statistics' conventions and the records read (markdown lines)."""
    paper_name, crlb_name = sel.paper_name, sel.crlb_name
    md: list[str] = ["# Reproduction of the seed's experiments", ""]
    md += [
        "Derived from the records only by `leaderboard.reproduce.summarize` (rerun it on the "
        "same records for the same file). Intervals are 95 % percentile-bootstrap CIs "
        f"({stats.DEFAULT_N_BOOT} resamples, seed 0) over episodes; paired differences "
        "resample episodes shared by both methods (the same arrangement and noise draws). A "
        f"difference is significant when its CI excludes 0; 'markedly' means a reduction of "
        f"at least {100 * MARKED:.0f} % of the baseline's mean on the same pairs.",
        "",
        f"- paper-v3 records: {f'`{paper_name}`, {len(sel.paper)}' if paper_name else 'none'}",
        f"- {_CRLB} records: {f'`{crlb_name}`, {len(sel.crlb)}' if crlb_name else 'none'}",
    ]
    if quick:
        md.append(
            "- the quick subset (`--quick`): the first arrangements of each cell of the full "
            "suites, the same episodes, seeds and indices as the full run's"
        )
    if sel.truncated:
        md.append(f"- skipped incomplete lines: {', '.join(sel.truncated)}")
    md.append("")
    return md


def _figs_1_3_section(
    paper: Sequence[Rec],
    name: str,
    cells: Mapping[CellKey, Mapping[str, int]],
    fig_dir: Path,
    figures: bool,
) -> tuple[list[str], list[str]]:
    """Figs 1–3: their tables, the paper-v3 outcome table, and the figures (if ``figures``).

    Returns
    -------
    md : list of str
        The section's markdown lines.
    drawn : list of str
        ``"figN.png (noise LEVEL)"`` of each figure of the section (drawn or, without
        ``figures``, that would be drawn).
    """
    md = ["## Figs 1–3: dry and kh against difficulty (paper-v3)", ""]
    drawn: list[str] = []
    if not paper:
        return [*md, "No paper-v3 records: Figs 1–3 not drawn.", ""], drawn
    table, series = _task_section(paper, name)
    md += table
    md += ["", *_outcome_table(cells, name)]
    marks = _truncated_marks(cells)
    marked: list[str] = []
    for i, noise in enumerate(NOISE_LEVELS, start=1):
        if noise not in series:
            continue
        here = marks.get(noise, {})
        fig_marks = {lbl: here[lbl] for lbl in series[noise] if lbl in here}
        if figures:
            plot_task_figure(fig_dir / f"fig{i}.png", noise, series[noise], truncated=fig_marks)
        drawn.append(f"fig{i}.png (noise {noise})")
        for lbl, ds in fig_marks.items():
            at = ", ".join(str(d) for d in _ordered(ds, list(DIFFICULTY_X)))
            marked.append(f"fig{i} `{lbl}` at {at}")
    md += [
        "",
        "Figs 1–3 mark with † (and an open marker) the points whose cell has more than "
        "half of its episodes truncated: " + ("; ".join(marked) if marked else "none") + ".",
        "",
    ]
    return md, drawn


def _crlb_pf_by_noise(crlb_recs: Sequence[Rec]) -> tuple[list[Rec], dict[str, list[Rec]]]:
    """The closed-loop PF's ok crlb-v3 records, and those with the per-step keys by noise.

    Returns
    -------
    crlb_ok : list of dict
        The ok records of ``PF``.
    by_noise : dict
        Noise level (figure order first, then the others sorted) -> the records of
        ``crlb_ok`` carrying every key of :data:`CRLB_KEYS`.
    """
    crlb_ok = [r for r in _ok(crlb_recs) if r["method"]["label"] == PF.label]
    by_noise: dict[str, list[Rec]] = {}
    for r in crlb_ok:
        if all(k in r["metrics"] for k in CRLB_KEYS):
            by_noise.setdefault(str(r["episode"]["cell"].get("noise")), []).append(r)
    by_noise = {n: by_noise[n] for n in [*NOISE_LEVELS, *sorted(by_noise)] if n in by_noise}
    return crlb_ok, by_noise


def _figs_4_6_section(
    crlb_recs: Sequence[Rec],
    name: str | None,
    by_noise: Mapping[str, Sequence[Rec]],
    fig_dir: Path,
    figures: bool,
) -> tuple[list[str], list[str]]:
    """Figs 4–6: the curves' CSVs and figures, their tables, the crlb-v3 outcome table.

    Returns
    -------
    md : list of str
        The section's markdown lines (without the closing "Figures:" line).
    drawn : list of str
        ``"figN.png (noise LEVEL)"`` of each figure of the section.
    """
    md = [f"## Figs 4–6: CRLB and PF RMSE against time ({_CRLB})", ""]
    drawn: list[str] = []
    curves: dict[str, CrlbCurves] = {}
    for noise, rs in by_noise.items():
        c = crlb_curves([r["metrics"] for r in rs], noise)
        if c is not None:
            curves[noise] = c
    if curves:
        for i, noise in enumerate(NOISE_LEVELS, start=4):
            if noise in curves:
                if figures:
                    plot_crlb_figure(fig_dir / f"fig{i}.png", curves[noise])
                _write_curves_csv(fig_dir / f"fig{i}.csv", curves[noise])
                drawn.append(f"fig{i}.png (noise {noise})")
        md += _crlb_table(curves, by_noise)
        md += _ensemble_table(by_noise)
    elif not crlb_recs:
        why = crlb_unavailable()
        md.append(
            f"Not drawn: no {_CRLB} records in the records folder"
            + (f" ({why})." if why else " (run `parts-bench reproduce` to produce them).")
        )
    else:
        n_err = sum(r["status"] != "ok" for r in crlb_recs)
        md.append(
            f"Not drawn: the {_CRLB} records ({len(crlb_recs)}, {n_err} not ok) lack the "
            f"per-step keys {', '.join(f'`{k}`' for k in CRLB_KEYS)} that Figs 4–6 need."
        )
    if crlb_recs:
        md += ["", *_outcome_table(_outcome_cells(crlb_recs), name or _CRLB)]
    md.append("")
    return md, drawn


def _kurtosis_by_noise(recs: Iterable[Rec]) -> dict[str, list[float]]:
    """Noise level -> the ``kurtosis_excess`` values of ``recs`` (first-seen order)."""
    out: dict[str, list[float]] = {}
    for r in recs:
        out.setdefault(str(r["episode"]["cell"].get("noise")), []).extend(
            _kurtosis_values(r["metrics"])
        )
    return out


def _kurtosis_rows(sources: Sequence[tuple[str, Mapping[str, Sequence[float]]]]) -> list[list[str]]:
    """One table row per (records, noise): n, mean [CI], range, counts in [1.5, 2].

    Returns
    -------
    list of list of str
        Columns: records, noise, values, mean excess kurtosis, range, excess in [1.5, 2],
        Pearson (excess + 3) in [1.5, 2].
    """
    rows = []
    for src_name, kd in sources:
        for noise, vals in kd.items():
            a = np.asarray(vals)
            ci = stats.bootstrap_ci(a)
            pearson = a + 3.0
            rows.append(
                [
                    src_name,
                    noise,
                    str(a.size),
                    ci.fmt(),
                    f"{np.min(a):.3g} … {np.max(a):.3g}",
                    str(int(np.sum((a >= 1.5) & (a <= 2.0)))),
                    str(int(np.sum((pearson >= 1.5) & (pearson <= 2.0)))),
                ]
            )
    return rows


def _kurtosis_section(paper: Sequence[Rec], crlb_ok: Sequence[Rec]) -> tuple[list[str], Verdict]:
    """The posterior (excess) kurtosis table and claim (e)'s verdict.

    Returns
    -------
    md : list of str
        The section's markdown lines.
    verdict : Verdict
        Claim (e), decided on paper-v3, with the crlb-v3 evidence appended.
    """
    md = ["## Posterior kurtosis (excess)", ""]
    kurt = _kurtosis_by_noise(r for r in _ok(paper) if r["method"]["label"] == PF.label)
    where = ["paper-v3 (one value per episode: the mean over its steps)"] if kurt else []
    ck = {k: v for k, v in _kurtosis_by_noise(crlb_ok).items() if v}
    kurt = {k: v for k, v in kurt.items() if v}
    v_e = _claim_kurtosis(kurt, ", ".join(where) or "paper-v3")
    if ck:
        extra = _claim_kurtosis(ck, _CRLB)
        v_e.evidence += [f"{_CRLB}:", *extra.evidence[1:]]
    kurt_rows = _kurtosis_rows((("paper-v3", kurt), (_CRLB, ck)))
    if not kurt_rows:
        return [*md, "No `kurtosis_excess` in the particle filter's records.", ""], v_e
    md += [
        f"`kurtosis_excess` in the records of `{PF.label}` is the **excess** kurtosis "
        "(Pearson kurtosis − 3; a Gaussian has 0), of the weighted particle cloud's "
        "position, averaged over x and y; per-step values are averaged over each episode "
        "before they are recorded, so the table is over episodes.",
        "",
    ]
    md += md_table(
        [
            "records",
            "noise",
            "values",
            "mean excess kurtosis",
            "range",
            "excess in [1.5, 2]",
            "Pearson in [1.5, 2]",
        ],
        kurt_rows,
    )
    any_in = any(r[5] != "0" for r in kurt_rows)
    md += [
        "",
        "Excess-kurtosis values of 1.5–2 "
        + ("**appear** (see the counts)." if any_in else "**do not appear** in any record.")
        + " The seed's 'super-Gaussian' reading requires excess kurtosis > 0.",
        "",
    ]
    return md, v_e


def _claims(
    by_label: Mapping[str, Mapping[int, Rec]],
    noises: Sequence[str],
    paper: Sequence[Rec],
    crlb_ok: Sequence[Rec],
    crlb_by_noise: Mapping[str, Sequence[Rec]],
    paper_cells: Mapping[CellKey, Mapping[str, int]],
    v_e: Verdict,
) -> list[tuple[str, Verdict]]:
    """The verdicts of claims (a)–(h), with their truncation caveats.

    Returns
    -------
    list of (str, Verdict)
        The claim's text and its verdict, in the order (a) … (h).
    """
    v_a, v_b = _claim_pf_vs_raw(by_label, noises)
    # (a), (b) rest on dry and kh (or their ratios: the reference runs too) of paper-v3 cells
    with_refs = _ratio_metrics(by_label)[0] == "dry_ratio"
    pair = (PF.label, RAW.label)
    v_a.caveat = _truncation_caveat(paper_cells, pair, ("low",), references=with_refs)
    v_b.caveat = _truncation_caveat(paper_cells, pair, ("medium", "high"), references=with_refs)
    v_c = _claim_gap(_ok(paper), crlb_ok)
    v_d = _claim_rough(crlb_by_noise)
    v_f, v_g, v_h = _claims_unchecked(by_label, noises)
    v_f.caveat = _truncation_caveat(paper_cells, (PF.label,), ("low",), references=with_refs)
    v_g.caveat = v_b.caveat
    v_h.caveat = _truncation_caveat(paper_cells, pair, None, references=False)
    return [
        ("(a) At low noise the PF helps a little", v_a),
        ("(b) At medium and high noise dry and kh drop markedly with the PF", v_b),
        ("(c) The PF comes closer to the bound at high noise", v_c),
        ("(d) The bound is rougher in the move phase than in the engage phase", v_d),
        ("(e) Posterior kurtosis 1.5–2 per step (excess kurtosis)", v_e),
        ("(f) At low noise the PF's performance does not change with difficulty", v_f),
        ("(g) The PF's improvement does not fall as the noise rises", v_g),
        ("(h) The filter lowers the collision count", v_h),
    ]


def _claims_section(claims: Sequence[tuple[str, Verdict]]) -> list[str]:
    """The claims' verdict table, then each claim's evidence (markdown lines)."""
    md = ["## The paper's claims (docs/MODEL.md §8)", ""]
    md += md_table(
        ["claim", "verdict", "caveat"],
        [
            [text, f"**{v.status}**", "rests on truncated episodes (below)" if v.caveat else "–"]
            for text, v in claims
        ],
    )
    md.append("")
    for text, v in claims:
        md += [f"### {text}", "", v.markdown(), ""]
    return md


def _question_section(
    by_label: Mapping[str, Mapping[int, Rec]],
    noises: Sequence[str],
    paper_cells: Mapping[CellKey, Mapping[str, int]],
) -> tuple[list[str], str]:
    """The motion-model question: its answer, caveat and per-level comparisons.

    Returns
    -------
    md : list of str
        The section's markdown lines.
    answer : str
        The answer (:func:`_question`), quoted by the central-finding section.
    """
    md = [
        "## With the commanded velocity known, does the seed's closed-loop motion model beat "
        "a Kalman filter with the control input?",
        "",
    ]
    answer, lines = _question(by_label, noises)
    md += [answer, ""]
    q_caveat = _truncation_caveat(
        paper_cells, (PF.label, KALMAN.label, PF_CI.label), None, references=False
    )
    if q_caveat:
        md += [f"**Caveat** (the dry and kh comparisons of this answer): {q_caveat}.", ""]
    md += [ln if ln.startswith("  ") else f"- {ln}" for ln in lines]
    md.append("")
    return md, answer


def _failures_section(sel: _Selected) -> list[str]:
    """The paper-v3 and crlb-v3 error/timeout records and the episode-time table."""
    bad = [r for r in [*sel.paper, *sel.crlb] if r["status"] != "ok"]
    md = ["## Failures and episode time", ""]
    if bad:
        md.append(f"{len(bad)} error/timeout records (left out of every statistic):")
        md.append("")
        for r in bad[:20]:
            md.append(
                f"- {r['suite']} #{r['episode']['index']} `{r['method']['label']}` "
                f"{r['status']}: {str(r['message'])[:200]}"
            )
        if len(bad) > 20:
            md.append(f"- … and {len(bad) - 20} more")
    else:
        md.append("No error or timeout records.")
    md += ["", "Worker wall time per episode, from the records:", ""]
    groups = {n: rs for n, rs in ((sel.paper_name, sel.paper), (sel.crlb_name, sel.crlb)) if n}
    md += _time_table(groups) if groups else ["(no records)"]
    md.append("")
    return md


def summarize(
    records_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    quick: bool | None = None,
    figures: bool = True,
) -> Path:
    """Write ``summary.md`` and the figures from the records in ``records_dir`` only.

    Parameters
    ----------
    records_dir : path-like
        A folder of ``*.jsonl`` record files (or one file): ``paper-v3`` and ``crlb-v3``
        records, of the full run or of its quick subset.
    out_dir : path-like, optional
        Where ``summary.md`` and ``figures/`` go (default ``records_dir``).
    quick : bool, optional
        Label the records as the quick subset (True); they are selected the same way.
    figures : bool
        Draw the PNGs (default); False writes only ``summary.md`` and the curve CSVs.

    Returns
    -------
    Path
        ``OUT_DIR/summary.md``. Deterministic: the same records give the same file.
    """
    src = Path(records_dir)
    out = Path(out_dir) if out_dir is not None else (src if src.is_dir() else src.parent)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    sel = _load_selected(src, quick)
    paper = sel.paper
    paper_cells = _outcome_cells(paper)
    by_label = _by_label(_ok(paper))
    noises = [str(n) for n in _levels(_ok(paper), "noise", NOISE_LEVELS)]
    crlb_ok, crlb_by_noise = _crlb_pf_by_noise(sel.crlb)

    md = _summary_header(sel, quick)
    figs_md, drawn = _figs_1_3_section(
        paper, sel.paper_name or _PAPER, paper_cells, fig_dir, figures
    )
    md += figs_md
    figs_md, drawn_crlb = _figs_4_6_section(
        sel.crlb, sel.crlb_name, crlb_by_noise, fig_dir, figures
    )
    md += figs_md
    drawn += drawn_crlb
    md += ["Figures: " + (", ".join(drawn) if drawn else "none") + " in `figures/`.", ""]
    kurt_md, v_e = _kurtosis_section(paper, crlb_ok)
    md += kurt_md
    md += _claims_section(
        _claims(by_label, noises, paper, crlb_ok, crlb_by_noise, paper_cells, v_e)
    )
    question_md, central_known = _question_section(by_label, noises, paper_cells)
    md += question_md
    md += _withheld_section(sel.withheld, sel.withheld_name, central_known)
    md += _consistency_section(paper)
    md += _failures_section(sel)

    path = out / "summary.md"
    path.write_text("\n".join(md), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------
# command line


def add_reproduce_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``parts-bench reproduce`` to an ``argparse`` subparsers object.

    Usage: ``add_reproduce_parser(sub)`` in :func:`leaderboard.cli.build_parser`; the
    parser's ``func`` returns the exit status.
    """
    p: argparse.ArgumentParser = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments (paper-v3, crlb-v3); write Figs 1-6 and summary.md",
        description="Run paper-v3 for nav(raw), nav(opt-pf, closed-loop), nav(kalman), "
        "nav(opt-pf, control-input) and the noise-free reference, and crlb-v3 for "
        "nav(opt-pf, closed-loop); then write OUT/figures/fig1..6.png and OUT/summary.md "
        "(each claim of the paper held / not held / inconclusive) from the records only. "
        "Finished episodes in OUT are reused.",
    )
    p.add_argument("--quick", action="store_true", help="the suites' quick reductions")
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default results/reproduce, or results/reproduce-quick)",
    )
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars or timing")
    p.add_argument(
        "--summary-only",
        action="store_true",
        help="run nothing: rebuild summary.md and the figures from the records in --out",
    )
    p.set_defaults(func=_cmd_reproduce)
    return p


def _cmd_reproduce(args: argparse.Namespace) -> int:
    out = args.out or ("results/reproduce-quick" if args.quick else "results/reproduce")
    if args.summary_only:
        if not Path(out).exists():
            raise ValueError(f"no records folder {out!r}; run parts-bench reproduce first")
        path = summarize(out, out, quick=True if args.quick else None)
        print(f"wrote {path}")
        return 0
    try:
        reproduce(out, quick=args.quick, workers=args.workers, progress=not args.no_progress)
    except RuntimeError as exc:
        print(f"parts-bench: {exc}; rerun the same command to resume", file=sys.stderr)
        return 1
    return 0
