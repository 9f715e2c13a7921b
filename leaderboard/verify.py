"""Re-run a sample of records and refuse the methods whose records do not reproduce.

A record is deterministic given its method, its suite (the file whose SHA-256 it carries),
its split's entropy and the versions in its identity (:func:`leaderboard.records.identity`):
:func:`verify_records` re-runs ``k`` of each method's ok records per suite through the
harness's own episode function and compares the metrics, key for key, with the record's:
counts, flags and strings exactly, floats to :data:`ROUNDOFF_RTOL` relative. The records are
bit-identical on the machine class that wrote them; on another CPU numpy's SIMD kernels
(and OpenBLAS's) round differently, by about 1e-14 relative, and such a record passes as
"ok (round-off …)". A closed loop can also amplify round-off into another trajectory (a
count that differs), and that is refused like any other difference.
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

__all__ = ["ROUNDOFF_ATOL", "ROUNDOFF_RTOL", "verify_records"]

#: A re-run float metric within this relative difference of the record's reproduces it
#: (round-off of another CPU's kernels: about 1e-14 measured), or within
#: :data:`ROUNDOFF_ATOL` of it (values at round-off's scale around zero).
ROUNDOFF_RTOL = 1e-9
ROUNDOFF_ATOL = 1e-12

#: ``episodes_of(suite name, split)``: the split's episodes (built once per run).
Episodes = Callable[[str, str], list[EpisodeSpec]]


def _canonical(metrics: Mapping[str, Any]) -> str:
    return json.dumps(jsonable(dict(metrics)), sort_keys=True)


def _first_difference(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """The first metric (by name) that differs by more than round-off."""
    for key in sorted(set(a) | set(b)):
        if key in a and key in b:
            x, y = (json.loads(_canonical({key: m[key]}))[key] for m in (a, b))
            if _roundoff(x, y) is not None:
                continue
        return f"{key}: recorded {a.get(key)!r:.60}, re-run {b.get(key)!r:.60}"
    return "the metrics differ"


def _roundoff(a: Any, b: Any) -> float | None:
    """The largest relative difference between two JSON values that agree up to float
    round-off (0.0: equal), or None when they differ otherwise (keys, lengths, types,
    counts, flags, strings, or a float beyond :data:`ROUNDOFF_RTOL`)."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or a is None:
        return 0.0 if a == b and type(a) is type(b) else None
    if isinstance(a, float) and isinstance(b, float):
        if a == b or (a != a and b != b):  # equal, or both NaN
            return 0.0
        diff, scale = abs(a - b), max(abs(a), abs(b))
        if diff <= ROUNDOFF_ATOL or diff <= ROUNDOFF_RTOL * scale:
            return diff / scale
        return None
    if isinstance(a, int) and isinstance(b, int):
        return 0.0 if a == b else None
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return None
        parts = [_roundoff(a[k], b[k]) for k in a]
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        parts = [_roundoff(x, y) for x, y in zip(a, b, strict=True)]
    else:
        return None
    if any(x is None for x in parts):
        return None
    return max((x for x in parts if x is not None), default=0.0)


def _check_one(
    rec: Mapping[str, Any], suite: Suite, episodes_of: Episodes, episode_fn: Any
) -> str | None:
    """None when ``rec`` reproduces bit for bit, ``"ok (round-off …)"`` when it does up to
    float round-off; else why not (``episodes_of(suite name, split)``: the split's episodes,
    built once per run)."""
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
        recorded, rerun = (
            json.loads(_canonical(rec["metrics"])),
            json.loads(_canonical(res["metrics"])),
        )
        rel = _roundoff(recorded, rerun)
        if rel is not None:
            return f"ok (round-off: largest relative difference {rel:.1e})"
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
        if why is not None and not why.startswith("ok "):
            return why
    return None
