"""Paired comparison of two records files of the same suite (e.g. before and after a change).

For every method label and cell present in both files, prints the mean of each metric in
both, and the paired difference ``after − before`` over the episodes both ran, with its
bootstrap 95 % CI (:func:`leaderboard.stats.paired_difference`), plus the outcome shares.
Used for the closed-loop work's "no more collisions than before" check::

    git worktree add /tmp/base <base-commit>
    (cd /tmp/base && python -c "..." )   # run the suite's methods with the old code
    python benchmarks/compare_records.py /tmp/base-results/loop-v2-dev.jsonl \\
        leaderboard/results/loop-v2-dev.jsonl --metrics collisions dry success

Two methods of one file (the controller with its closing options off against the defaults,
on ``loop-v2``'s shared episodes)::

    python benchmarks/compare_records.py leaderboard/results/loop-v2-dev.jsonl \\
        leaderboard/results/loop-v2-dev.jsonl --pair "nav-off(kalman)" "nav(kalman)"
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter, defaultdict

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def _load(path: str) -> dict[tuple[str, str], dict[tuple[int, int], dict]]:
    from leaderboard.outcome import record_outcome
    from leaderboard.records import latest_records, read_records

    out: dict[tuple[str, str], dict[tuple[int, int], dict]] = defaultdict(dict)
    for r in latest_records(read_records(path).records):
        if r.get("status") != "ok" or r["episode"].get("reference"):
            continue
        ep = r["episode"]
        # the whole cell (every grid axis: noise, difficulty, noise model, ...), and the
        # episode within it (arrangement, replicate): only the same episode is paired
        cell = json.dumps(dict(sorted(ep["cell"].items())))
        m = dict(r["metrics"])
        m["outcome"] = record_outcome(r["metrics"])
        out[(r["method"]["label"], cell)][(int(ep["arrangement"]), int(ep["replicate"]))] = m
    return out


def _num(v: object) -> float:
    """A metric value as a float (booleans as 0/1; missing as nan)."""
    return float("nan") if v is None else float(v)  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--metrics", nargs="+", default=["collisions", "dry", "success"])
    ap.add_argument(
        "--pair",
        nargs=2,
        action="append",
        metavar=("BEFORE_LABEL", "AFTER_LABEL"),
        help="compare this method of BEFORE with that method of AFTER (repeatable); "
        "default: every label present in both",
    )
    args = ap.parse_args(argv)
    from leaderboard.stats import paired_difference

    a, b = _load(args.before), _load(args.after)
    cells = sorted({c for _, c in a} | {c for _, c in b})
    if args.pair:
        pairs = [((x, c), (y, c)) for x, y in args.pair for c in cells]
        found = {lab for lab, _ in a} | {lab for lab, _ in b}
        missing = [lab for pair in args.pair for lab in pair if lab not in found]
        if missing:
            raise SystemExit(f"--pair: no records of {missing}; labels found: {sorted(found)}")
    else:
        pairs = [(k, k) for k in sorted(set(a) & set(b))]
    for ka, kb in pairs:
        if ka not in a or kb not in b:
            continue
        ids = sorted(set(a[ka]) & set(b[kb]))
        label = kb[0] if ka[0] == kb[0] else f"{ka[0]} -> {kb[0]}"
        print(f"\n{label}  {kb[1]}  ({len(ids)} paired episodes)")
        for which, recs in (("before", a[ka]), ("after", b[kb])):
            c = Counter(recs[i]["outcome"] for i in ids)
            print(f"  outcomes {which}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
        for metric in args.metrics:
            x = np.array([_num(b[kb][i].get(metric)) for i in ids])
            y = np.array([_num(a[ka][i].get(metric)) for i in ids])
            ci = paired_difference(x, y)
            print(
                f"  {metric:12s} before {np.nanmean(y):9.3f}  after {np.nanmean(x):9.3f}  "
                f"Δ {ci.estimate:+9.3f} [{ci.low:+.3f}, {ci.high:+.3f}]"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
