"""Does the closed loop finish? Outcome shares of seeded episodes of the analytic controller.

Runs ``--episodes`` episodes per difficulty of ``nav(ESTIMATOR)`` at ``--parts`` parts and
``--noise``, and prints how they ended (success / the controller's all-placed stop / give-up /
truncation at the env's step limit), the median steps and the collisions per episode. The
episodes' env seeds come from one ``SeedSequence`` whose entropy is fixed below (the SHA-256
of this benchmark's name), never used for tuning; ``--entropy`` draws another set.

Examples
--------
The closed-loop issue's two checks (not CI tests: they take minutes)::

    python benchmarks/bench_loop.py --parts 3 --noise medium --estimator kalman --episodes 200
    python benchmarks/bench_loop.py --parts 6 --noise none --difficulty easy medium hard \\
        --episodes 100
    # with a suite's [policy_defaults] (loop-v2: the closing options, which are the defaults)
    python benchmarks/bench_loop.py --parts 3 --noise medium --estimator kalman --episodes 200 \\
        --policy-of loop-v2
    # the controller with its closing options off (baselines.nav.CLOSING_OFF; docs/DESIGN.md)
    python benchmarks/bench_loop.py --parts 3 --noise medium --estimator kalman --episodes 200 \\
        --controller '{"close_in": false, "straight_reach": 0, "idle": "wait", "max_attempts": 30}'
    # the same without the controller's detour (the seed's escape rule alone; docs/MODEL.md §3.5)
    python benchmarks/bench_loop.py --parts 6 --noise none --difficulty easy medium hard \\
        --episodes 100 --no-detour
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

#: Default root entropy: ``sha256("parts-rearrange/bench_loop")``.
ENTROPY = int.from_bytes(hashlib.sha256(b"parts-rearrange/bench_loop").digest()[:16], "big")
OUTCOMES = ("success", "policy_stop", "give_up", "truncated")


def _episode(args: tuple[int, str, str, str, int, int, str, bool, str]) -> dict[str, Any]:
    from baselines.nav import NavigationController
    from estimators.base import make_estimator
    from leaderboard.episode import run_episode
    from parts_env.env import PartsRearrangeEnv

    n_parts, difficulty, noise, estimator, env_seed, est_seed, placement, detour, extra = args
    env = PartsRearrangeEnv(
        n_parts=n_parts, difficulty=None if n_parts == 1 else difficulty, noise=noise
    )
    kwargs = {"n_particles": 100} if estimator in ("sir-pf", "opt-pf") else {}
    est = make_estimator(estimator, **kwargs)
    kw = {"placement": placement, "detour": detour, **json.loads(extra)}
    policy = NavigationController(**kw)
    res = run_episode(
        env, policy, est, seed=env_seed, estimator_rng=np.random.default_rng(est_seed)
    )
    s = res.summary
    return {
        "difficulty": difficulty,
        "outcome": s["outcome"],
        "steps": s["steps"],
        "collisions": s["collisions"],
        "rmse_parts": s.get("rmse_parts"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=3)
    ap.add_argument("--noise", default="medium")
    ap.add_argument("--difficulty", nargs="+", default=["medium"])
    ap.add_argument("--estimator", default="kalman")
    # None: the --policy-of suite's value, else belief / on (an explicit value always wins)
    ap.add_argument("--placement", default=None, choices=["belief", "literal"])
    ap.add_argument(
        "--detour",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the controller's grid-path detour (docs/MODEL.md §3.5; on by default)",
    )
    ap.add_argument(
        "--controller",
        default="{}",
        help='more NavigationController keywords as JSON, e.g. \'{"idle": "correct"}\'',
    )
    ap.add_argument(
        "--policy-of",
        metavar="SUITE",
        help="start from this suite's [policy_defaults] (e.g. loop-v2); --placement, --detour "
        "and --controller given explicitly win",
    )
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--entropy", type=int, default=ENTROPY)
    args = ap.parse_args(argv)
    from tqdm import tqdm

    base: dict[str, Any] = {"placement": "belief", "detour": True}
    if args.policy_of:
        from leaderboard.suites import load_suite

        base.update(load_suite(args.policy_of).policy_defaults)
    base.update(json.loads(args.controller))
    for name in ("placement", "detour"):
        if getattr(args, name) is None:
            setattr(args, name, base[name])
        base.pop(name)
    args.controller = json.dumps(base, sort_keys=True)

    jobs = []
    for di, diff in enumerate(args.difficulty):
        for i in range(args.episodes):
            ss = np.random.SeedSequence(args.entropy, spawn_key=(di, i))
            env_ss, est_ss = ss.spawn(2)
            jobs.append(
                (
                    args.parts,
                    diff,
                    args.noise,
                    args.estimator,
                    int(env_ss.generate_state(1, np.uint64)[0]),
                    int(est_ss.generate_state(1, np.uint64)[0]),
                    args.placement,
                    args.detour,
                    args.controller,
                )
            )
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(tqdm(pool.map(_episode, jobs, chunksize=2), total=len(jobs), unit="ep"))
    wall = time.perf_counter() - t0
    print(
        f"\nnav({args.estimator}), p = {args.parts}, noise {args.noise}, placement "
        f"{args.placement}, detour {args.detour}, controller {args.controller}, "
        f"{args.episodes} episodes per difficulty, entropy {args.entropy}"
    )
    head = "| difficulty | " + " | ".join(OUTCOMES) + " | median steps | collisions/ep |"
    print(head)
    print("|" + "---|" * (len(OUTCOMES) + 3))
    for diff in args.difficulty:
        sub = [r for r in rows if r["difficulty"] == diff]
        c = Counter(r["outcome"] for r in sub)
        shares = " | ".join(f"{c[o] / len(sub):.1%} ({c[o]})" for o in OUTCOMES)
        steps = float(np.median([r["steps"] for r in sub]))
        coll = float(np.mean([r["collisions"] for r in sub]))
        coll_any = sum(r["collisions"] > 0 for r in sub)
        print(f"| {diff} | {shares} | {steps:.0f} | {coll:.2f} ({coll_any} with any) |")
    print(f"\nwall {wall:.0f} s on {args.workers} workers")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
