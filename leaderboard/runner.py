"""Run a suite: every (method, episode) once, in parallel, resumable, one record each.

:func:`run_suite` lists the suite's (method, episode) pairs, skips those already recorded
in ``OUT_DIR/SUITE-SPLIT.jsonl``, runs the rest through an episode function on any
:class:`concurrent.futures.Executor` (default: in-process for one worker, a
``ProcessPoolExecutor`` otherwise; a Dask cluster through
``Client(...).get_executor(pure=False)`` works unchanged) and appends one record per pair
as results arrive (:class:`leaderboard.records.RecordWriter`: atomic appends).

The episode function is the harness's contract with the environment::

    def episode_fn(method: MethodSpec, episode: EpisodeSpec) -> dict[str, JSON]: ...

It must be a picklable top-level callable (or a ``"module:function"`` string, resolved in
each worker); it builds the env, estimator and policy from the two specs (seeds from
``episode.env_seed`` / ``episode.rng("estimator")`` / ``episode.rng("policy")``), runs the
episode and returns the metrics. Methods travel as strings (``module:Class`` or
``path/to/file.py:Class``) and are imported in each worker the same way
(:func:`load_object`, :func:`estimators.base.make_estimator`).

Failures never stop a run: an exception becomes an ``error`` record with its message; an
episode that exceeds ``episode.time_budget_s`` becomes a ``timeout`` record. The budget is
first enforced in the worker with ``SIGALRM`` (where the episode runs on a process's main
thread). That alarm is advisory, so the runner's own pool
(:class:`~leaderboard.pool.EpisodePool`, used unless an ``executor`` is given) also kills a
worker still busy ``kill_grace_s`` after the budget, and its workers die with the runner.
Third-party methods (module or file plug-ins, saved models) always run in that pool, behind
a process boundary, even with one worker; built-in methods with one worker run in-process.
On a given executor (e.g. Dask) the budget stays advisory: the episode may check
``episode.deadline``, and an over-budget result is turned into a ``timeout`` afterwards.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import hashlib
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any

from leaderboard.pool import GRACE_S, EpisodePool
from leaderboard.records import (
    MethodSpec,
    RecordWriter,
    done_keys,
    identity,
    jsonable,
    make_record,
    read_records,
    records_path,
    versions,
)
from leaderboard.suites import EpisodeSpec, Suite, load_suite
from parts_env.plugins import is_path_spec, load_object

__all__ = [
    "EpisodeFn",
    "EpisodeTimeout",
    "RunSummary",
    "dask_executor",
    "load_object",
    "method_kwargs",
    "plugin_code_sha256",
    "run_identity",
    "run_one",
    "run_suite",
]

EpisodeFn = Callable[[MethodSpec, EpisodeSpec], Mapping[str, Any]]


class EpisodeTimeout(Exception):
    """Raised in the worker when an episode exceeds its time budget."""


def _absolute(spec: str) -> str:
    """``path/file.py:Name`` (or an existing file, e.g. a saved SB3 model) with the path made
    absolute, since workers may run in another directory."""
    if ":" in spec:
        mod, _, attr = spec.rpartition(":")
        if is_path_spec(mod):
            return f"{Path(mod).expanduser().resolve()}:{attr}"
        return spec
    if ("/" in spec or "\\" in spec or "." in spec) and Path(spec).expanduser().is_file():
        return str(Path(spec).expanduser().resolve())
    return spec


def _worker_method(method: MethodSpec) -> MethodSpec:
    return MethodSpec(
        policy=_absolute(method.policy),
        estimator=_absolute(method.estimator),
        estimator_kwargs=method.estimator_kwargs,
        policy_kwargs=method.policy_kwargs,
        name=method.label,
    )


def _check_loadable(method: MethodSpec) -> None:
    """Fail early (in the parent) for a third-party spec that cannot be imported."""
    if ":" in method.policy:
        load_object(method.policy)
    if ":" in method.estimator:
        try:
            from estimators.base import resolve_estimator_class
        except ImportError:  # pragma: no cover - estimators is part of the package
            load_object(method.estimator)
        else:
            resolve_estimator_class(method.estimator)


@functools.lru_cache(maxsize=1)
def _versions() -> dict[str, str | None]:
    return versions()


def _on_alarm(signum: int, frame: FrameType | None) -> None:
    raise EpisodeTimeout


def _describe(exc: BaseException) -> str:
    text = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    tb = traceback.extract_tb(exc.__traceback__)
    if tb:
        last = tb[-1]
        text += f" (at {Path(last.filename).name}:{last.lineno} in {last.name})"
    return text


def run_one(
    episode_fn: EpisodeFn | str, method: MethodSpec, episode: EpisodeSpec
) -> dict[str, Any]:
    """Run one episode in the current process under its time budget; never raises.

    Parameters
    ----------
    episode_fn : callable or str
        The episode function, or its ``"module:function"`` spec.
    method, episode : MethodSpec, EpisodeSpec

    Returns
    -------
    dict
        ``{"status", "message", "metrics", "wall_time", "versions"}``.
    """
    budget = float(episode.time_budget_s)
    t0 = time.perf_counter()
    spec = replace(episode, deadline=time.monotonic() + budget)
    use_alarm = threading.current_thread() is threading.main_thread() and hasattr(
        signal, "setitimer"
    )
    old_handler: Any = None
    old_timer = (0.0, 0.0)
    status, message, metrics = "ok", None, None
    try:
        if use_alarm:
            old_handler = signal.signal(signal.SIGALRM, _on_alarm)
            old_timer = signal.setitimer(signal.ITIMER_REAL, budget)
        try:
            try:
                fn = load_object(episode_fn) if isinstance(episode_fn, str) else episode_fn
                out = fn(method, spec)
            finally:
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, 0.0)
            if not isinstance(out, Mapping):
                raise TypeError(
                    f"the episode function must return a dict of metrics, got {type(out).__name__}"
                )
            metrics = jsonable(out)
        except EpisodeTimeout:
            status, message = "timeout", f"exceeded the time budget of {budget:g} s"
        except Exception as exc:
            status, message = "error", _describe(exc)
    finally:
        if use_alarm:
            signal.signal(
                signal.SIGALRM, old_handler if old_handler is not None else signal.SIG_DFL
            )
            if old_timer[0] > 0:  # give a caller's pending alarm its remaining time back
                left = max(old_timer[0] - (time.perf_counter() - t0), 1e-3)
                signal.setitimer(signal.ITIMER_REAL, left, old_timer[1])
    wall = time.perf_counter() - t0
    if status == "ok" and wall > budget:
        status, message, metrics = (
            "timeout",
            f"took {wall:.3g} s, over the time budget of {budget:g} s",
            None,
        )
    return {
        "status": status,
        "message": message,
        "metrics": metrics or {},
        "wall_time": wall,
        "versions": _versions(),
    }


@dataclass(frozen=True)
class RunSummary:
    """What :func:`run_suite` did.

    Attributes
    ----------
    path : Path
        The records file.
    total : int
        (method, episode) pairs in the run.
    skipped : int
        Pairs already recorded (resume).
    ok, error, timeout : int
        Records written by this call, by status.
    wall_time : float
        Seconds.
    """

    path: Path
    total: int
    skipped: int
    ok: int
    error: int
    timeout: int
    wall_time: float


@contextlib.contextmanager
def dask_executor(address: str) -> Iterator[cf.Executor]:
    """A Dask cluster as a ``concurrent.futures.Executor`` (``--executor dask://HOST:PORT``).

    Parameters
    ----------
    address : str
        ``dask://HOST:PORT`` or ``tcp://HOST:PORT`` of a running scheduler. The workers need
        this package (and any third-party method files, by the same absolute path).

    Yields
    ------
    concurrent.futures.Executor
        ``Client(address).get_executor(pure=False)``; the client closes on exit.

    Raises
    ------
    ValueError
        For another scheme; ``ImportError`` (with the install hint) without ``distributed``.
    """
    if address.startswith("dask://"):
        address = "tcp://" + address.removeprefix("dask://")
    if not address.startswith(("tcp://", "tls://", "inproc://")):
        raise ValueError(
            f"executor address must be dask://HOST:PORT (or tcp://HOST:PORT), got {address!r}"
        )
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "--executor dask://... needs the 'distributed' package: "
            "pip install 'parts-rearrange[dask]'"
        ) from exc
    client = Client(address)
    try:
        yield client.get_executor(pure=False)
    finally:
        client.close()


def _check_labels(methods: Iterable[MethodSpec]) -> None:
    seen: dict[str, MethodSpec] = {}
    for m in methods:
        prev = seen.setdefault(m.label, m)
        if prev.to_dict() != m.to_dict():
            raise ValueError(
                f"two different methods share the label {m.label!r}: {prev.to_dict()} and "
                f"{m.to_dict()}; give one of them another --name"
            )


def _check_existing(
    existing: list[dict[str, Any]], suite: Suite, methods: Iterable[MethodSpec], path: Path
) -> None:
    specs = {m.label: m.to_dict() for m in methods}
    for rec in existing:
        if rec.get("suite") != suite.run_name or rec.get("suite_version") != suite.version:
            raise ValueError(
                f"{path} holds records of suite {rec.get('suite')!r} v{rec.get('suite_version')}, "
                f"not {suite.run_name!r} v{suite.version}; use another --out directory"
            )
        label = rec["method"]["label"]
        if label in specs and rec["method"] != specs[label]:
            raise ValueError(
                f"{path} already has records labelled {label!r} for a different method "
                f"({rec['method']} vs {specs[label]}); pick another --name or --out"
            )


def _prepare(
    suite: Suite | str,
    methods: Iterable[MethodSpec],
    *,
    quick: bool,
    workers: int,
) -> tuple[Suite, list[MethodSpec], list[MethodSpec]]:
    """Load the suite and check the methods before anything runs.

    Returns
    -------
    suite : Suite
        Loaded (and reduced to its quick subset with ``quick``).
    methods : list of MethodSpec
        The methods, in order.
    checked : list of MethodSpec
        The methods and the suite's reference method (if any): whose labels the records
        already in the folder are checked against.

    Raises
    ------
    ValueError
        No method, ``workers < 1``, duplicate labels or a third-party spec that cannot be
        imported.
    """
    if isinstance(suite, str):
        suite = load_suite(suite, quick=quick)
    elif quick:
        suite = suite.quick()
    methods = list(methods)
    if not methods:
        raise ValueError("run_suite needs at least one method")
    if int(workers) < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    ref = suite.reference_method
    checked = [*methods, *([ref] if ref is not None else [])]
    _check_labels(checked)
    for m in methods:
        _check_loadable(m)
    return suite, methods, checked


@dataclass(frozen=True)
class _Plan:
    """The pairs of a run that still need a record, and where the records go."""

    path: Path  # OUT_DIR/SUITE-SPLIT.jsonl
    total: int  # (method, episode) pairs in the run
    todo: list[tuple[MethodSpec, EpisodeSpec]]  # pairs without a (kept) record, in order
    wmethods: dict[str, MethodSpec]  # label -> the method as a worker loads it
    kwargs: dict[str, dict[str, dict[str, Any]]]  # label -> method_kwargs
    code: dict[str, dict[str, str]]  # label -> plugin_code_sha256 (empty for built-ins)


def method_kwargs(method: MethodSpec, episode: EpisodeSpec) -> dict[str, dict[str, Any]]:
    """The keyword arguments a method's estimator and policy are built with in ``episode``:
    the method's own plus the suite defaults the class accepts (as
    :func:`leaderboard.methods.build_estimator` / ``build_policy`` pass them), e.g. the
    suite's ``n_particles``. A spec this package cannot resolve gives its own kwargs."""
    from leaderboard.factory import builder

    est = dict(method.estimator_kwargs)
    if method.estimator != "oracle":
        try:
            est = builder("estimator", method.estimator, est, episode.estimator_defaults)[1]
        except ValueError:  # a name only the episode function knows (e.g. a test's)
            pass
    pol = builder("policy", method.policy, method.policy_kwargs, episode.policy_defaults)[1]
    return {"estimator": jsonable(est), "policy": jsonable(pol)}


def plugin_code_sha256(method: MethodSpec) -> dict[str, str]:
    """SHA-256 of the files of a method's file plug-ins (``path/to/file.py:Class``), by
    role (``policy``, ``estimator``); empty for built-in and importable-module specs."""
    out = {}
    for role, spec in (("policy", method.policy), ("estimator", method.estimator)):
        mod, _, _ = spec.rpartition(":")
        if mod and is_path_spec(mod) and Path(mod).expanduser().is_file():
            out[role] = hashlib.sha256(Path(mod).expanduser().read_bytes()).hexdigest()
    return out


def run_identity(suite: Suite, episode: EpisodeSpec) -> tuple[Any, ...]:
    """The :func:`~leaderboard.records.identity` of the record this installation would
    write for ``episode`` of ``suite``."""
    return identity(
        {
            "suite_version": suite.version,
            "suite_sha256": suite.sha256 or None,
            "versions": _versions(),
            "seeds": episode.record_seeds(),
        }
    )


def _plan(
    suite: Suite,
    methods: list[MethodSpec],
    checked: Sequence[MethodSpec],
    out_dir: str | os.PathLike[str],
    split: str,
    entropy: int | str | None,
    retry_errors: bool,
    cells: Mapping[str, Any] | None = None,
) -> _Plan:
    """List the run's pairs (in ``cells`` only, if given) and leave out those already
    recorded in ``out_dir``.

    Returns
    -------
    _Plan

    Raises
    ------
    ValueError
        If the records there belong to another suite or to another method of a label in
        ``checked`` (:func:`_check_existing`).
    """
    tasks = suite.tasks(methods, split, entropy)
    if cells:
        tasks = _in_cells(tasks, cells, suite.run_name)
    path = records_path(out_dir, suite.run_name, split)
    existing = read_records(path).records if path.exists() else []
    _check_existing(existing, suite, checked, path)
    if tasks:
        current = run_identity(suite, tasks[0][1])
        same = [r for r in existing if identity(r) == current]
        if len(same) < len(existing):
            warnings.warn(
                f"{path}: {len(existing) - len(same)} records were made under another suite "
                f"file, package or dependency version, or entropy; they are kept apart (the "
                f"board shows them as their own rows) and their episodes run again here",
                RuntimeWarning,
                stacklevel=3,
            )
        existing = same
    done = done_keys(existing, retry_errors=retry_errors)
    todo = [(m, e) for m, e in tasks if (m.label, split, e.index) not in done]
    firsts = {m.label: (m, e) for m, e in reversed(todo)}
    return _Plan(
        path,
        len(tasks),
        todo,
        {m.label: _worker_method(m) for m, _ in todo},
        {label: method_kwargs(m, e) for label, (m, e) in firsts.items()},
        {label: plugin_code_sha256(m) for label, (m, _) in firsts.items()},
    )


def _in_cells(
    tasks: list[tuple[MethodSpec, EpisodeSpec]], cells: Mapping[str, Any], suite: str
) -> list[tuple[MethodSpec, EpisodeSpec]]:
    """The pairs whose episode's cell has every value of ``cells`` (compared as text)."""
    keys = sorted({k for _, e in tasks for k in e.cell})
    for key, value in cells.items():
        if key not in keys:
            raise ValueError(f"cells: {suite}'s cells have no key {key!r}; its keys are {keys}")
        have = sorted({str(e.cell[key]) for _, e in tasks})
        if str(value) not in have:
            raise ValueError(
                f"cells: no episode of {suite} has {key}={value!r}; its values are {have}"
            )
    want = {k: str(v) for k, v in cells.items()}
    return [(m, e) for m, e in tasks if all(str(e.cell[k]) == v for k, v in want.items())]


class _Recorder:
    """Writes each finished pair's record, counts statuses and moves the progress bar."""

    def __init__(self, plan: _Plan, desc: str, *, progress: bool, fsync: bool) -> None:
        from tqdm.auto import tqdm

        self.plan = plan
        self.bar = tqdm(
            total=plan.total,
            initial=plan.total - len(plan.todo),
            desc=desc,
            unit="ep",
            disable=not progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        self.writer = RecordWriter(plan.path, fsync=fsync)
        self.counts = {"ok": 0, "error": 0, "timeout": 0}

    def __call__(self, m: MethodSpec, e: EpisodeSpec, res: Mapping[str, Any]) -> None:
        """Append the record of ``m`` on ``e`` from :func:`run_one`'s result ``res``."""
        rec = make_record(
            suite=e.suite,
            suite_version=e.suite_version,
            split=e.split,
            method=m,
            episode=e.record_fields(),
            seeds=e.record_seeds(),
            metrics=res["metrics"],
            status=res["status"],
            message=res["message"],
            wall_time=res["wall_time"],
            versions_=res["versions"],
            suite_sha256=e.suite_sha256 or None,
        )
        rec["kwargs"] = self.plan.kwargs[m.label]
        if self.plan.code[m.label]:
            rec["code_sha256"] = self.plan.code[m.label]
        self.writer.append(rec)
        counts = self.counts
        counts[res["status"]] += 1
        self.bar.update(1)
        if counts["error"] or counts["timeout"]:
            self.bar.set_postfix(error=counts["error"], timeout=counts["timeout"], refresh=False)

    def close(self) -> None:
        """Close the records file and the progress bar."""
        self.writer.close()
        self.bar.close()

    def summary(self, wall_time: float) -> RunSummary:
        """The run's :class:`RunSummary` (the records written by this call, by status)."""
        plan = self.plan
        return RunSummary(
            path=plan.path,
            total=plan.total,
            skipped=plan.total - len(plan.todo),
            ok=self.counts["ok"],
            error=self.counts["error"],
            timeout=self.counts["timeout"],
            wall_time=wall_time,
        )


def _execute(
    plan: _Plan,
    episode_fn: EpisodeFn | str,
    record: _Recorder,
    *,
    executor: cf.Executor | None,
    workers: int,
    start_method: str,
    kill_grace_s: float = GRACE_S,
) -> None:
    """Run the plan's pairs on the given executor; else in-process (one worker, built-in
    methods only) or on an :class:`~leaderboard.pool.EpisodePool` (which kills an episode
    past its budget and whose workers die with this process). Record each result; close
    ``record`` in the end."""
    try:
        if executor is not None:
            _run_pooled(executor, episode_fn, plan, record)
        elif workers == 1 and all(_built_in(m) for m, _ in plan.todo):
            for m, e in plan.todo:
                record(m, e, run_one(episode_fn, plan.wmethods[m.label], e))
        elif plan.todo:
            by_label = {m.label: m for m, _ in plan.todo}
            jobs = [
                ((m.label, e), e.time_budget_s, run_one, (episode_fn, plan.wmethods[m.label], e))
                for m, e in plan.todo
            ]
            with EpisodePool(
                int(workers), start_method=start_method, grace_s=kill_grace_s, versions=_versions()
            ) as pool:
                pool.run(jobs, lambda key, res: record(by_label[key[0]], key[1], res))
    finally:
        record.close()


def _built_in(method: MethodSpec) -> bool:
    """Whether a method is the package's own code (the ``nav`` policy with a built-in or no
    estimator), which may run in the runner's process; anything else (a module or file
    plug-in, a saved model) runs behind a process boundary."""
    from estimators.base import ESTIMATORS

    return method.policy == "nav" and (
        method.estimator in ESTIMATORS or method.estimator in ("", "oracle")
    )


def _run_pooled(
    executor: cf.Executor, episode_fn: EpisodeFn | str, plan: _Plan, record: _Recorder
) -> None:
    """Submit every pair of the plan to ``executor`` and record the results as they finish.

    A result that fails in transit (e.g. a pickling error) becomes an ``error`` record; on
    any exception the pending futures are cancelled.

    Raises
    ------
    RuntimeError
        If the pool breaks (a worker died).
    """
    futures = {
        executor.submit(run_one, episode_fn, plan.wmethods[m.label], e): (m, e)
        for m, e in plan.todo
    }
    try:
        for fut in cf.as_completed(futures):
            m, e = futures[fut]
            try:
                res = fut.result()
            except cf.BrokenExecutor as exc:
                raise RuntimeError(
                    f"the worker pool broke ({exc}); {sum(record.counts.values())} records were "
                    f"written to {plan.path}; rerun the same command to resume"
                ) from exc
            except Exception as exc:  # e.g. a pickling error in transit
                res = {
                    "status": "error",
                    "message": f"worker failed: {_describe(exc)}",
                    "metrics": {},
                    "wall_time": 0.0,
                    "versions": _versions(),
                }
            record(m, e, res)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise


def run_suite(
    suite: Suite | str,
    methods: Iterable[MethodSpec],
    episode_fn: EpisodeFn | str,
    *,
    out_dir: str | os.PathLike[str],
    split: str = "dev",
    entropy: int | str | None = None,
    quick: bool = False,
    executor: cf.Executor | None = None,
    workers: int = 1,
    retry_errors: bool = False,
    progress: bool = True,
    start_method: str = "spawn",
    fsync: bool = True,
    kill_grace_s: float = GRACE_S,
    cells: Mapping[str, Any] | None = None,
) -> RunSummary:
    """Run every method on every episode of a suite and append one record per pair.

    Parameters
    ----------
    suite : Suite or str
        A loaded suite, or a name / TOML path for :func:`leaderboard.suites.load_suite`.
    methods : iterable of MethodSpec
        The methods; labels must be unique. The suite's reference method runs the
        reference episodes on its own.
    episode_fn : callable or str
        ``episode_fn(method, episode) -> metrics dict``, picklable top-level (or its
        ``"module:function"`` spec).
    out_dir : path-like
        Records go to ``OUT_DIR/SUITE-SPLIT.jsonl`` (the quick subset under the same name).
    split : {"dev", "test"}
    entropy : int or str, optional
        Required for the ``test`` split (see :mod:`leaderboard.suites`).
    quick : bool
        Run the suite's ``[quick]`` subset of its episodes (when ``suite`` is a name).
    executor, workers, start_method : concurrent.futures.Executor or None, int, str
        Any executor (e.g. ``distributed.Client(...).get_executor(pure=False)``; not shut
        down here; its time budgets are advisory). Default: in-process for ``workers == 1``
        when every method is built in, else an :class:`~leaderboard.pool.EpisodePool` of
        ``workers`` processes with the ``multiprocessing`` context ``start_method``
        (``spawn``: workers import everything afresh, safe with threads in the parent).
    kill_grace_s : float
        The pool kills a worker this long after its episode's budget ran out.
    retry_errors : bool
        Run again pairs whose latest record is an ``error`` or ``timeout``.
    progress, fsync : bool
        Show a tqdm bar (episodes done, ETA) on stderr; ``fsync`` after each record.
    cells : mapping, optional
        Only the episodes whose cell has these values (compared as text), e.g.
        ``{"n_parts": 2}``; their records are the full run's.

    Returns
    -------
    RunSummary

    Raises
    ------
    ValueError
        Duplicate labels, records in ``out_dir`` of another suite or another method of the
        same label, a third-party spec that cannot be imported, or a ``cells`` key or value
        that no cell has.
    RuntimeError
        If the worker pool breaks (a worker died); rerun to resume.
    """
    t_start = time.perf_counter()
    suite, methods, checked = _prepare(suite, methods, quick=quick, workers=workers)
    plan = _plan(suite, methods, checked, out_dir, split, entropy, retry_errors, cells)
    record = _Recorder(plan, f"{suite.run_name}/{split}", progress=progress, fsync=fsync)
    _execute(
        plan,
        episode_fn,
        record,
        executor=executor,
        workers=workers,
        start_method=start_method,
        kill_grace_s=kill_grace_s,
    )
    return record.summary(time.perf_counter() - t_start)
