"""Cost of running a third-party estimator behind the process boundary (leaderboard.isolation).

Runs the same seeded episodes of ``nav(GatedKalman)`` (``docs/examples/gated_kalman.py``, a
third-party Kalman filter) with the plug-in built in-process and in its own server process,
alternating, and prints the per-step wall time of each (median over repeats), their ratio
and difference, and checks that both give the same episode bit for bit. The server's start
(once per worker process) is timed separately.

Example
-------
::

    python benchmarks/bench_isolation.py --parts 6 --steps 400 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

SPEC = os.path.join(os.path.dirname(__file__), "..", "docs", "examples", "gated_kalman.py")


def _episode(isolate: bool, parts: int, steps: int, seed: int) -> tuple[float, int, bytes]:
    from gymnasium.wrappers import TimeLimit

    from baselines.nav import NavigationController
    from leaderboard.episode import run_episode
    from leaderboard.methods import build_estimator
    from parts_env.env import PartsRearrangeEnv

    env = TimeLimit(PartsRearrangeEnv(n_parts=parts, noise="medium"), steps)
    est = build_estimator(f"{os.path.abspath(SPEC)}:GatedKalman", {}, env, isolate=isolate)
    t0 = time.perf_counter()
    res = run_episode(
        env, NavigationController(), est, seed=seed, estimator_rng=np.random.default_rng(seed)
    )
    wall = time.perf_counter() - t0
    assert res.parts_estimates is not None
    return wall, res.steps, res.parts_estimates.tobytes() + res.robot.tobytes()


def main(argv: list[str] | None = None) -> int:
    from leaderboard.isolation import close_servers

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--steps", type=int, default=400, help="env step limit per episode")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    _episode(False, args.parts, 50, 0)  # compiles the law's kernels
    t0 = time.perf_counter()
    _episode(True, args.parts, 2, 0)  # starts the server
    start = time.perf_counter() - t0
    per_step: dict[bool, list[float]] = {False: [], True: []}
    same = True
    for r in range(args.repeats):
        out = {}
        for isolate in (False, True):
            wall, steps, trace = _episode(isolate, args.parts, args.steps, 100 + r)
            per_step[isolate].append(wall / max(steps, 1))
            out[isolate] = trace
        same &= out[False] == out[True]
    close_servers()
    local, remote = np.median(per_step[False]), np.median(per_step[True])
    print(f"p = {args.parts}, medium noise, {args.repeats} episodes of <= {args.steps} steps")
    print("| estimator | µs per closed-loop step (median) |")
    print("|---|---|")
    print(f"| in-process | {1e6 * local:.0f} |")
    print(f"| own process | {1e6 * remote:.0f} |")
    print(
        f"ratio {remote / local:.2f}, {1e6 * (remote - local):+.0f} µs per step; server start "
        f"{start:.2f} s (once per worker); same episodes bit for bit: {same}"
    )
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
