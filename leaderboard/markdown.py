"""Markdown for the reports (``summary.md``, ``LEADERBOARD.md``)."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["md_table"]


def md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A pipe table, one string per line: the header, the ``---`` rule, one line per row.

    ``|`` inside a cell is escaped, so a cell never splits the row.

    Examples
    --------
    >>> md_table(["a", "b"], [["1", "x|y"]])
    ['| a | b |', '|---|---|', '| 1 | x\\\\|y |']
    """

    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    out = ["| " + " | ".join(esc(h) for h in head) + " |"]
    out.append("|" + "|".join("---" for _ in head) + "|")
    out += ["| " + " | ".join(esc(c) for c in row) + " |" for row in rows]
    return out
