"""Third-party estimators and policies behind a process boundary.

A plug-in (``module:Class`` or ``path/to/file.py:Class``) that ran in the episode's process
could reach the truth: ``gc.get_objects()`` finds the env, ``sys._getframe().f_back`` walks
to ``run_episode``'s locals, and its import-time code could patch the simulator. So the
harness never imports a plug-in into the process that holds the env. :func:`remote` starts
(once per worker process and plug-in) a *server* process that imports the plug-in, builds a
fresh instance per episode and answers its calls over a pipe; the episode's process holds
only a proxy (:class:`RemoteEstimator`, :class:`RemotePolicy`). What crosses the pipe is what
the protocol hands a plug-in (observations, actions, the task, its random generator) and
what it returns (an :class:`~estimators.base.Estimate`, an action, ``done`` / ``gave_up``);
the harness validates the estimate as it would an in-process one.

The server dies with the process that started it (:func:`leaderboard.pool.die_with_parent`),
and a call that fails on the way (the episode's time budget ran out mid-call, the server
died) retires it, so a later episode never reads a stale reply. An exception raised by the
plug-in comes back as the same exception type with the server-side traceback's last line.
Cost per step: one pipe round trip for the estimator and one for the policy (see
``benchmarks/bench_isolation.py``).
"""

from __future__ import annotations

import builtins
import contextlib
import multiprocessing
import multiprocessing.connection as mpc
import os
import signal
import traceback
from typing import Any

from leaderboard.factory import builder
from leaderboard.pool import die_with_parent

__all__ = [
    "RemoteEstimator",
    "RemotePolicy",
    "close_servers",
    "is_plugin",
    "is_remote",
    "remote",
]

#: Seconds a server may take to start and import the plug-in.
START_TIMEOUT_S = 120.0


def is_plugin(spec: str) -> bool:
    """Whether a method's estimator or policy spec names third-party code (``module:Class``
    or ``path/to/file.py:Class``); built-in names and saved SB3 models (``.zip``, loaded by
    the package's own loader) are not."""
    return ":" in spec and not spec.endswith(".zip")


def _call(obj: Any, kind: str, name: str, args: tuple[Any, ...]) -> Any:
    """One protocol call on the plug-in, with what the proxy needs back."""
    if name == "reset" and kind == "estimator":
        obs, task, rng = args
        return obj.reset(obs, task, rng=rng)
    if name == "act":
        action = obj.act(*args)
        return action, bool(getattr(obj, "done", False)), bool(getattr(obj, "gave_up", False))
    return getattr(obj, name)(*args)


def _serve(conn: mpc.Connection, parent: int, kind: str, spec: str) -> None:
    """The server's loop: ``("build", kwargs, defaults)`` makes a fresh instance; other
    requests are ``(name, args)`` calls on it. Replies are ``("ok", value)`` or
    ``("raise", type name, message)``."""
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    obj: Any = None
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            if request[0] == "build":
                obj = builder(kind, spec, request[1], request[2])[0]()
                reply: tuple[Any, ...] = ("ok", {"motion": getattr(obj, "motion", None)})
            else:
                reply = ("ok", _call(obj, kind, request[0], request[1]))
        except Exception as exc:
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno})" if tb else ""
            reply = ("raise", type(exc).__name__, f"{exc}{where}")
        try:
            conn.send(reply)
        except Exception as exc:  # an unpicklable return value
            conn.send(("raise", "TypeError", f"the plug-in returned an unpicklable value: {exc}"))


class _Server:
    """One server process and the parent's end of its pipe."""

    def __init__(self, kind: str, spec: str) -> None:
        ctx: Any = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_serve, args=(child, os.getpid(), kind, spec), daemon=True, name="plugin"
        )
        self.process.start()
        child.close()

    def request(self, *message: Any, timeout: float | None = None) -> Any:
        """Send one request and return the reply's value (re-raising a plug-in's error)."""
        self.conn.send(message)
        if timeout is not None and not self.conn.poll(timeout):
            raise TimeoutError(f"the plug-in server did not answer within {timeout:g} s")
        reply = self.conn.recv()
        if reply[0] == "ok":
            return reply[1]
        exc_type = getattr(builtins, reply[1], None)
        text = str(reply[2])
        if not (isinstance(exc_type, type) and issubclass(exc_type, Exception)):
            exc_type, text = RuntimeError, f"{reply[1]}: {text}"
        exc = exc_type(text)
        exc.from_plugin = True  # type: ignore[attr-defined]  # the server is in step: keep it
        raise exc

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.send(None)
        self.process.join(timeout=2.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=2.0)
        self.conn.close()


_SERVERS: dict[tuple[str, str], _Server] = {}


def close_servers() -> None:
    """Stop every plug-in server of this process."""
    while _SERVERS:
        _SERVERS.popitem()[1].close()


class _Proxy:
    """Forwards protocol calls to a plug-in server; a call that fails on the way retires
    the server (the next episode starts a fresh one)."""

    def __init__(self, key: tuple[str, str], server: _Server, info: dict[str, Any]) -> None:
        self._key, self._server = key, server
        self.motion = info.get("motion")

    def _request(self, name: str, *args: Any) -> Any:
        try:
            return self._server.request(name, args)
        except BaseException as exc:
            if not getattr(exc, "from_plugin", False):  # a broken pipe, a timeout mid-call
                self._retire()
            raise

    def _retire(self) -> None:
        if _SERVERS.get(self._key) is self._server:
            del _SERVERS[self._key]
        self._server.process.kill()
        self._server.close()


class RemoteEstimator(_Proxy):
    """An estimator plug-in running in its server process (the estimator protocol)."""

    def reset(self, obs: Any, task: Any, *, rng: Any) -> Any:
        """Forward ``reset(obs, task, rng=rng)``; the generator travels by value."""
        return self._request("reset", obs, task, rng)

    def step(self, action: Any, obs: Any) -> Any:
        """Forward ``step(action, obs)``."""
        return self._request("step", action, obs)

    def bind_closed_loop(self, fn: Any) -> None:
        """The controller's map cannot cross the process boundary."""
        raise ValueError(
            "a third-party estimator with motion='closed-loop' cannot be bound to the "
            "controller's closed-loop map across the process boundary; use motion="
            "'control-input', or run the built-in particle filters for the closed-loop model"
        )


class RemotePolicy(_Proxy):
    """A policy plug-in running in its server process (the policy protocol); ``done`` and
    ``gave_up`` are the plug-in's, read after each ``act``."""

    done = False
    gave_up = False

    def reset(self, obs: Any, task: Any) -> None:
        """Forward ``reset(obs, task)``."""
        self.done = self.gave_up = False
        self._request("reset", obs, task)

    def act(self, estimate: Any, obs: Any) -> Any:
        """Forward ``act(estimate, obs)``."""
        action, self.done, self.gave_up = self._request("act", estimate, obs)
        return action


def is_remote(obj: Any) -> bool:
    """Whether ``obj`` is a proxy of a plug-in running in its own process."""
    return isinstance(obj, _Proxy)


def remote(
    kind: str, spec: str, kwargs: dict[str, Any], defaults: dict[str, Any] | None
) -> RemoteEstimator | RemotePolicy:
    """A fresh instance of plug-in ``spec`` (``kind`` ``"estimator"`` or ``"policy"``),
    built in its server process (started on first use) with the method's ``kwargs`` and
    the suite's ``defaults`` (passed where the class accepts them, as in-process)."""
    if kind not in ("estimator", "policy"):
        raise ValueError(f"kind must be 'estimator' or 'policy', got {kind!r}")
    key = (kind, spec)
    server = _SERVERS.get(key)
    if server is None or not server.process.is_alive():
        server = _SERVERS[key] = _Server(kind, spec)
    try:
        info = server.request("build", dict(kwargs), dict(defaults or {}), timeout=START_TIMEOUT_S)
    except BaseException as exc:
        if not getattr(exc, "from_plugin", False):
            del _SERVERS[key]
            server.process.kill()
            server.close()
        raise
    cls = RemoteEstimator if kind == "estimator" else RemotePolicy
    return cls(key, server, info)
