"""Cost of one closed-loop step, by component, against a baseline checkout of the project.

Runs ``--episodes`` seeded episodes (env seeds 1 … E, p = ``--parts``, medium difficulty,
``--noise``) of ``nav(ESTIMATOR)`` for each ``--estimators`` entry through
:func:`leaderboard.episode.run_episode`, timing every call of the estimator's ``step``, the
controller's ``act`` and the env's ``step`` in the main thread's CPU time (which the other
loads of a shared machine disturb less than wall time); ``rest`` is the remainder of the
episode's CPU time (the truth recorder's per-step copies, the loop, reset and the summary)
and ``wall`` the episode's wall time, both per step. The episodes run in a worker subprocess
importing this tree and, with ``--baseline-path``, in one importing that tree, alternately
episode by episode (after one untimed warm-up episode per estimator, for numba's caches), so
both see the same machine state; the table shows medians over ``--repeats`` of µs per env
step and the medians of the repeats' new/old ratios. The last column says whether the two
trees' episodes are identical (a SHA-256 over every recorded per-step array: robot, parts,
estimates, covariances, actions).

Example (issue 11's table; the baseline is a checkout of the commit before it, e.g.
``git worktree add /tmp/base <commit>``)::

    python benchmarks/bench_step.py --baseline-path /tmp/base --repeats 5 --episodes 2
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
COMPONENTS = ("estimator", "controller", "env", "rest", "total", "wall")


def _timed(obj: Any, name: str, acc: dict[str, float], key: str) -> None:
    """Replace ``obj.name`` by a wrapper that adds its (main thread CPU) time to ``acc[key]``."""
    fn = getattr(obj, name)
    clock = time.thread_time

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[key] += clock() - t

    setattr(obj, name, wrapper)


def _episode(
    estimator: str, seed: int, n_parts: int, noise: str, acc: dict[str, float] | None
) -> tuple[int, str]:
    """One episode; adds its component times to ``acc``; returns (steps, digest)."""
    from baselines.nav import NavigationController
    from estimators.base import make_estimator
    from leaderboard.episode import run_episode
    from parts_env.env import PartsRearrangeEnv

    env = PartsRearrangeEnv(n_parts=n_parts, difficulty="medium", noise=noise)
    est = make_estimator(estimator, **({"n_particles": 100} if "pf" in estimator else {}))
    ctrl = NavigationController()
    actions: list[Any] = []
    local = dict.fromkeys(COMPONENTS, 0.0)
    _timed(est, "step", local, "estimator")
    _timed(ctrl, "act", local, "controller")
    _timed(env, "step", local, "env")
    step = env.step

    def record_action(action: Any) -> Any:
        actions.append(np.array(action, copy=True))
        return step(action)

    env.step = record_action  # type: ignore[method-assign]
    t, w = time.thread_time(), time.perf_counter()
    res = run_episode(env, ctrl, est, seed=seed, estimator_rng=np.random.default_rng(seed))
    local["total"], local["wall"] = time.thread_time() - t, time.perf_counter() - w
    local["rest"] = local["total"] - local["estimator"] - local["controller"] - local["env"]
    if acc is not None:
        for k, v in local.items():
            acc[k] += v
    h = hashlib.sha256()
    for arr in (res.robot, res.parts, res.estimates, res.parts_estimates, res.robot_covs,
                res.parts_covs, np.array(actions)):  # fmt: skip
        h.update(np.ascontiguousarray(arr).tobytes())
    return res.steps, h.hexdigest()


def _worker(args: argparse.Namespace) -> None:
    """Serve episodes: read ``estimator seed`` lines, answer each with a JSON line of its
    component times (s), steps and digest (after one untimed warm-up per estimator)."""
    warm: set[str] = set()
    for line in sys.stdin:
        name, seed = line.split()
        if name not in warm:
            _episode(name, 10**6, args.parts, args.noise, None)  # numba's caches, first calls
            warm.add(name)
        acc = dict.fromkeys(COMPONENTS, 0.0)
        steps, digest = _episode(name, int(seed), args.parts, args.noise, acc)
        print(json.dumps({"s": acc, "steps": steps, "digest": digest}), flush=True)


class _Tree:
    """A worker subprocess importing the project from ``tree``."""

    def __init__(self, tree: str, args: argparse.Namespace) -> None:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--parts",
               str(args.parts), "--noise", args.noise]  # fmt: skip
        path = os.pathsep.join([tree, os.environ.get("PYTHONPATH", "")])
        self.proc = subprocess.Popen(
            cmd, env=dict(os.environ, PYTHONPATH=path), cwd=tree, text=True,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )  # fmt: skip

    def run(self, name: str, seed: int) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{name} {seed}\n")
        self.proc.stdin.flush()
        return dict(json.loads(self.proc.stdout.readline()))

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait()


def _collect(args: argparse.Namespace) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """Per tree and estimator, one row per repeat: µs/step by component over the seeds,
    and the episodes' digests; the trees alternate episode by episode."""
    trees = {"new": ROOT} | (
        {"old": os.path.abspath(args.baseline_path)} if args.baseline_path else {}
    )
    workers = {k: _Tree(v, args) for k, v in trees.items()}
    rows: dict[str, dict[str, list[dict[str, Any]]]] = {k: {} for k in trees}
    try:
        for r in range(args.repeats):
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for name in args.estimators:
                acc = {k: dict.fromkeys(COMPONENTS, 0.0) for k in trees}
                steps = dict.fromkeys(trees, 0)
                digests: dict[str, list[str]] = {k: [] for k in trees}
                for seed in range(1, args.episodes + 1):
                    for k in order:
                        res = workers[k].run(name, seed)
                        steps[k] += res["steps"]
                        digests[k].append(res["digest"])
                        for c in COMPONENTS:
                            acc[k][c] += res["s"][c]
                for k in trees:
                    us = {c: 1e6 * acc[k][c] / steps[k] for c in COMPONENTS}
                    row = {"us": us, "steps": steps[k], "digests": digests[k]}
                    rows[k].setdefault(name, []).append(row)
            print(f"repeat {r + 1}/{args.repeats} done", file=sys.stderr)
    finally:
        for w in workers.values():
            w.close()
    return rows


def _table(rows: dict[str, dict[str, list[dict[str, Any]]]], args: argparse.Namespace) -> None:
    old = "old" in rows
    print(
        f"\nµs per closed-loop step, median of {args.repeats} repeats; p = {args.parts}, "
        f"noise {args.noise}, env seeds 1..{args.episodes}; new = {ROOT}"
        + (f", old = {args.baseline_path}; ratio = median of the repeats' new/old" if old else "")
    )
    cols = " | ".join(f"{c} new" + (f" | {c} old | ratio" if old else "") for c in COMPONENTS)
    print(f"| estimator | {cols} | steps | identical |")
    print("|---" * (2 + len(COMPONENTS) * (3 if old else 1) + 1) + "|")
    for name in args.estimators:
        new_rows = rows["new"][name]
        cells = []
        for c in COMPONENTS:
            cells.append(f"{statistics.median(r['us'][c] for r in new_rows):.0f}")
            if old:
                old_rows = rows["old"][name]
                cells.append(f"{statistics.median(r['us'][c] for r in old_rows):.0f}")
                ratio = statistics.median(
                    n["us"][c] / o["us"][c] for n, o in zip(new_rows, old_rows, strict=True)
                )
                cells.append(f"{ratio:.2f}")
        same = "-"
        if old:
            pairs = zip(new_rows, rows["old"][name], strict=True)
            same = str(all(n["digests"] == o["digests"] for n, o in pairs)).lower()
        print(f"| {name} | " + " | ".join(cells) + f" | {new_rows[0]['steps']} | {same} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--noise", default="medium")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--estimators", nargs="+", default=["kalman", "opt-pf"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-path", default=None, help="the old tree (e.g. /work/main)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args)
        return 0
    _table(_collect(args), args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
