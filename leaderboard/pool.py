"""Worker processes that run episodes under a hard time limit and die with their parent.

:class:`EpisodePool` is the runner's own pool (``run_suite`` without an ``executor``). Each
worker runs one episode at a time through :func:`leaderboard.runner.run_one`, which already
turns an over-budget episode into a ``timeout`` with an in-process ``SIGALRM``. That alarm is
advisory: code in the worker can catch the exception or disarm the timer. The pool does not
rely on it. The parent knows when each episode started, and a worker still busy
``grace_s`` after its episode's budget is killed (``SIGKILL``); the episode gets a
``timeout`` record and a fresh worker takes its place. A worker that dies on its own (a
crash in C code, the OOM killer) gives an ``error`` record and is replaced too.

Workers die with their parent: on Linux each asks the kernel for ``SIGKILL`` when its parent
exits (``prctl(PR_SET_PDEATHSIG)``), and everywhere a watchdog thread exits the worker once
its parent process is gone. A parent killed with ``SIGKILL`` leaves no worker behind
(``tests/test_runner.py``).
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import multiprocessing.connection as mpc
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

__all__ = ["GRACE_S", "EpisodePool", "die_with_parent"]

#: Seconds past an episode's budget before its worker is killed (the in-process alarm gets
#: this long to end the episode cleanly first).
GRACE_S = 5.0
#: How often (s) the parent checks deadlines and a worker's watchdog checks its parent.
POLL_S = 0.2
#: A worker's message that it has begun its job (its deadline counts from here).
STARTED = "started"
#: Seconds a worker may take to start up (import the package) before its first job begins.
START_S = 120.0

#: ``(key, budget_s, fn, args)``: ``fn(*args)`` runs in a worker (``fn`` a picklable
#: top-level function that never raises, e.g. :func:`leaderboard.runner.run_one`)
Job = tuple[Any, float, Callable[..., Any], tuple[Any, ...]]
Result = dict[str, Any]


def die_with_parent(parent: int) -> None:
    """Make this process exit when ``parent`` does (PDEATHSIG on Linux, plus a watchdog)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(POLL_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _worker_main(conn: mpc.Connection, parent: int) -> None:
    """A worker's loop: receive ``(fn, args)``, say ``STARTED``, send ``fn(*args)`` back;
    exit on ``None`` or when the parent's end of the pipe closes. (The job's clock starts
    at ``STARTED``: a fresh worker's own start-up, seconds on a loaded machine, is not the
    episode's.)"""
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C stops
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        fn, args = job
        conn.send(STARTED)
        try:
            res = fn(*args)
        except Exception as exc:  # fn should not raise; if it does, say so
            res = _failure("error", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(res)
        except Exception as exc:  # an unpicklable result: report it instead
            conn.send(_failure("error", f"the result could not be sent back: {exc!r}"))


def _failure(status: str, message: str) -> Result:
    return {"status": status, "message": message, "metrics": {}, "wall_time": 0.0}


@dataclass
class _Worker:
    process: Any
    conn: mpc.Connection
    key: Any = None
    budget: float = 0.0
    started: float = 0.0
    limit: float = 0.0


class EpisodePool:
    """``workers`` processes that run episodes, each killed past its budget plus a grace.

    Parameters
    ----------
    workers : int
        Number of worker processes (>= 1).
    start_method : str
        The ``multiprocessing`` start method (``spawn``: workers import everything afresh).
    grace_s : float
        Seconds past an episode's ``time_budget_s`` before its worker is killed.
    versions : dict
        The ``versions`` entry of the records the pool makes itself (timeouts of killed
        workers, deaths).

    Examples
    --------
    ``with EpisodePool(2) as pool: pool.run(jobs, on_result)`` where each job is
    ``(key, budget_s, run_one, (episode_fn, method, episode))`` and ``on_result(key,
    result)`` is called in the parent as results arrive.
    """

    def __init__(
        self,
        workers: int,
        *,
        start_method: str = "spawn",
        grace_s: float = GRACE_S,
        versions: dict[str, Any] | None = None,
    ) -> None:
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {workers!r}")
        if not grace_s >= 0:
            raise ValueError(f"grace_s must be >= 0, got {grace_s!r}")
        self._ctx: Any = multiprocessing.get_context(start_method)
        self._n = int(workers)
        self.grace_s = float(grace_s)
        self._versions = dict(versions or {})
        self._workers: list[_Worker] = []

    def __enter__(self) -> EpisodePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _spawn(self) -> _Worker:
        parent_end, child_end = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            # not daemonic: a worker starts its plug-ins' servers (leaderboard.isolation)
            target=_worker_main,
            args=(child_end, os.getpid()),
            daemon=False,
            name="episode-worker",
        )
        proc.start()
        child_end.close()
        worker = _Worker(proc, parent_end)
        self._workers.append(worker)
        return worker

    def _retire(self, worker: _Worker, *, kill: bool) -> None:
        if kill and worker.process.is_alive():
            worker.process.kill()
        worker.process.join(timeout=5.0)
        worker.conn.close()
        self._workers.remove(worker)

    def pids(self) -> list[int]:
        """The live workers' process ids."""
        return [w.process.pid for w in self._workers if w.process.is_alive()]

    def run(self, jobs: Iterable[Job], on_result: Callable[[Any, Result], None]) -> None:
        """Run every job; call ``on_result(key, result)`` in the parent as each finishes.

        ``result`` is what the job's function returned (for the runner,
        :func:`leaderboard.runner.run_one`'s dict), or one the pool makes for a worker it
        killed (``timeout``) or that died (``error``).
        """
        todo = deque(jobs)
        while len(self._workers) < min(self._n, len(todo)):
            self._spawn()
        idle = list(self._workers)
        try:
            while todo or any(w.key is not None for w in self._workers):
                while todo and idle:
                    self._assign(idle.pop(), todo.popleft())
                busy = [w for w in self._workers if w.key is not None]
                ready = mpc.wait([w.conn for w in busy], timeout=POLL_S)
                for w in busy:
                    if w.conn in ready:
                        idle.extend(self._collect(w, on_result, respawn=bool(todo)))
                now = time.monotonic()
                for w in [w for w in self._workers if w.key is not None and now > w.limit]:
                    key, budget = w.key, w.budget
                    self._retire(w, kill=True)
                    on_result(key, self._made(
                        "timeout",
                        f"exceeded the time budget of {budget:g} s and did not stop within "
                        f"{self.grace_s:g} s more; its worker was killed",
                        wall=now - w.started,
                    ))  # fmt: skip
                    if todo:
                        idle.append(self._spawn())
        except BaseException:
            self.close(kill=True)
            raise

    def _assign(self, worker: _Worker, job: Job) -> None:
        key, budget_s, fn, args = job
        worker.conn.send((fn, args))
        worker.key = key
        worker.started = time.monotonic()
        worker.budget = float(budget_s)
        # until the worker says it has started the job, allow for its start-up too
        worker.limit = worker.started + START_S + worker.budget + self.grace_s

    def _collect(
        self, worker: _Worker, on_result: Callable[[Any, Result], None], *, respawn: bool
    ) -> list[_Worker]:
        """Take a finished (or dead) worker's result; return the workers now idle (a dead
        one is replaced when ``respawn``)."""
        key = worker.key
        try:
            res = worker.conn.recv()
            if res == STARTED:
                worker.started = time.monotonic()
                worker.limit = worker.started + worker.budget + self.grace_s
                return []
        except (EOFError, OSError):
            wall = time.monotonic() - worker.started
            self._retire(worker, kill=True)
            code = worker.process.exitcode
            on_result(key, self._made("error", f"the worker died (exit code {code})", wall=wall))
            return [self._spawn()] if respawn else []
        worker.key = None
        on_result(key, res)
        return [worker]

    def _made(self, status: str, message: str, *, wall: float) -> Result:
        return {**_failure(status, message), "wall_time": wall, "versions": self._versions}

    def close(self, *, kill: bool = False) -> None:
        """Stop every worker (ask them to exit; kill those that do not within 5 s)."""
        for w in list(self._workers):
            if not kill and w.key is None:
                with contextlib.suppress(OSError, BrokenPipeError):
                    w.conn.send(None)
        for w in list(self._workers):
            if not kill:
                w.process.join(timeout=5.0)
            self._retire(w, kill=True)
