"""Why placements fail: per-release and per-approach diagnostics of the analytic controller.

Runs ``--episodes`` episodes of ``nav(ESTIMATOR)`` (p = ``--parts``, medium difficulty,
``--noise``; env seeds ``--first`` … ``--first + episodes − 1``, small integers, never the
suites' seeds) and prints, from the truth recorded beside the controller's events:

* the outcome counts and the releases per episode;
* the share of releases that land the part within ``goal_tol`` of its goal (the "hit
  rate"), by the number of steps the part was carried, with the carried part's belief sd at
  the grasp and at the release;
* how far the target part truly moved between its selection and the grasp (the robot's
  approach pushing it), and its belief sd at both moments;
* what became of the hits: bumped out of tolerance later (and by whom: the robot or another
  part, by the nearest body the step before), re-taken while in tolerance, or kept.

Controller keywords go in ``--controller`` as JSON (e.g. ``'{"grasp_gap": 0.9}'``).

Examples
--------
::

    python benchmarks/diag_placement.py --noise medium --estimator kalman --episodes 12
    python benchmarks/diag_placement.py --noise medium --estimator oracle --episodes 4
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def _episode(args: tuple[int, int, str, str, dict[str, Any]]) -> dict[str, Any]:
    from baselines.nav import NavigationController
    from estimators.base import make_estimator
    from leaderboard.episode import run_episode
    from leaderboard.methods import OracleEstimator
    from parts_env.env import PartsRearrangeEnv

    seed, n_parts, noise, name, kwargs = args
    env = PartsRearrangeEnv(n_parts=n_parts, difficulty="medium", noise=noise)
    if name == "oracle":
        est: Any = OracleEstimator(env)
    else:
        est = make_estimator(name, **({"n_particles": 100} if "pf" in name else {}))
    ctrl = NavigationController(**kwargs)
    log: list[tuple[int, str, int, float]] = []
    last: dict[str, Any] = {}
    act, event = ctrl.act, ctrl._event

    def spy_act(estimate: Any, obs: Any) -> Any:
        last["est"] = estimate
        return act(estimate, obs)

    def spy_event(kind: str, part: int) -> None:
        event(kind, part)
        if kind in ("select", "grasp", "release") and part >= 0:
            cov = last["est"].parts_cov[part]
            log.append((ctrl._step, kind, part, float(np.sqrt(np.trace(cov) / 2.0))))

    ctrl.act = spy_act  # type: ignore[method-assign]
    ctrl._event = spy_event  # type: ignore[method-assign]
    res = run_episode(env, ctrl, est, seed=seed, estimator_rng=np.random.default_rng(seed))
    task = env.task
    return {
        "outcome": res.outcome,
        "log": log,
        "parts": res.parts,
        "robot": res.robot[:, :2],
        "goals": task.goals_array,
        "radii": np.asarray(task.radii),
        "robot_radius": float(task.robot_radius),
        "tol": float(task.goal_tol),
    }


def _report(runs: list[dict[str, Any]]) -> None:
    releases: list[tuple[int, bool, float, float]] = []  # carried steps, hit, sd grasp, sd rel
    approach: list[tuple[float, float, float]] = []  # sd select, sd grasp, true displacement
    fate: Counter[str] = Counter()
    for r in runs:
        parts, goals, tol = r["parts"], r["goals"], r["tol"]
        sel: dict[int, tuple[int, float]] = {}
        grasp: dict[int, tuple[int, float]] = {}
        for n, (k, kind, i, sd) in enumerate(r["log"]):
            if kind == "select":
                sel[i] = (k, sd)
            elif kind == "grasp":
                grasp[i] = (k, sd)
                if i in sel:
                    k0, sd0 = sel[i]
                    approach.append((sd0, sd, float(np.hypot(*(parts[k, i] - parts[k0, i])))))
            else:
                hit = bool(np.hypot(*(parts[k, i] - goals[i])) < tol)
                g = grasp.get(i, (k, float("nan")))
                releases.append((k - g[0], hit, g[1], sd))
                if hit:
                    later = [e for e in r["log"][n + 1 :] if e[2] == i and e[1] == "grasp"]
                    end = later[0][0] if later else len(parts) - 1
                    out = np.flatnonzero(np.hypot(*(parts[k : end + 1, i] - goals[i]).T) >= tol)
                    if out.size:
                        ko = k + int(out[0])
                        robot_gap = (
                            np.hypot(*(r["robot"][ko - 1] - parts[ko - 1, i]))
                            - r["robot_radius"]
                            - r["radii"][i]
                        )
                        part_gap = min(
                            np.hypot(*(parts[ko - 1, j] - parts[ko - 1, i]))
                            - r["radii"][i]
                            - r["radii"][j]
                            for j in range(len(goals))
                            if j != i
                        )
                        fate[
                            "bumped out by the robot" if robot_gap < part_gap else "by a part"
                        ] += 1
                    elif later:
                        fate["re-taken in tolerance"] += 1
                    else:
                        fate["kept"] += 1
    print("outcomes:", dict(Counter(r["outcome"] for r in runs)))
    rel = np.array(releases, dtype=float).reshape(-1, 4)
    print(f"releases: {len(rel)} ({len(rel) / max(len(runs), 1):.1f} per episode), "
          f"hit rate {np.mean(rel[:, 1]) if len(rel) else float('nan'):.3f}")  # fmt: skip
    for lo, hi in ((0, 2), (2, 5), (5, 20), (20, 10**9)):
        m = (rel[:, 0] >= lo) & (rel[:, 0] < hi)
        if m.any():
            print(
                f"  carried {lo}-{hi if hi < 10**9 else '…'} steps: n={int(m.sum())} "
                f"hit={np.mean(rel[m, 1]):.2f} sd at grasp={np.nanmedian(rel[m, 2]):.2f} "
                f"sd at release={np.median(rel[m, 3]):.2f}"
            )
    if approach:
        a = np.array(approach)
        print(
            f"approaches: {len(a)}; belief sd at selection {np.median(a[:, 0]):.2f}, at grasp "
            f"{np.median(a[:, 1]):.2f}; the part truly moved {np.median(a[:, 2]):.2f} (median), "
            f"more than 0.05 in {np.mean(a[:, 2] > 0.05):.0%}"
        )
    print("fate of the hits:", dict(fate))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=6)
    ap.add_argument("--noise", default="medium")
    ap.add_argument("--estimator", default="kalman")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--first", type=int, default=1, help="first env seed")
    ap.add_argument("--controller", default="{}", help="NavigationController keywords (JSON)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    kwargs = json.loads(args.controller)
    jobs = [
        (s, args.parts, args.noise, args.estimator, kwargs)
        for s in range(args.first, args.first + args.episodes)
    ]
    with ProcessPoolExecutor(args.workers) as ex:
        runs = list(ex.map(_episode, jobs))
    _report(runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
