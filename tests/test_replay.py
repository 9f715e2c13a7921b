"""No estimator is handed anything computed from the truth, in any suite (issue 10, item 2).

For every committed suite, the first episode of its quick subset is run through the
harness's own episode function (``leaderboard.evaluate:evaluate_episode``, which hands eq. 9
suites to :mod:`leaderboard.eq9`) for the methods the repository runs on that suite
(:mod:`leaderboard.reproduce`, ``benchmarks/regenerate.py``; the truth-fed ``oracle``
reference and the policies other than ``nav`` left out), with the method's estimator
wrapped in a :class:`Recorder` that keeps every input it is handed: the observations and
the generator's state at ``reset``, the action and observation of every ``step``, and each
call of the bound closed-loop map (its poses and what it returned).

The readings alone are then replayed into a *fresh* estimator (same name and keywords, its
generator from the same seed stream) driven by a *fresh* ``nav`` policy (the suite's policy
defaults): the policy acts on the fresh estimate, its action goes to the fresh estimator
(``None`` where the suite withholds the command), and the fresh estimator's closed-loop map
is bound to the fresh policy. Every recorded input must come back bit for bit: whatever an
estimator receives is then a function of the readings, the task and its own seed only.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

import leaderboard.eq9 as eq9
import leaderboard.evaluate as evaluate
from estimators.base import Estimate
from leaderboard.records import MethodSpec
from leaderboard.reproduce import CRLB_METHODS, PAPER_METHODS, WITHHELD_METHODS
from leaderboard.suites import EpisodeSpec, list_suites, load_suite
from parts_env.task import Task

ROOT = Path(__file__).resolve().parents[1]
#: Steps recorded per run: into the move phase of the eq. 9 episodes, where a plan run on the
#: truth first parts from the belief's (a grip-only step, the grasp distance), and of most
#: environment episodes; short enough to keep the file at ~15 s on one core.
MAX_STEPS = 250

Obs = dict[str, NDArray[Any]]
#: The harness's estimator builder (the tests below replace the module attribute).
BUILD_ESTIMATOR = evaluate.build_estimator


def _regenerate() -> ModuleType:
    """``benchmarks/regenerate.py`` (a script, not a package) as a module."""
    spec = importlib.util.spec_from_file_location(
        "_regenerate", ROOT / "benchmarks" / "regenerate.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _suite_methods() -> dict[str, tuple[MethodSpec, ...]]:
    """Every committed suite and the methods the repository runs on it."""
    reg = _regenerate()
    rl_nav = tuple(m for m in reg._rl_methods() if m.policy == "nav")
    return {
        "paper-v3": (*PAPER_METHODS, *reg.PAPER_EXTRA),
        "crlb-v3": CRLB_METHODS,
        "withheld-v2": WITHHELD_METHODS,
        "filters-v3": reg.FILTERS,
        "robust-v3": reg.ROBUST,
        "loop-v2": reg.LOOP,
        "rl-v1": rl_nav,
        "rl-v2": reg.RL2,
    }


SUITE_METHODS = _suite_methods()
CASES = [
    pytest.param(suite, m, id=f"{suite}:{m.label}")
    for suite, methods in SUITE_METHODS.items()
    for m in methods
    if m.estimator != "oracle" and m.policy == "nav"
]


class _Capped(Exception):
    """Raised by a :class:`Recorder` once it has recorded its ``cap`` steps."""


def _copy_obs(obs: Obs) -> Obs:
    return {k: np.array(v, copy=True) for k, v in obs.items()}


@dataclass
class Inputs:
    """Everything an estimator was handed in one episode.

    Attributes
    ----------
    reset_obs : dict of ndarray
        The observation given to ``reset``.
    rng_state : dict
        ``rng.bit_generator.state`` of the generator given to ``reset``, before any draw.
    steps : list of (action, obs)
        ``step(action, obs)`` calls in order: the action ``(4,)`` (or None) and the obs.
    maps : list of (poses, out)
        Calls of the bound closed-loop map: its input ``(M, 3)`` and what it returned.
    """

    reset_obs: Obs | None = None
    rng_state: dict[str, Any] | None = None
    steps: list[tuple[NDArray[Any] | None, Obs]] = field(default_factory=list)
    maps: list[tuple[NDArray[Any], NDArray[Any]]] = field(default_factory=list)


class Recorder:
    """An estimator that records its inputs (:class:`Inputs`) and delegates to ``inner``.

    Parameters
    ----------
    inner : Estimator
        The real estimator.
    cap : int, optional
        Raise :class:`_Capped` after this many steps (ends a long episode early).
    """

    def __init__(self, inner: Any, cap: int | None = None) -> None:
        self.inner = inner
        self.cap = cap
        self.inputs = Inputs()
        self.task: Task | None = None
        if hasattr(inner, "motion"):
            self.motion = inner.motion

    def bind_closed_loop(self, fn: Callable[[NDArray[np.float64]], NDArray[np.float64]]) -> None:
        def recorded(poses: NDArray[np.float64]) -> NDArray[np.float64]:
            before = np.array(poses, copy=True)
            out = fn(poses)
            self.inputs.maps.append((before, np.array(out, copy=True)))
            return out

        self.inner.bind_closed_loop(recorded)

    def reset(self, obs: Obs, task: Task, *, rng: np.random.Generator) -> Estimate:
        self.inputs.reset_obs = _copy_obs(obs)
        self.inputs.rng_state = rng.bit_generator.state
        self.task = task
        return self.inner.reset(obs, task, rng=rng)

    def step(self, action: NDArray[np.floating] | None, obs: Obs) -> Estimate:
        a = None if action is None else np.array(action, copy=True)
        self.inputs.steps.append((a, _copy_obs(obs)))
        est = self.inner.step(action, obs)
        if self.cap is not None and len(self.inputs.steps) >= self.cap:
            raise _Capped
        return est


def _record(method: MethodSpec, episode: EpisodeSpec, monkeypatch: pytest.MonkeyPatch) -> Recorder:
    """Run ``method`` on ``episode`` through the harness's episode function, recording."""
    built: list[Recorder] = []

    def build(*args: Any, **kwargs: Any) -> Recorder:
        built.append(Recorder(BUILD_ESTIMATOR(*args, **kwargs), cap=MAX_STEPS))
        return built[-1]

    monkeypatch.setattr(evaluate, "build_estimator", build)
    monkeypatch.setattr(eq9, "build_estimator", build)
    try:
        evaluate.evaluate_episode(method, episode)
    except _Capped:
        pass
    assert len(built) == 1, f"the harness built {len(built)} estimators, expected 1"
    return built[0]


def _replay(method: MethodSpec, episode: EpisodeSpec, rec: Recorder) -> Recorder:
    """Feed the recorded readings alone into a fresh estimator and a fresh ``nav`` policy."""
    assert rec.inputs.reset_obs is not None and rec.task is not None
    fresh = Recorder(
        BUILD_ESTIMATOR(
            method.estimator,
            dict(method.estimator_kwargs),
            None,
            defaults=episode.estimator_defaults,
        )
    )
    policy = evaluate.build_policy(
        "nav", dict(method.policy_kwargs), defaults=episode.policy_defaults
    )
    obs = rec.inputs.reset_obs
    est = fresh.reset(obs, rec.task, rng=episode.rng("estimator"))
    if getattr(fresh, "motion", None) == "closed-loop":
        fresh.bind_closed_loop(policy.closed_loop_map)
    policy.reset(obs, rec.task)
    for _, next_obs in rec.inputs.steps:
        action = policy.act(est, obs)
        if episode.truth == "env" and policy.done:
            break  # the harness stops here: the recording must end here too
        est = fresh.step(None if episode.command == "withheld" else action, next_obs)
        obs = next_obs
    return fresh


def _assert_same(a: Any, b: Any, what: str) -> None:
    if a is None or b is None:
        assert a is None and b is None, f"{what}: {a!r} != {b!r}"
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype, f"{what}: dtype {a.dtype} != {b.dtype}"
    assert np.array_equal(a, b), f"{what}: differs; max |Δ| = {np.max(np.abs(a - b))}"


def _assert_same_obs(a: Obs, b: Obs, what: str) -> None:
    assert sorted(a) == sorted(b), f"{what}: keys {sorted(a)} != {sorted(b)}"
    for key in a:
        _assert_same(a[key], b[key], f"{what}[{key!r}]")


def test_every_suite_is_covered() -> None:
    assert sorted(SUITE_METHODS) == list_suites(), (
        "a committed suite has no methods in this test: add it to _suite_methods"
    )
    covered = {p.values[0] for p in CASES}
    assert covered == set(list_suites()), f"suites without a replayed method: {covered}"


@pytest.mark.parametrize(("suite", "method"), CASES)
def test_replaying_the_readings_reproduces_every_estimator_input(
    suite: str, method: MethodSpec, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)  # regenerate's example estimator is a path from the root
    episode = load_suite(suite, quick=True).episodes()[0]
    rec = _record(method, episode, monkeypatch)
    got = _replay(method, episode, rec)
    want, have = rec.inputs, got.inputs
    assert want.reset_obs is not None and have.reset_obs is not None
    assert want.rng_state == have.rng_state, "the estimator's generator is not its seed stream"
    assert len(want.steps) > 20
    assert len(have.steps) == len(want.steps), "the replayed policy stopped elsewhere"
    _assert_same_obs(want.reset_obs, have.reset_obs, "reset obs")
    for k, ((a0, o0), (a1, o1)) in enumerate(zip(want.steps, have.steps, strict=True), 1):
        _assert_same(a0, a1, f"step {k} action")
        _assert_same_obs(o0, o1, f"step {k} obs")
    if getattr(rec, "motion", None) == "closed-loop":
        assert want.maps, "a closed-loop estimator never called its map"
    assert len(have.maps) == len(want.maps)
    for k, ((p0, f0), (p1, f1)) in enumerate(zip(want.maps, have.maps, strict=True), 1):
        _assert_same(p0, p1, f"map call {k} poses")
        _assert_same(f0, f1, f"map call {k} output")
