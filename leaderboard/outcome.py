"""How an episode ended: one explicit outcome per episode, and shares of them per cell.

:func:`leaderboard.episode.run_episode` ends an episode in one of four ways, recorded as
``summary["outcome"]`` (and so as ``metrics["outcome"]`` of every ok record):

``success``
    The env terminated: every part within ``goal_tol`` of its goal on the true state.
``policy_stop``
    The policy reported ``done`` (the analytic controller: every part *looks* placed on its
    estimate, the seed's ``t_f``) and did not give up.
``give_up``
    The policy reported ``done`` with ``gave_up`` true (the controller stopped after bounded
    retries on some part). A policy without a ``gave_up`` attribute never gives up.
``truncated``
    The env truncated: the step limit (``task.max_episode_steps``, or a ``TimeLimit``)
    was reached first.

The eq. 9 study (``crlb-v3``, ``withheld-v2``, :mod:`leaderboard.eq9`) does not go through
:func:`~leaderboard.episode.run_episode`: it runs the controller's plan on the truth until
every part is at its goal or ``max_episode_steps`` steps have passed, with no policy stop,
so its records are ``success`` or ``truncated`` by the same rule.

Records written before the field existed are read by :func:`record_outcome`, which derives
the outcome from ``success`` and ``policy_done``: the runner's loop has no other exit (a
raised error or timeout makes a non-ok record), and no policy could give up then, so the
derivation is exact for those records. ``steps`` is not needed for it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = [
    "OUTCOMES",
    "OUTCOME_NAMES",
    "episode_outcome",
    "fmt_share",
    "outcome_counts",
    "record_outcome",
    "share_columns",
    "truncation_dominated",
]

#: The outcomes, in display order.
OUTCOMES: tuple[str, ...] = ("success", "policy_stop", "give_up", "truncated")
#: Column headings of the outcome-share tables.
OUTCOME_NAMES: dict[str, str] = {
    "success": "success",
    "policy_stop": "policy stop",
    "give_up": "give up",
    "truncated": "truncated",
}


def episode_outcome(
    *, terminated: bool, truncated: bool, policy_done: bool, gave_up: bool = False
) -> str:
    """The outcome of an episode from how its loop ended (see the module docstring).

    Termination (true success) wins over everything; then a policy stop (``give_up`` when
    the policy says it gave up); then truncation.

    Raises
    ------
    ValueError
        When none of the three happened (the episode did not end).
    """
    if terminated:
        return "success"
    if policy_done:
        return "give_up" if gave_up else "policy_stop"
    if truncated:
        return "truncated"
    raise ValueError("the episode did not end: neither terminated, truncated nor policy done")


def record_outcome(metrics: Mapping[str, Any] | None) -> str | None:
    """The outcome of an ok record's metrics: its ``outcome``, or one derived for old records.

    Old records (no ``outcome``): ``success`` → ``success``; ``policy_done`` →
    ``policy_stop``; otherwise ``truncated``. None when neither ``outcome`` nor ``success``
    is present (an episode function that reports neither).
    """
    if not metrics:
        return None
    o = metrics.get("outcome")
    if isinstance(o, str) and o in OUTCOMES:
        return o
    if "success" not in metrics or metrics["success"] is None:
        return None
    if bool(metrics["success"]):
        return "success"
    if bool(metrics.get("policy_done", False)):
        return "policy_stop"
    return "truncated"


def outcome_counts(records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """Counts of each outcome over the ok records, plus ``n`` (ok records) and ``unknown``.

    Records that are not ok (error, timeout) are not counted here.
    """
    out = dict.fromkeys(OUTCOMES, 0)
    out["unknown"] = 0
    n = 0
    for r in records:
        if r.get("status", "ok") != "ok":
            continue
        n += 1
        o = record_outcome(r.get("metrics"))
        out[o if o is not None else "unknown"] += 1
    out["n"] = n
    return out


def fmt_share(k: int, n: int) -> str:
    """A share as a percentage with its counts; ``"– (0/0)"`` without episodes.

    >>> fmt_share(28, 30)
    '93 % (28/30)'
    """
    if n <= 0:
        return "– (0/0)"
    return f"{100.0 * k / n:.0f} % ({k}/{n})"


def share_columns(counts: Mapping[str, int], *, unknown: bool) -> list[str]:
    """The share cells of one table row: each outcome of :data:`OUTCOMES` as
    :func:`fmt_share` (``" †"`` after ``truncated`` when it dominates), then ``unknown``
    when the table has that column. Used by the board and ``summary.md``."""
    n = int(counts["n"])
    cells = [fmt_share(int(counts[o]), n) for o in OUTCOMES]
    if truncation_dominated(counts):
        cells[OUTCOMES.index("truncated")] += " †"
    if unknown:
        cells.append(fmt_share(int(counts["unknown"]), n))
    return cells


def truncation_dominated(counts: Mapping[str, int]) -> bool:
    """True when truncated episodes are more than half of the counted ones."""
    n = int(counts.get("n", 0))
    return n > 0 and 2 * int(counts.get("truncated", 0)) > n
