"""The board as one static page a person reads at a glance (``site/index.html``).

:func:`render_site` turns a :class:`leaderboard.board.Board` into one self-contained HTML file
(no server, no network: styles, script and figures are inline), laid out as:

* a sticky bar linking every suite's section and the definitions;
* per suite: its description and baselines; a **summary** (per metric and cell, the best
  method with its tie group, its mean and 95 % CI, and its paired difference to each
  baseline with CI); a plot of every method's mean and CI per metric and cell; the
  reproduction figures that belong to the suite (:data:`FIGURE_CAPTIONS`); the full tables
  with a **cell filter** (one cell shown at a time, so sorting never interleaves cells); how
  the episodes ended; failures; and how to reproduce each method's records;
* the definitions of every metric and statistic, linking the model document.

The tables are the ones of ``LEADERBOARD.md`` (:mod:`leaderboard.board`); the page adds the
summary, the plots and the navigation. A few lines of inline JavaScript sort the tables and
filter the cells; without JavaScript every row is shown.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import re
import shlex
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from leaderboard import stats
from leaderboard.board import (
    CAPPED_NOTE,
    OUTCOME_NOTE,
    Board,
    Row,
    failure_table,
    has_capped_rows,
    metric_tables,
    outcome_table,
    preamble,
)
from leaderboard.records import MethodSpec

__all__ = [
    "FIGURE_CAPTIONS",
    "METRIC_DEFINITIONS",
    "STATISTIC_DEFINITIONS",
    "model_heading_slug",
    "render_site",
    "run_command",
]

#: The reproduction's figures (``parts-bench reproduce``): file stem -> (suite, caption).
FIGURE_CAPTIONS: dict[str, tuple[str, str]] = {
    "fig1": (
        "paper-v3",
        "Fig. 1, low noise: dry/dry(noise-free) and kh/max(kh(noise-free), ε_g/ρ) against "
        "the arrangement's difficulty, mean and 95 % bootstrap CI over arrangements per "
        "method. An open marker with † means more than half of that cell's episodes hit "
        "the step limit, so its values measure the cap.",
    ),
    "fig2": ("paper-v3", "Fig. 2: as Fig. 1, at medium noise."),
    "fig3": ("paper-v3", "Fig. 3: as Fig. 1, at high noise."),
    "fig4": (
        "crlb-v3",
        "Fig. 4, low noise (eq. 9 truth): the closed-loop particle filter's position RMSE "
        "over Monte Carlo runs against the Cramér–Rao lower bound (full posterior bound, "
        "and the seed's eq. 10), by step (left) and aligned on the first engage→move "
        "switch (right); shaded: steps where most runs are moving a part.",
    ),
    "fig5": ("crlb-v3", "Fig. 5: as Fig. 4, at medium noise."),
    "fig6": ("crlb-v3", "Fig. 6: as Fig. 4, at high noise."),
}

#: metric -> (definition, the section of docs/MODEL.md that defines it).
METRIC_DEFINITIONS: dict[str, tuple[str, str]] = {
    "dry": (
        "Normalised path (eq. 7): the robot's true path length divided by the sum of its "
        "initial gaps to the parts and the distances between goals. Lower is better.",
        "7.1 Path and positional error",
    ),
    "kh": (
        "Positional error (eq. 8): the mean over parts of the true final distance to the "
        "goal, in part radii, at the episode's end. Lower is better.",
        "7.1 Path and positional error",
    ),
    "dry_ratio": (
        "dry divided by the noise-free run of the same arrangement (1 = as good as without "
        "noise). Lower is better.",
        "7.1 Path and positional error",
    ),
    "kh_ratio": (
        "kh divided by max(kh of the noise-free run, ε_g/ρ = 0.25). Lower is better.",
        "7.1 Path and positional error",
    ),
    "success": (
        "Share of episodes in which every part ended within ε_g = 0.25 of its goal (true "
        "state). Higher is better.",
        "7.2 Success and collisions",
    ),
    "collisions": (
        "Contact onsets per episode, robot–part, held part–part and part–part (walls apart; "
        "the touch that ends in a grasp is not one). Lower is better.",
        "7.2 Success and collisions",
    ),
    "steps": (
        "Control steps until the episode ended (success, the policy's stop, or the step "
        "limit). Lower is better.",
        "7.4 Outcomes",
    ),
    "rmse_robot": (
        "Root mean square error of the robot's estimated position over the episode's steps. "
        "Lower is better.",
        "7.3 Estimation metrics",
    ),
    "rmse_parts": (
        "Root mean square error of the parts' estimated positions over every part and step. "
        "Lower is better.",
        "7.3 Estimation metrics",
    ),
    "crlb_gap": (
        "The robot's RMSE divided by the RMS Cramér–Rao lower bound of the same steps "
        "(1 = efficient; well below 1 is impossible for an honest estimator). Lower is "
        "better.",
        "7.3 Estimation metrics",
    ),
    "crlb_gap_parts": (
        "As crlb_gap, for the parts against their static-part bound. Lower is better.",
        "7.3 Estimation metrics",
    ),
    "nees_robot_inside": (
        "Share of steps whose robot NEES lies inside the two-sided 95 % interval of χ²₃ "
        "(0.95 for a consistent filter; over- and under-confidence both lower it). Higher "
        "is better.",
        "7.3 Estimation metrics",
    ),
    "nees_parts_inside": (
        "As nees_robot_inside, for each part's position (χ²₂).",
        "7.3 Estimation metrics",
    ),
}

#: (term, definition, the section of docs/MODEL.md) of the statistics the tables show.
STATISTIC_DEFINITIONS: tuple[tuple[str, str, str], ...] = (
    ("n / failed", "ok episodes; error and timeout records (left out of every statistic).",
     "7.5 The board's statistics"),
    ("mean [95% CI]", "the mean over episodes with a 95 % percentile-bootstrap interval.",
     "7.5 The board's statistics"),
    ("IQM", "the interquartile mean: the mean of the middle half of the episodes' values.",
     "7.5 The board's statistics"),
    ("Δ mean vs B", "the mean of the paired differences to baseline B over the episodes "
     "both finished (same arrangement, same noise), with its bootstrap CI; a CI that "
     "excludes 0 is a difference the episodes support.", "7.5 The board's statistics"),
    ("P(better than B)", "the probability that the method beats B on a random shared "
     "episode (ties count half), with its bootstrap CI.", "7.5 The board's statistics"),
    ("rank / tie group", "methods share a rank while the paired CI of their mean "
     "difference to the best of their group contains 0. Rows marked reference (the oracle, "
     "fed the true state) are not ranked.", "7.5 The board's statistics"),
    ("outcome", "success, policy stop (the policy reported done), give up, truncated "
     "(the step limit came first).", "7.4 Outcomes"),
)  # fmt: skip

_MODEL_DOC = Path(__file__).resolve().parents[1] / "docs" / "MODEL.md"


def model_heading_slug(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading (lower case, punctuation dropped, spaces
    to hyphens): ``"7.1 Path and positional error"`` -> ``"71-path-and-positional-error"``."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "suite"


def _base(suite: str) -> str:
    """The shipped suite's name of a board suite (identity suffix and ``-quick`` removed)."""
    return suite.split(" [", 1)[0].removesuffix("-quick")


def run_command(method: Mapping[str, Any], suite: str, split: str) -> str:
    """The ``parts-bench run`` line that reruns a method's records of a suite.

    Parameters
    ----------
    method : mapping
        A record's ``method`` entry (``policy``, ``estimator``, ``estimator_kwargs``,
        ``policy_kwargs``, ``label``).
    suite, split : str
        The board's suite name and the split.

    Returns
    -------
    str
        A shell command; the test split's entropy is a placeholder (never stored).
    """
    spec = MethodSpec.from_dict(method)
    words = ["parts-bench", "run", "--suite", _base(suite)]
    if spec.policy != "nav":
        words += ["--policy", spec.policy]
    words += ["--estimator", spec.estimator]
    if spec.estimator_kwargs:
        words += ["--estimator-kwargs", json.dumps(spec.estimator_kwargs, sort_keys=True)]
    if spec.policy_kwargs:
        words += ["--policy-kwargs", json.dumps(spec.policy_kwargs, sort_keys=True)]
    if spec.name:
        words += ["--name", spec.name]
    if split != "dev":
        words += ["--split", split, "--entropy", "ENTROPY"]
    line = " ".join(shlex.quote(w) for w in words)
    return line + " --workers 2 --out my-results"


def _e(text: Any) -> str:
    return html.escape(str(text))


def _inline(text: str) -> str:
    """Escaped text with Markdown's inline code and emphasis as HTML (the board's notes are
    written for ``LEADERBOARD.md``)."""
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", _e(text))
    return re.sub(r"\*([^*\s][^*]*)\*", r"<em>\1</em>", out)


def _model_link(page_dir: str | os.PathLike[str] | None) -> str | None:
    """The model document's address relative to the page, or None when there is none
    (an installed package has no ``docs/``)."""
    if page_dir is None or not _MODEL_DOC.is_file():
        return None
    try:
        rel = os.path.relpath(_MODEL_DOC, Path(page_dir).resolve())
    except ValueError:  # another drive (Windows)
        return _MODEL_DOC.as_uri()
    return Path(rel).as_posix()


def _ref(section: str, model: str | None) -> str:
    """A link to one section of the model document (plain text without one)."""
    label = f"docs/MODEL.md §{section.split(' ', 1)[0]}"
    if model is None:
        return _e(label)
    return f'<a href="{_e(model)}#{_e(model_heading_slug(section))}">{_e(label)}</a>'


# --------------------------------------------------------------------------- summary
def _columns(rows: Sequence[Row]) -> list[tuple[str, str]]:
    """The (split, cell) columns of one suite's rows, in first-seen order."""
    return list(dict.fromkeys((r.split, r.cell) for r in rows))


def _column_title(col: tuple[str, str], splits: set[str]) -> str:
    split, cell = col
    return cell if len(splits) == 1 else f"{cell} ({split})"


def _summary_cell(rows: Sequence[Row], board: Board, suite: str) -> str:
    """The best method of one (metric, cell), its tie group, CI and paired differences."""
    ranked = [r for r in rows if r.rank is not None]
    if not ranked:
        return "–"
    best = ranked[0]
    tied = [r.label for r in ranked[1:] if r.rank == best.rank]
    if len(ranked) > 1 and len(tied) == len(ranked) - 1:
        # one tie group holds every method: no method is best here
        return (
            f'<span class="best">all {len(ranked)} tied</span><br><span class="tied">e.g. '
            f"{_e(best.label)} {_e(best.mean.fmt())}</span>"
        )
    out = [f'<span class="best">{_e(best.label)}</span> {_e(best.mean.fmt())}']
    if tied:
        out.append(f'<span class="tied">tied with {_e(", ".join(tied))}</span>')
    deltas = []
    for bname, blabel in board.baselines.get(suite, {}).items():
        pair = best.vs.get(bname)
        if blabel is None or pair is None:
            continue
        deltas.append(f"Δ vs {_e(blabel)}: {_e(pair[0].fmt())}")
    if deltas:
        out.append('<span class="delta">' + "; ".join(deltas) + "</span>")
    return "<br>".join(out)


def _summary(board: Board, suite: str, rows: Sequence[Row], model: str | None) -> str:
    cols = _columns(rows)
    splits = {c[0] for c in cols}
    head = "".join(f"<th>{_e(_column_title(c, splits))}</th>" for c in cols)
    body = []
    for metric in board.metrics[suite]:
        by_col: dict[tuple[str, str], list[Row]] = defaultdict(list)
        for r in rows:
            if r.metric == metric:
                by_col[(r.split, r.cell)].append(r)
        if not by_col:
            continue
        direction = "lower" if stats.lower_is_better(metric) else "higher"
        cells = "".join(
            f'<td data-cell="{_e(c[1])}">{_summary_cell(by_col.get(c, []), board, suite)}</td>'
            for c in cols
        )
        body.append(
            f'<tr><th scope="row"><a href="#def-{_e(metric)}">{_e(metric)}</a>'
            f'<span class="dir">{direction} is better</span></th>{cells}</tr>'
        )
    ref = _ref("7.5 The board's statistics", model)
    return (
        '<div class="scroll"><table class="summary"><caption>Best method per metric and cell '
        "(its rank-1 tie group; mean [95% CI]; paired Δ of its mean to each baseline "
        f"[95% CI]; {ref})</caption>"
        f"<thead><tr><th>metric</th>{head}</tr></thead><tbody>{''.join(body)}</tbody>"
        "</table></div>"
    )


def _overview(board: Board, suites: Sequence[str]) -> str:
    """Who wins where: per suite, its first metric's best method (and tie count) per cell."""
    body = []
    for suite in suites:
        metric = board.metrics[suite][0] if board.metrics[suite] else None
        rows = [r for r in board.rows if r.suite == suite and r.metric == metric]
        wins = []
        for col in _columns(rows):
            ranked = [r for r in rows if (r.split, r.cell) == col and r.rank is not None]
            if not ranked:
                continue
            ties = sum(r.rank == ranked[0].rank for r in ranked) - 1
            more = f" (+{ties} tied)" if ties else ""
            wins.append(f"{_e(col[1])}: <b>{_e(ranked[0].label)}</b>{more}")
        body.append(
            f'<tr><td><a href="#suite-{_slug(suite)}">{_e(suite)}</a></td>'
            f"<td>{_e(metric or '–')}</td><td>{'<br>'.join(wins) or '–'}</td></tr>"
        )
    return (
        '<table class="overview"><caption>At a glance: the best method per cell on each '
        "suite's first metric (each suite's summary has every metric)</caption>"
        "<thead><tr><th>suite</th><th>metric</th><th>best per cell</th></tr></thead>"
        f"<tbody>{''.join(body)}</tbody></table>"
    )


# --------------------------------------------------------------------------- plots
def _tick(cell: str) -> str:
    """``"difficulty=easy, noise=low"`` -> ``"easy\\nlow"``."""
    return "\n".join(part.split("=", 1)[-1] for part in cell.split(", "))


def _axes_title(cell: str) -> str:
    return " / ".join(part.split("=", 1)[0] for part in cell.split(", "))


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72, metadata={"Software": None})
    return buf.getvalue()


def suite_plot(board: Board, suite: str) -> bytes | None:
    """One PNG of a suite: a panel per metric, each method's mean and 95 % CI per cell.

    Returns
    -------
    bytes or None
        The PNG (deterministic: no time stamp or software tag), or None for a suite with no
        rows.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = [r for r in board.rows if r.suite == suite]
    metrics = [m for m in board.metrics[suite] if any(r.metric == m for r in rows)]
    if not metrics:
        return None
    cols = _columns(rows)
    splits = {c[0] for c in cols}
    labels = list(dict.fromkeys(r.label for r in rows))
    ncol = min(4, len(metrics))
    nrow = -(-len(metrics) // ncol)
    fig = Figure(figsize=(3.4 * ncol, 2.5 * nrow + 0.7), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    width = 0.7 / max(1, len(labels))
    by_key = {(r.metric, r.split, r.cell, r.label): r for r in rows}
    oracles = {r.label for r in rows if r.oracle}
    handles: dict[str, Any] = {}
    for ax, metric in zip(axes, metrics, strict=False):
        for j, label in enumerate(labels):
            xs, ys, lo, hi = [], [], [], []
            for i, col in enumerate(cols):
                row = by_key.get((metric, *col, label))
                if row is None or not np.isfinite(row.mean.estimate):
                    continue
                xs.append(i - 0.35 + width * (j + 0.5))
                ys.append(row.mean.estimate)
                lo.append(row.mean.estimate - row.mean.low)
                hi.append(row.mean.high - row.mean.estimate)
            if not xs:
                continue
            oracle = label in oracles
            h = ax.errorbar(
                xs, ys, yerr=[lo, hi], fmt="o" if not oracle else "D", ms=4, capsize=2,
                color=f"C{j % 10}", mfc="white" if oracle else f"C{j % 10}", lw=1,
            )  # fmt: skip
            handles.setdefault(label + (" (true state)" if oracle else ""), h)
        ax.set_title(f"{metric} ({'lower' if stats.lower_is_better(metric) else 'higher'} "
                     "is better)", fontsize=9)  # fmt: skip
        ax.set_xticks(range(len(cols)))
        ax.set_xticklabels([_tick(_column_title(c, splits)) for c in cols], fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
        ax.set_xlim(-0.5, len(cols) - 0.5)
    for ax in axes[len(metrics) :]:
        ax.set_visible(False)
    if cols:
        fig.supxlabel(_axes_title(cols[0][1]), fontsize=8)
    fig.legend(
        list(handles.values()), list(handles), loc="outside upper center",
        ncol=min(4, len(handles)), fontsize=8, frameon=False,
    )  # fmt: skip
    return _png(fig)


def _img(data: bytes, mime: str, alt: str, caption: str, cls: str) -> str:
    b64 = base64.b64encode(data).decode("ascii")
    return (
        f'<figure class="{cls}"><img alt="{_e(alt)}" src="data:{mime};base64,{b64}">'
        f"<figcaption>{_e(caption)}</figcaption></figure>"
    )


def _figure_img(caption: str, path: Path) -> str:
    """A reproduction figure's file (SVG or PNG) as a captioned image."""
    mime = "image/svg+xml" if path.suffix == ".svg" else "image/png"
    return _img(path.read_bytes(), mime, path.stem, caption, "repro")


# --------------------------------------------------------------------------- sections
def _table(head: Sequence[str], body: Sequence[Sequence[str]], ref_rows: set[int],
           cells: Sequence[str] | None = None) -> str:  # fmt: skip
    """A sortable table; ``cells`` (one per row) tags rows for the cell filter."""
    h = "".join(f"<th>{_e(c)}</th>" for c in head)
    out = []
    for i, row in enumerate(body):
        attrs = ' class="ref"' if i in ref_rows else ""
        if cells is not None:
            attrs += f' data-cell="{_e(cells[i])}"'
        out.append(f"<tr{attrs}>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>")
    return (
        f'<div class="scroll"><table class="sortable"><thead><tr>{h}</tr></thead><tbody>'
        + "".join(out)
        + "</tbody></table></div>"
    )


def _cell_filter(cells: Sequence[str]) -> str:
    if len(cells) < 2:
        return ""
    buttons = "".join(f'<button type="button" data-cell="{_e(c)}">{_e(c)}</button>' for c in cells)
    return (
        '<div class="cellfilter" role="group" aria-label="cell">Show cell: '
        f'{buttons}<button type="button" data-cell="">all</button></div>'
    )


def _metric_tables(board: Board, suite: str) -> list[str]:
    parts = []
    tables = list(metric_tables(board, suite))
    if has_capped_rows(tables):
        parts.append(f'<p class="desc">{_e(CAPPED_NOTE)}</p>')
    for metric, direction, head, body in tables:
        refs = {i for i, row in enumerate(body) if row[1] == "ref"}
        parts.append(
            f'<h4 id="{_slug(suite)}-{_e(metric)}">{_e(metric)} ({direction} is better)</h4>'
        )
        parts.append(_table(head, body, refs, cells=[row[0] for row in body]))
    return parts


def _reproduce(board: Board, suite: str) -> str:
    methods = board.methods.get(suite, {})
    splits = sorted({r.split for r in board.rows if r.suite == suite}) or ["dev"]
    items = "".join(
        f"<li><b>{_e(label)}</b><pre>{_e(run_command(m, suite, split))}</pre></li>"
        for label, m in methods.items()
        for split in splits
    )
    ident = board.identities.get(suite, "")
    return (
        "<details><summary>Reproduce these records</summary>"
        f"<p>Records of this suite were made under {_e(ident)}. Each method's records rerun "
        "with the line below (a killed run resumes; records are byte-identical on the same "
        "package, numpy and pymunk versions), and land next to the committed ones on a "
        "board: <code>parts-bench board leaderboard/results my-results --out my-board</code>. "
        "<code>parts-bench board --verify K RECORDS</code> reruns K random records of every "
        "method and refuses the methods whose records do not reproduce.</p>"
        f"<ul>{items}</ul></details>"
    )


def _suite_section(
    board: Board, suite: str, figures: Sequence[tuple[str, Path]], model: str | None
) -> str:
    rows = [r for r in board.rows if r.suite == suite]
    cells = list(dict.fromkeys(r.cell for r in rows))
    parts = [f'<section class="suite" id="suite-{_slug(suite)}" data-suite="{_e(suite)}">']
    parts.append(f"<h2>{_e(suite)}</h2>")
    try:
        from leaderboard.suites import load_suite

        parts.append(f'<p class="desc">{_e(load_suite(_base(suite)).description)}</p>')
    except ValueError:
        pass
    bl = {k: v for k, v in board.baselines.get(suite, {}).items() if v}
    if bl:
        parts.append(
            '<p class="desc">Baselines: '
            + ", ".join(f"{_e(k)} = <code>{_e(v)}</code>" for k, v in bl.items())
            + ".</p>"
        )
    parts.append(_summary(board, suite, rows, model))
    plot = suite_plot(board, suite)
    if plot is not None:
        parts.append(
            _img(plot, "image/png", f"{suite}: means and CIs",
                 f"{suite}: every method's mean and 95 % bootstrap CI per metric and cell "
                 "(open diamonds: the oracle, fed the true state).", "plot")
        )  # fmt: skip
    parts += [_figure_img(caption, path) for caption, path in figures]
    parts.append("<h3>Tables</h3>")
    parts.append(_cell_filter(cells))
    parts += _metric_tables(board, suite)
    ends = [e for e in board.outcomes if e["suite"] == suite]
    if ends:
        parts.append("<h3>How episodes ended (outcome shares per cell)</h3>")
        parts.append(f"<p>{_inline(OUTCOME_NOTE)}</p>")
        head, body = outcome_table(ends)
        ref_rows = {i for i, e in enumerate(ends) if e["reference"] or e["oracle"]}
        parts.append(_table(head, body, ref_rows, cells=[row[0] for row in body]))
    fails = [f for f in board.failures if f["suite"] == suite]
    if fails:
        parts.append("<h3>Episodes and failures per method</h3>")
        head, body = failure_table(fails)
        parts.append(_table(head, body, set()))
    parts.append(_reproduce(board, suite))
    parts.append("</section>")
    return "\n".join(parts)


def _definitions(model: str | None) -> str:
    items = [
        f'<dt id="def-{_e(m)}">{_e(m)}</dt><dd>{_e(text)} ({_ref(sec, model)})</dd>'
        for m, (text, sec) in METRIC_DEFINITIONS.items()
    ]
    items += [
        f"<dt>{_e(term)}</dt><dd>{_e(text)} ({_ref(sec, model)})</dd>"
        for term, text, sec in STATISTIC_DEFINITIONS
    ]
    doc = (
        f'<a href="{_e(model)}">docs/MODEL.md</a>' if model else "docs/MODEL.md (in the repository)"
    )
    return (
        '<section id="definitions"><h2>Definitions</h2>'
        f"<p>Every metric is defined in the model document, {doc}, §7.</p>"
        f"<dl>{''.join(items)}</dl></section>"
    )


def _place_figures(
    board: Board, figures: Sequence[str | os.PathLike[str]]
) -> tuple[dict[str, list[tuple[str, Path]]], list[tuple[str, Path]]]:
    """The figures by the board suite they belong to, and the others (captioned by name)."""
    by_base: dict[str, list[str]] = defaultdict(list)
    for suite in board.metrics:
        by_base[_base(suite)].append(suite)
    placed: dict[str, list[tuple[str, Path]]] = defaultdict(list)
    other: list[tuple[str, Path]] = []
    for f in figures:
        p = Path(f)
        known = FIGURE_CAPTIONS.get(p.stem)
        if known and by_base.get(known[0]):
            placed[by_base[known[0]][0]].append((known[1], p))
        else:
            other.append((p.name, p))
    return placed, other


def render_site(
    board: Board,
    figures: Sequence[str | os.PathLike[str]] = (),
    *,
    page_dir: str | os.PathLike[str] | None = None,
) -> str:
    """The board as one self-contained HTML page.

    Parameters
    ----------
    board : Board
        From :func:`leaderboard.board.build_board`.
    figures : sequence of path-like
        PNG/SVG files to embed (data URIs): the reproduction's ``figN`` in their suite's
        section with :data:`FIGURE_CAPTIONS`, others in a closing section.
    page_dir : path-like, optional
        The folder the page is written to, so the page links the model document by a
        relative address (no link when None or when there is no ``docs/MODEL.md``).

    Returns
    -------
    str
        The page (UTF-8 text).
    """
    model = _model_link(page_dir)
    suites = sorted(board.metrics)
    placed, other = _place_figures(board, figures)
    nav = "".join(f'<a href="#suite-{_slug(s)}">{_e(s)}</a>' for s in suites)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>parts-rearrange leaderboard</title>",
        f"<style>{_CSS}</style></head><body>",
        f'<nav id="top"><b>parts-rearrange</b>{nav}<a href="#definitions">definitions</a></nav>',
        "<main><h1>parts-rearrange leaderboard</h1>",
    ]
    parts += [f'<p class="pre">{_inline(p)}</p>' for p in preamble(board) if p]
    parts.append(
        "<p>Each suite opens with a summary (the best method per metric and cell), then a "
        "plot of every method, then the tables (pick a cell; click a column header to "
        "sort). Metric and statistic definitions are at the "
        '<a href="#definitions">end</a>.</p>'
    )
    parts.append(_overview(board, suites))
    for suite in suites:
        parts.append(_suite_section(board, suite, placed.get(suite, []), model))
    if other:
        parts.append('<section id="figures"><h2>Figures</h2>')
        parts += [_figure_img(caption, path) for caption, path in other]
        parts.append("</section>")
    parts.append(_definitions(model))
    parts.append(f"</main><script>{_JS}</script></body></html>")
    return "\n".join(parts) + "\n"


_JS = """
document.querySelectorAll("table.sortable th").forEach(function (th) {
  th.addEventListener("click", function () {
    var table = th.closest("table"), body = table.tBodies[0];
    var idx = Array.prototype.indexOf.call(th.parentNode.children, th);
    var asc = th.dataset.dir !== "asc"; th.dataset.dir = asc ? "asc" : "desc";
    var key = function (tr) {
      var t = tr.children[idx].textContent.trim(), v = parseFloat(t);
      return isNaN(v) ? t : v;
    };
    Array.from(body.rows).sort(function (a, b) {
      var x = key(a), y = key(b), c = (typeof x === typeof y) ? (x < y ? -1 : x > y ? 1 : 0)
        : (typeof x === "number" ? -1 : 1);
      return asc ? c : -c;
    }).forEach(function (tr) { body.appendChild(tr); });
  });
});
function showCell(section, cell) {
  section.querySelectorAll("table.sortable tr[data-cell]").forEach(function (tr) {
    tr.hidden = cell !== "" && tr.dataset.cell !== cell;
  });
  section.querySelectorAll(".cellfilter button").forEach(function (b) {
    b.setAttribute("aria-pressed", b.dataset.cell === cell ? "true" : "false");
  });
}
document.querySelectorAll("section.suite").forEach(function (section) {
  var buttons = section.querySelectorAll(".cellfilter button");
  buttons.forEach(function (b) {
    b.addEventListener("click", function () { showCell(section, b.dataset.cell); });
  });
  if (buttons.length) { showCell(section, buttons[0].dataset.cell); }
});
"""

_CSS = """
body { font-family: system-ui, sans-serif; margin: 0; color: #222; }
main { padding: 0 1.5em 3em; max-width: 110em; }
nav#top { position: sticky; top: 0; z-index: 2; background: #24292f; padding: 0.5em 1.5em;
  display: flex; flex-wrap: wrap; gap: 0.3em 1.1em; font-size: 0.9em; }
nav#top b, nav#top a { color: #fff; } nav#top a { text-decoration: none; }
nav#top a:hover { text-decoration: underline; }
section { scroll-margin-top: 3em; border-top: 2px solid #d0d7de; margin-top: 1.5em; }
h2 { margin: 0.5em 0 0.2em; } h3 { margin: 1.2em 0 0.3em; } h4 { margin: 0.9em 0 0.2em; }
p.desc { margin: 0.2em 0; color: #444; } p.pre { font-size: 0.85em; color: #555; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; margin: 0.4em 0 1em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.45em; text-align: left; vertical-align: top; }
thead th { background: #f0f0f0; }
table.sortable th { cursor: pointer; user-select: none; }
th[data-dir="asc"]::after { content: " \\25B2"; } th[data-dir="desc"]::after { content: " \\25BC"; }
tr.ref td { font-style: italic; color: #555; }
table.overview caption, table.summary caption { text-align: left; font-size: 0.9em;
  color: #444; padding: 0.2em 0; }
table.summary td { line-height: 1.25; min-width: 14em; }
table.summary th[scope=row] a { font-weight: bold; }
.dir { display: block; font-weight: normal; font-size: 0.8em; color: #666; }
.best { font-weight: bold; } .tied, .delta { font-size: 0.85em; color: #555; }
.cellfilter { margin: 0.4em 0; font-size: 0.9em; }
.cellfilter button { margin: 0.1em; border: 1px solid #999; background: #fff; border-radius: 3px;
  cursor: pointer; }
.cellfilter button[aria-pressed=true] { background: #24292f; color: #fff; }
figure { margin: 0.8em 0; } figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-size: 0.85em; color: #444; max-width: 60em; }
pre { background: #f6f8fa; padding: 0.4em; overflow-x: auto; font-size: 0.85em; }
dt { font-weight: bold; margin-top: 0.5em; } dd { margin-left: 1.5em; }
"""
