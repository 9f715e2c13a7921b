"""The leaderboard: tables derived from result records only (``LEADERBOARD.md``, a site).

:func:`build_board` turns records (:mod:`leaderboard.records`) into rows, one per suite ×
split × cell × method × metric, with ``n``, failures, the mean and the IQM with 95 %
percentile-bootstrap CIs, paired differences and probabilities of improvement against two
baselines (``raw`` and ``opt-pf``), and tie-group ranks (:mod:`leaderboard.stats`).
:func:`render_markdown` renders them as ``LEADERBOARD.md``; :mod:`leaderboard.site` as a
static page, and :func:`leaderboard.publish.write_board` writes both.

Rules
-----
* Only ``ok`` records enter statistics; ``error`` and ``timeout`` records are counted as
  failures per method and cell and left out of the means. When an episode was retried
  (``--retry-errors``) the latest record wins.
* Pairs are episodes with the same (suite, split, episode index): the same arrangement and
  the same noise for both methods.
* ``dry_ratio`` and ``kh_ratio`` (the seed's normalisation) divide by the noise-free
  reference run of the same arrangement, ``kh`` with the floor ``max(kh_ref, kh_floor)``
  (the record's ``metrics["kh_floor"]`` if the episode function reports one, else
  :data:`DEFAULT_KH_FLOOR` = ``ε_g/ρ`` with the default task).
* The oracle (true state as the estimate) is shown as a reference row and not ranked.
* How episodes ended (:mod:`leaderboard.outcome`: ``success``, ``policy_stop``,
  ``give_up``, ``truncated``) is tabulated per suite, cell and method as shares of the ok
  episodes; records without an ``outcome`` (written before it existed) get one derived
  from ``success`` and ``policy_done``. Error and timeout records are not in the shares;
  the table counts them in a column of their own, as the failure table does.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from leaderboard import stats
from leaderboard.markdown import md_table
from leaderboard.outcome import (
    OUTCOME_NAMES,
    OUTCOMES,
    outcome_counts,
    share_columns,
    truncation_dominated,
)
from leaderboard.records import identity, identity_label, latest_records

__all__ = [
    "DEFAULT_KH_FLOOR",
    "Board",
    "Row",
    "add_reference_ratios",
    "build_board",
    "failure_table",
    "metric_table",
    "metric_tables",
    "outcome_table",
    "preamble",
    "render_markdown",
]

#: ``ε_g / ρ`` with the default task (goal_tol 0.25, unit radii): the ``kh_ratio`` floor.
DEFAULT_KH_FLOOR: float = 0.25
#: Metrics shown when a suite's file cannot be found (in this order, if present).
FALLBACK_METRICS: tuple[str, ...] = (
    "dry_ratio",
    "kh_ratio",
    "dry",
    "kh",
    "collisions",
    "success",
    "rmse_robot",
    "crlb_gap",
)
#: Preferred baseline labels; a missing one falls back to the first method whose
#: estimator has that name.
DEFAULT_BASELINES: dict[str, str] = {"raw": "nav(raw)", "opt-pf": "nav(opt-pf, closed-loop)"}


def _cell_key(cell: Mapping[str, Any], axes: Sequence[str]) -> str:
    return ", ".join(f"{a}={cell.get(a)}" for a in axes) if axes else "all"


def add_reference_ratios(
    records: Iterable[Mapping[str, Any]], kh_floor: float = DEFAULT_KH_FLOOR
) -> list[dict[str, Any]]:
    """Add ``dry_ratio`` and ``kh_ratio`` to ok records that have a noise-free reference.

    The reference of an episode is the ok record with ``episode.reference`` true in the same
    suite and split whose ``seed_key`` has the same seed cell and arrangement.

    Returns
    -------
    list of dict
        Copies of the records (metrics dicts copied too).
    """
    recs = [dict(r) for r in records]
    refs: dict[tuple[Any, ...], Mapping[str, Any]] = {}
    for r in recs:
        ep = r["episode"]
        if ep.get("reference") and r["status"] == "ok":
            refs[(r["suite"], r["split"], *ep["seed_key"][:2])] = r["metrics"]
    for r in recs:
        ep = r["episode"]
        r["metrics"] = dict(r.get("metrics") or {})
        if ep.get("reference") or r["status"] != "ok":
            continue
        ref = refs.get((r["suite"], r["split"], *ep["seed_key"][:2]))
        if ref is None:
            continue
        m = r["metrics"]
        if _finite(m.get("dry")) and _finite(ref.get("dry")) and ref["dry"] > 0:
            m["dry_ratio"] = m["dry"] / ref["dry"]
        if _finite(m.get("kh")) and _finite(ref.get("kh")):
            floor = ref.get("kh_floor", m.get("kh_floor", kh_floor))
            m["kh_ratio"] = m["kh"] / max(float(ref["kh"]), float(floor))
    return recs


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _value(v: Any) -> float:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return float("nan")


@dataclass(frozen=True)
class Row:
    """One method's statistics for one metric in one cell of one suite split."""

    suite: str
    split: str
    cell: str
    metric: str
    label: str
    oracle: bool
    n: int
    failures: int
    mean: stats.CI
    iqm: stats.CI
    rank: int | None
    vs: dict[str, tuple[stats.CI, stats.CI] | None] = field(default_factory=dict)


@dataclass
class Board:
    """Everything :func:`render_markdown` / :func:`render_html` show."""

    rows: list[Row]
    failures: list[dict[str, Any]]
    references: list[dict[str, Any]]
    baselines: dict[str, dict[str, str | None]]  # suite -> baseline name -> label
    metrics: dict[str, list[str]]  # suite -> metrics in display order
    n_records: int
    truncated: list[str]
    sources: list[str]
    n_boot: int = stats.DEFAULT_N_BOOT
    #: outcome counts per suite x split x cell x method (:func:`_outcome_entry`)
    outcomes: list[dict[str, Any]] = field(default_factory=list)
    #: rows whose values no honest method reaches (:func:`_implausible`)
    flags: list[dict[str, Any]] = field(default_factory=list)
    #: (suite, method)s whose records did not reproduce (``parts-bench board --verify``)
    refused: list[dict[str, Any]] = field(default_factory=list)
    #: suite -> method label -> the records' ``method`` entry (how to rerun it)
    methods: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    #: suite -> :func:`leaderboard.records.identity_label` of its records
    identities: dict[str, str] = field(default_factory=dict)


def _split_identities(recs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records of one suite made under different identities (suite file, package or
    dependency versions, entropy: :func:`leaderboard.records.identity`) become separate
    suites on the board, ``NAME [identity]``, so nothing is paired or ranked across them."""
    idents: dict[str, set[tuple[Any, ...]]] = defaultdict(set)
    for r in recs:
        idents[r["suite"]].add(identity(r))
    out = []
    for r in recs:
        if len(idents[r["suite"]]) > 1:
            r = {**r, "suite": f"{r['suite']} [{identity_label(identity(r))}]"}
        out.append(r)
    return out


#: The smallest mean ``crlb_gap`` (RMSE over the Cramér-Rao bound) an honest estimator is
#: expected to show in a cell: the bound holds in expectation, and a cell's mean over its
#: episodes falls 10 % below it only by a fault (or records that were not earned).
MIN_PLAUSIBLE_CRLB_GAP = 0.9


def _implausible(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """Rows (oracle rows aside) whose mean ``crlb_gap`` is below
    :data:`MIN_PLAUSIBLE_CRLB_GAP`: flagged on the board, to be checked with ``--verify``."""
    return [
        {"suite": r.suite, "split": r.split, "cell": r.cell, "label": r.label,
         "metric": r.metric, "value": r.mean.estimate}
        for r in rows
        if r.metric == "crlb_gap" and not r.oracle and r.mean.estimate < MIN_PLAUSIBLE_CRLB_GAP
    ]  # fmt: skip


def _suite_metrics(suite: str, present: set[str]) -> list[str]:
    base = suite.split(" [", 1)[0].removesuffix("-quick")
    try:
        from leaderboard.suites import load_suite

        wanted = list(load_suite(base).metrics)
    except ValueError:
        wanted = list(FALLBACK_METRICS)
    extra = ["dry_ratio", "kh_ratio"] if {"dry_ratio", "kh_ratio"} & present else []
    order = [m for m in [*wanted, *extra] if m in present]
    return list(dict.fromkeys(order))


def _pick_baselines(
    methods: Mapping[str, Mapping[str, Any]], wanted: Mapping[str, str]
) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name, label in wanted.items():
        if label in methods:
            out[name] = label
            continue
        # the analytic controller's row first (a learned policy on the same estimator is
        # what is compared with it), then by label
        cands = sorted(
            (spec.get("policy", "nav") != "nav", lbl)
            for lbl, spec in methods.items()
            if spec.get("estimator") == name
        )
        out[name] = cands[0][1] if cands else None
    return out


def _outcome_entry(
    suite: str, split: str, cell: str, group: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Outcome counts of one method's records in one cell (ok ones; the rest as ``failed``)."""
    first = group[0]
    counts = outcome_counts(group)
    return {
        "suite": suite,
        "split": split,
        "cell": cell,
        "label": first["method"]["label"],
        "reference": bool(first["episode"].get("reference")),
        "oracle": first["method"].get("estimator") == "oracle",
        "failed": sum(r["status"] != "ok" for r in group),
        **counts,
    }


def _varying_axes(cells: Sequence[Mapping[str, Any]]) -> list[str]:
    """The cell keys whose value differs between episodes, in first-seen order.

    Returns
    -------
    list of str
        The grid axes that name a suite's cells (empty: one cell, ``"all"``).
    """
    return [
        k
        for k in dict.fromkeys(k for c in cells for k in c)
        if len({repr(c.get(k)) for c in cells}) > 1
    ]


def _failure_entries(suite: str, srecs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Episode and failure counts per (reference, method label, split) of one suite.

    Returns
    -------
    list of dict
        One entry per key, sorted by (reference, label, split): ``episodes``, ``ok``,
        ``error``, ``timeout`` and the first failure's ``example`` message.
    """
    fail: dict[tuple[bool, str, str], dict[str, Any]] = {}
    for r in srecs:
        key = (bool(r["episode"].get("reference")), r["method"]["label"], r["split"])
        f = fail.setdefault(
            key,
            {
                "suite": suite,
                "label": key[1],
                "split": key[2],
                "episodes": 0,
                "ok": 0,
                "error": 0,
                "timeout": 0,
                "example": None,
                "reference": key[0],
            },
        )
        f["episodes"] += 1
        f[r["status"]] += 1
        if r["status"] != "ok" and f["example"] is None:
            f["example"] = f"episode {r['episode']['index']}: {r['message']}"
    return [fail[k] for k in sorted(fail)]


def _reference_entries(
    suite: str, refs: Sequence[Mapping[str, Any]], ref_axes: Sequence[str]
) -> list[dict[str, Any]]:
    """Means of the noise-free reference runs per (split, cell) of one suite.

    Returns
    -------
    list of dict
        One entry per (split, cell) in first-seen order: ``label``, ``n`` (ok runs),
        ``failures`` and the means of ``dry``, ``kh``, ``success``, ``collisions`` (NaN
        when no run has a finite value).
    """
    ref_groups: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for r in refs:
        ref_groups[(r["split"], _cell_key(r["episode"]["cell"], ref_axes))].append(r)
    entries: list[dict[str, Any]] = []
    for (split, cell), group in ref_groups.items():
        ok = [g for g in group if g["status"] == "ok"]
        entry: dict[str, Any] = {
            "suite": suite,
            "split": split,
            "cell": cell,
            "label": group[0]["method"]["label"],
            "n": len(ok),
            "failures": len(group) - len(ok),
        }
        for m in ("dry", "kh", "success", "collisions"):
            v = np.array([_value(g["metrics"].get(m)) for g in ok], dtype=float)
            entry[m] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        entries.append(entry)
    return entries


def _suite_outcomes(
    suite: str,
    main: Sequence[Mapping[str, Any]],
    axes: Sequence[str],
    refs: Sequence[Mapping[str, Any]],
    ref_axes: Sequence[str],
) -> list[dict[str, Any]]:
    """How one suite's episodes ended, per (split, cell, method).

    Returns
    -------
    list of dict
        :func:`_outcome_entry` of each group, the main runs' first, then the reference
        runs' (cells named by ``ref_axes``), each in first-seen order.
    """
    outcomes: list[dict[str, Any]] = []
    for sel, oaxes in ((main, axes), (refs, ref_axes)):
        per: dict[tuple[str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
        for r in sel:
            cell = _cell_key(r["episode"]["cell"], oaxes)
            per[(r["split"], cell, r["method"]["label"])].append(r)
        outcomes.extend(_outcome_entry(suite, *k[:2], g) for k, g in per.items())
    return outcomes


def _vs_baselines(
    lbl: str,
    vals: Mapping[str, Mapping[int, float]],
    baselines: Mapping[str, str | None],
    *,
    lower: bool,
    n_boot: int,
    seed: int,
) -> dict[str, tuple[stats.CI, stats.CI] | None]:
    """Paired comparisons of method ``lbl`` with each baseline on their shared episodes.

    Returns
    -------
    dict
        Baseline name -> (paired difference of the means, probability of improvement), or
        None for the baseline itself, a missing baseline or no shared episode.
    """
    vs: dict[str, tuple[stats.CI, stats.CI] | None] = {}
    for bname, blabel in baselines.items():
        if blabel is None or blabel == lbl or blabel not in vals:
            vs[bname] = None
            continue
        keys = sorted(set(vals[lbl]) & set(vals[blabel]))
        if not keys:
            vs[bname] = None
            continue
        a = np.array([vals[lbl][k] for k in keys])
        b = np.array([vals[blabel][k] for k in keys])
        vs[bname] = (
            stats.paired_difference(a, b, n_boot=n_boot, seed=seed),
            stats.probability_of_improvement(a, b, lower_is_better=lower, n_boot=n_boot, seed=seed),
        )
    return vs


@dataclass(frozen=True)
class _Cell:
    """One (suite, split, cell) group of main runs, as :func:`_metric_rows` reads it."""

    suite: str
    split: str
    cell: str
    group: Sequence[Mapping[str, Any]]
    labels: list[str]  # method labels in first-seen order
    oracle: set[str]  # labels of oracle methods (reference rows, not ranked)
    nfail: dict[str, int]  # label -> error/timeout records


def _cell_group(suite: str, split: str, cell: str, group: Sequence[Mapping[str, Any]]) -> _Cell:
    """The labels, oracle labels and failure counts of one cell's records.

    Returns
    -------
    _Cell
    """
    labels = list(dict.fromkeys(r["method"]["label"] for r in group))
    oracle = {r["method"]["label"] for r in group if r["method"]["estimator"] == "oracle"}
    nfail = {lbl: 0 for lbl in labels}
    for r in group:
        if r["status"] != "ok":
            nfail[r["method"]["label"]] += 1
    return _Cell(suite, split, cell, group, labels, oracle, nfail)


def _metric_rows(
    c: _Cell,
    metric: str,
    baselines: Mapping[str, str | None],
    *,
    n_boot: int,
    seed: int,
) -> list[Row]:
    """The rows of one metric in one cell: ranked methods first, then the unranked.

    Returns
    -------
    list of Row
        One per method with a finite value or a failure, in rank order (the oracle and
        methods without values after, sorted by label).
    """
    lower = stats.lower_is_better(metric)
    vals: dict[str, dict[int, float]] = {lbl: {} for lbl in c.labels}
    for r in c.group:
        if r["status"] == "ok":
            val = _value(r["metrics"].get(metric))
            if math.isfinite(val):
                vals[r["method"]["label"]][int(r["episode"]["index"])] = val
    ranked = stats.tie_groups(
        {lbl: vv for lbl, vv in vals.items() if lbl not in c.oracle and vv},
        lower_is_better=lower,
        n_boot=n_boot,
        seed=seed,
    )
    ranks = {e.label: e.rank for e in ranked}
    order = [e.label for e in ranked] + sorted(lbl for lbl in c.labels if lbl not in ranks)
    rows: list[Row] = []
    for lbl in order:
        x = np.fromiter(vals[lbl].values(), dtype=float, count=len(vals[lbl]))
        if x.size == 0 and c.nfail[lbl] == 0:
            continue
        vs = _vs_baselines(lbl, vals, baselines, lower=lower, n_boot=n_boot, seed=seed)
        rows.append(
            Row(
                suite=c.suite,
                split=c.split,
                cell=c.cell,
                metric=metric,
                label=lbl,
                oracle=lbl in c.oracle,
                n=int(x.size),
                failures=c.nfail[lbl],
                mean=stats.bootstrap_ci(x, "mean", n_boot=n_boot, seed=seed),
                iqm=stats.bootstrap_ci(x, "iqm", n_boot=n_boot, seed=seed),
                rank=ranks.get(lbl),
                vs=vs,
            )
        )
    return rows


def _suite_rows(
    suite: str,
    main: Sequence[Mapping[str, Any]],
    axes: Sequence[str],
    metrics: Sequence[str],
    baselines: Mapping[str, str | None],
    *,
    n_boot: int,
    seed: int,
) -> list[Row]:
    """The statistics rows of one suite, per (split, cell) in first-seen order, then metric.

    Returns
    -------
    list of Row
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for r in main:
        groups[(r["split"], _cell_key(r["episode"]["cell"], axes))].append(r)
    rows: list[Row] = []
    for (split, cell), group in groups.items():
        c = _cell_group(suite, split, cell, group)
        for metric in metrics:
            rows += _metric_rows(c, metric, baselines, n_boot=n_boot, seed=seed)
    return rows


def build_board(
    records: Iterable[Mapping[str, Any]],
    *,
    baselines: Mapping[str, str] | None = None,
    kh_floor: float = DEFAULT_KH_FLOOR,
    n_boot: int = stats.DEFAULT_N_BOOT,
    seed: int = 0,
    truncated: Sequence[str] = (),
    sources: Sequence[str] = (),
) -> Board:
    """Compute the board from records.

    Parameters
    ----------
    records : iterable of dict
        Result records (any suites, splits, methods).
    baselines : mapping, optional
        Baseline name -> preferred label (default :data:`DEFAULT_BASELINES`).
    kh_floor : float
        Floor of the ``kh_ratio`` denominator when records do not report one.
    n_boot, seed : int
        Bootstrap resamples and the fixed seed (reproducible boards).

    Returns
    -------
    Board
    """
    recs = add_reference_ratios(_split_identities(latest_records(records)), kh_floor)
    wanted = dict(baselines or DEFAULT_BASELINES)
    by_suite: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in recs:
        by_suite[r["suite"]].append(r)
    rows: list[Row] = []
    failures: list[dict[str, Any]] = []
    outcomes: list[dict[str, Any]] = []
    references: list[dict[str, Any]] = []
    chosen: dict[str, dict[str, str | None]] = {}
    suite_metrics: dict[str, list[str]] = {}
    methods: dict[str, dict[str, dict[str, Any]]] = {}
    identities: dict[str, str] = {}
    for suite in sorted(by_suite):
        srecs = sorted(by_suite[suite], key=lambda r: (r["split"], r["episode"]["index"]))
        main = [r for r in srecs if not r["episode"].get("reference")]
        refs = [r for r in srecs if r["episode"].get("reference")]
        axes = _varying_axes([r["episode"]["cell"] for r in main])
        ref_axes = [a for a in axes if a not in ("noise", "noise_model")]
        chosen[suite] = _pick_baselines({r["method"]["label"]: r["method"] for r in main}, wanted)
        present = {k for r in main if r["status"] == "ok" for k in r["metrics"]}
        suite_metrics[suite] = _suite_metrics(suite, present)
        methods[suite] = {r["method"]["label"]: dict(r["method"]) for r in srecs}
        identities[suite] = identity_label(identity(srecs[0]))
        failures += _failure_entries(suite, srecs)
        references += _reference_entries(suite, refs, ref_axes)
        outcomes += _suite_outcomes(suite, main, axes, refs, ref_axes)
        rows += _suite_rows(
            suite, main, axes, suite_metrics[suite], chosen[suite], n_boot=n_boot, seed=seed
        )
    return Board(
        rows=rows,
        flags=_implausible(rows),
        failures=failures,
        references=references,
        baselines=chosen,
        metrics=suite_metrics,
        n_records=len(recs),
        truncated=list(truncated),
        sources=list(sources),
        n_boot=int(n_boot),
        outcomes=outcomes,
        methods=methods,
        identities=identities,
    )


# --------------------------------------------------------------------------- rendering
_HEAD = (
    "cell",
    "rank",
    "method",
    "split",
    "n",
    "failed",
    "mean [95% CI]",
    "IQM [95% CI]",
)


def _label(row: Row) -> str:
    return f"{row.label} (reference: true state)" if row.oracle else row.label


def metric_tables(
    board: Board, suite: str
) -> Iterator[tuple[str, str, list[str], list[list[str]]]]:
    """The suite's non-empty :func:`metric_table` in its metric order, as ``(metric,
    direction, head, body)`` with ``direction`` ``"lower"`` or ``"higher"`` (is better): the
    tables of ``LEADERBOARD.md`` and of the site."""
    for metric in board.metrics[suite]:
        head, body = metric_table(board, suite, metric)
        if body:
            yield metric, "lower" if stats.lower_is_better(metric) else "higher", head, body


def metric_table(board: Board, suite: str, metric: str) -> tuple[list[str], list[list[str]]]:
    bl = board.baselines.get(suite, {})
    head = list(_HEAD)
    for blabel in bl.values():
        if blabel is None:
            continue
        head += [f"Δ mean vs {blabel}", f"P(better than {blabel})"]
    capped = {
        (e["split"], e["cell"], e["label"])
        for e in board.outcomes
        if e["suite"] == suite and truncation_dominated(e)
    }
    body = []
    for r in board.rows:
        if r.suite != suite or r.metric != metric:
            continue
        mark = " †" if (r.split, r.cell, r.label) in capped else ""
        cells = [
            r.cell,
            "ref" if r.oracle else ("–" if r.rank is None else str(r.rank)),
            _label(r) + mark,
            r.split,
            str(r.n),
            str(r.failures),
            r.mean.fmt(),
            r.iqm.fmt(),
        ]
        for bname, blabel in bl.items():
            if blabel is None:
                continue
            pair = r.vs.get(bname)
            cells += ["–", "–"] if pair is None else [pair[0].fmt(), pair[1].fmt(2)]
        body.append(cells)
    return head, body


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:.3g}"
    return "–" if v is None else str(v)


def failure_table(fails: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the per-method episodes-and-failures table (markdown and HTML)."""
    head = ["method", "split", "episodes", "ok", "error", "timeout", "first failure"]
    body = [
        [
            f["label"] + (" (noise-free reference)" if f["reference"] else ""),
            f["split"],
            str(f["episodes"]),
            str(f["ok"]),
            str(f["error"]),
            str(f["timeout"]),
            (f["example"] or "")[:160],
        ]
        for f in fails
    ]
    return head, body


#: Explanation printed above every outcome-share table.
OUTCOME_NOTE = (
    "How the episodes ended, as shares of each method's ok episodes in the cell: `success` "
    "(the env terminated: every part at its goal), `policy stop` (the policy reported done), "
    "`give up` (it reported done after giving up on a part), `truncated` (the step limit "
    "came first). Records without an `outcome` field are read from `success` and "
    "`policy_done`. `failed` counts error/timeout records, which are not in the shares. "
    "† marks cells where truncated episodes are more than half."
)


#: Explanation above a suite's metric tables when a row is marked.
CAPPED_NOTE = (
    "† after a method: more than half of its episodes in that cell ran to the step limit, so "
    "its metrics there are mostly the limit's (a policy that moves little has a short path "
    "and few collisions); read them with its success and the outcome shares."
)


def has_capped_rows(tables: Sequence[tuple[str, str, list[str], list[list[str]]]]) -> bool:
    """Whether any row of :func:`metric_tables`' tables is marked † (its label column), so
    that :data:`CAPPED_NOTE` belongs above them (``LEADERBOARD.md`` and the site)."""
    return any(row[2].endswith(" †") for *_, body in tables for row in body)


def outcome_table(entries: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the outcome-share table (markdown and HTML)."""
    unknown = any(e["unknown"] for e in entries)
    head = ["cell", "method", "split", "n", *(OUTCOME_NAMES[o] for o in OUTCOMES)]
    head += ["unknown"] if unknown else []
    head.append("failed")
    body = []
    for e in entries:
        n = int(e["n"])
        label = e["label"]
        if e["reference"]:
            label += " (noise-free reference)"
        elif e["oracle"]:
            label += " (reference: true state)"
        row = [e["cell"], label, e["split"], str(n), *share_columns(e, unknown=unknown)]
        row.append(str(e["failed"]))
        body.append(row)
    return head, body


def _md_table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    return "\n".join(md_table(head, body))


def preamble(board: Board) -> list[str]:
    src = ", ".join(f"`{s}`" for s in board.sources) or "the given records"
    out = [
        f"Generated by `parts-bench board` from {board.n_records} records ({src}). "
        "Do not edit by hand: rerun the command.",
        "",
        "Each row is one method in one cell, from the split named in the row (`dev`: public "
        "seeds; `test`: entropy given at run time). `n` counts ok episodes; failed ones "
        "(errors and timeouts) are listed and left out of every statistic. Intervals are "
        f"95 % percentile-bootstrap CIs ({board.n_boot} resamples, fixed seed). Differences and "
        "probabilities of improvement are paired over the episodes both methods finished "
        "(same arrangement, same noise). Methods share a rank while the paired CI of their "
        "mean difference to the best of their group contains 0. Rows marked *reference* "
        "(the oracle, fed the true state) are not ranked.",
    ]
    if board.truncated:
        out += ["", f"Skipped incomplete last lines: {', '.join(board.truncated)}."]
    for r in board.refused:
        out += [
            "",
            f"Refused by --verify: {r['label']} on {r['suite']} ({r['checked']} records "
            f"re-run): {r['reason']}. Its rows are not shown.",
        ]
    for f in board.flags:
        out += [
            "",
            f"Flagged: {f['label']} on {f['suite']} ({f['split']}, {f['cell']}) has mean "
            f"{f['metric']} {f['value']:.3f}, below {MIN_PLAUSIBLE_CRLB_GAP}: no honest "
            "estimator beats the Cramér–Rao bound by that much; check its records with "
            "`parts-bench board --verify K`.",
        ]
    return out


def render_markdown(board: Board) -> str:
    """The board as Markdown (``LEADERBOARD.md``)."""
    out = ["# Leaderboard", "", *preamble(board)]
    for suite in sorted(board.metrics):
        out += ["", f"## {suite}", ""]
        bl = {k: v for k, v in board.baselines.get(suite, {}).items() if v}
        if bl:
            out.append("Baselines: " + ", ".join(f"{k} = `{v}`" for k, v in bl.items()) + ".")
            out.append("")
        tables = list(metric_tables(board, suite))
        if has_capped_rows(tables):
            out += [CAPPED_NOTE, ""]
        for metric, direction, head, body in tables:
            out += [f"### {metric} ({direction} is better)", "", _md_table(head, body), ""]
        refs = [r for r in board.references if r["suite"] == suite]
        if refs:
            out += ["### Noise-free reference runs (the ratios' denominators)", ""]
            head = ["cell", "method", "split", "n", "failed", "dry", "kh", "success"]
            body = [
                [
                    r["cell"],
                    r["label"],
                    r["split"],
                    str(r["n"]),
                    str(r["failures"]),
                    _fmt(r["dry"]),
                    _fmt(r["kh"]),
                    _fmt(r["success"]),
                ]
                for r in refs
            ]
            out += [_md_table(head, body), ""]
        ends = [e for e in board.outcomes if e["suite"] == suite]
        if ends:
            out += ["### How episodes ended (outcome shares per cell)", "", OUTCOME_NOTE, ""]
            head, body = outcome_table(ends)
            out += [_md_table(head, body), ""]
        fails = [f for f in board.failures if f["suite"] == suite]
        if fails:
            out += ["### Episodes and failures per method", ""]
            head, body = failure_table(fails)
            out += [_md_table(head, body), ""]
    return "\n".join(out).rstrip() + "\n"
