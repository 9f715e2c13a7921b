"""Write the board's two outputs from records: ``LEADERBOARD.md`` and the static site.

:func:`write_board` reads the records, builds the board (:func:`leaderboard.board.build_board`)
and writes the Markdown (:func:`leaderboard.board.render_markdown`) and the page
(:func:`leaderboard.site.render_site`). ``parts-bench board`` and
``benchmarks/regenerate.py`` call it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from leaderboard import stats
from leaderboard.board import Board, build_board, render_markdown
from leaderboard.records import read_records
from leaderboard.site import render_site

__all__ = ["write_board"]


def _shown(path: str | os.PathLike[str]) -> str:
    """A source as the board names it: relative to the working folder when inside it (a
    board regenerated from the repository root does not carry the machine's paths)."""
    p = Path(path)
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(path)


def write_board(
    records: Iterable[Mapping[str, Any]]
    | str
    | os.PathLike[str]
    | Sequence[str | os.PathLike[str]],
    *,
    out_md: str | os.PathLike[str],
    out_html: str | os.PathLike[str] | None,
    figures: Sequence[str | os.PathLike[str]] = (),
    baselines: Mapping[str, str] | None = None,
    n_boot: int = stats.DEFAULT_N_BOOT,
    seed: int = 0,
    refused: Sequence[Mapping[str, Any]] = (),
) -> Board:
    """Build the board and write ``LEADERBOARD.md`` and (optionally) the HTML page.

    Parameters
    ----------
    records : records, or a path / paths of ``.jsonl`` files or directories
        Directories contribute every ``*.jsonl`` in them.
    out_md, out_html : path-like
        Outputs (parents created); ``out_html=None`` skips the page. Both are required:
        nothing is written to a default place (the committed board is never overwritten
        unless named).
    figures : sequence of path-like
        PNG/SVG files embedded in the page: the reproduction's ``figN.png`` go to their
        suite's section with a caption (:data:`leaderboard.site.FIGURE_CAPTIONS`), any
        other file to a closing section under its file name.
    baselines, n_boot, seed
        As in :func:`leaderboard.board.build_board`.
    refused : sequence of dict
        :func:`leaderboard.verify.verify_records`'s refusals: those (suite, method)s'
        records are left out, and the board says why.

    Returns
    -------
    Board
    """
    truncated: list[str] = []
    sources: list[str] = []
    if isinstance(records, (str, os.PathLike)) or (
        isinstance(records, Sequence)
        and records
        and all(isinstance(p, (str, os.PathLike)) for p in records)
    ):
        paths = [records] if isinstance(records, (str, os.PathLike)) else list(records)
        res = read_records(paths)
        recs: list[Mapping[str, Any]] = list(res.records)
        truncated = res.truncated
        sources = [_shown(p) for p in paths]
    else:
        recs = list(records)  # type: ignore[arg-type]
    drop = {(r["suite"], r["label"]) for r in refused}
    recs = [r for r in recs if (r["suite"], r["method"]["label"]) not in drop]
    board = build_board(
        recs,
        baselines=baselines,
        n_boot=n_boot,
        seed=seed,
        truncated=truncated,
        sources=sources,
    )
    board.refused = [dict(r) for r in refused]
    md = Path(out_md)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(render_markdown(board), encoding="utf-8")
    if out_html is not None:
        page = Path(out_html)
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(render_site(board, figures, page_dir=page.parent), encoding="utf-8")
    return board
