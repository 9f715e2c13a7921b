"""Re-run a sample of records and refuse the methods whose records do not reproduce.

A record is deterministic given its method, its suite (the file whose SHA-256 it carries),
its split's entropy and the versions in its identity (:func:`leaderboard.records.identity`):
:func:`verify_records` re-runs ``k`` of each method's ok records per suite through the
harness's own episode function and compares the metrics, key for key, with the record's.
A method is *refused* on a suite when any sampled record differs, cannot be re-run here
(its suite file changed, another installation's versions, a test split without its
entropy), or is not an ok record of a known suite. ``parts-bench board --verify K`` drops
refused methods' rows and lists them with the reason.
"""

from __future__ import annotations

import functools
import json
import os
import random
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from leaderboard.records import MethodSpec, identity, jsonable, latest_records
from leaderboard.runner import plugin_code_sha256, run_identity, run_one
from leaderboard.suites import EpisodeSpec, Suite, load_suite

__all__ = ["verify_records"]

#: ``episodes_of(suite name, split)``: the split's episodes (built once per run).
Episodes = Callable[[str, str], list[EpisodeSpec]]


def _canonical(metrics: Mapping[str, Any]) -> str:
    return json.dumps(jsonable(dict(metrics)), sort_keys=True)


def _first_difference(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b or _canonical({key: a[key]}) != _canonical({key: b[key]}):
            return f"{key}: recorded {a.get(key)!r:.60}, re-run {b.get(key)!r:.60}"
    return "the metrics differ"


def _check_one(
    rec: Mapping[str, Any], suite: Suite, episodes_of: Episodes, episode_fn: Any
) -> str | None:
    """None when ``rec`` reproduces; else why not (``episodes_of(suite name, split)``: the
    split's episodes, built once per run)."""
    split, index = rec["split"], int(rec["episode"]["index"])
    try:
        episodes = episodes_of(suite.run_name, split)
    except ValueError as exc:
        return f"cannot rebuild its episode: {exc}"
    if index >= len(episodes):
        return f"episode {index} does not exist in {suite.name} ({len(episodes)} episodes)"
    spec = episodes[index]
    if run_identity(suite, spec) != identity(rec):
        return "made under another suite file, package or dependency version, or entropy"
    method = MethodSpec.from_dict(rec["method"])
    if plugin_code_sha256(method) != rec.get("code_sha256", {}):
        return "the plug-in's code is not the code the record was made with (code_sha256)"
    res = run_one(episode_fn, method, spec)
    if res["status"] != "ok":
        return f"the re-run ended with {res['status']}: {res['message']}"
    if _canonical(res["metrics"]) != _canonical(rec["metrics"]):
        return f"episode {index}: " + _first_difference(rec["metrics"], res["metrics"])
    return None


def verify_records(
    records: Iterable[Mapping[str, Any]],
    k: int,
    *,
    seed: int = 0,
    episode_fn: Any = "leaderboard.evaluate:evaluate_episode",
    progress: Callable[[str], None] | None = None,
    suite_files: Sequence[str | os.PathLike[str]] = (),
) -> list[dict[str, Any]]:
    """Re-run ``k`` random ok records of every (suite, method) and return the refusals.

    Parameters
    ----------
    records : iterable of dict
        Result records (reference runs are not sampled).
    k : int
        Records re-run per suite and method (all of them when fewer).
    seed : int
        Seed of the sample (a fixed seed: the same records are checked each time).
    episode_fn : callable or str
        The episode function that made the records.
    progress : callable, optional
        Called with a line per checked record.
    suite_files : sequence of path-like
        TOML files of suites that are not shipped (records name their suite; a shipped
        suite is found by name).

    Returns
    -------
    list of dict
        ``{"suite", "label", "checked", "reason"}`` for each refused (suite, method).
    """
    if int(k) != k or k < 1:
        raise ValueError(f"k must be an int >= 1, got {k!r}")
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for r in latest_records(records):
        if not r["episode"].get("reference"):
            groups[(r["suite"], r["method"]["label"])].append(r)
    rng = random.Random(seed)
    suites: dict[str, Suite | str] = {}
    for f in suite_files:
        s = load_suite(f)
        suites[s.run_name] = s
    refused: list[dict[str, Any]] = []

    @functools.cache
    def episodes_of(name: str, split: str) -> list[EpisodeSpec]:
        suite = suites[name]
        assert not isinstance(suite, str)
        return suite.episodes(split)

    for (name, label), group in sorted(groups.items()):
        if name not in suites:
            try:
                suites[name] = load_suite(name)
            except ValueError as exc:
                suites[name] = str(exc)
        suite = suites[name]
        sample = _sample(group, k, rng)
        reason = _reason(sample, suite, episodes_of, episode_fn, progress)
        if reason is not None:
            refused.append(
                {"suite": name, "label": label, "checked": len(sample), "reason": reason}
            )
    return refused


def _sample(
    group: Sequence[Mapping[str, Any]], k: int, rng: random.Random
) -> list[Mapping[str, Any]]:
    ordered = sorted(group, key=lambda r: (r["split"], r["episode"]["index"]))
    return rng.sample(ordered, min(k, len(ordered)))


def _reason(
    sample: Sequence[Mapping[str, Any]],
    suite: Suite | str,
    episodes_of: Episodes,
    episode_fn: Any,
    progress: Callable[[str], None] | None,
) -> str | None:
    """Why the sampled records of one method do not verify (None: they all do)."""
    if isinstance(suite, str):
        return f"unknown suite: {suite}"
    for rec in sample:
        if rec["status"] != "ok":
            continue  # failures are counted on the board; there is nothing to reproduce
        why = _check_one(rec, suite, episodes_of, episode_fn)
        if progress is not None:
            progress(f"{rec['suite']} {rec['method']['label']} #{rec['episode']['index']}: "
                     f"{'ok' if why is None else why}")  # fmt: skip
        if why is not None:
            return why
    return None
