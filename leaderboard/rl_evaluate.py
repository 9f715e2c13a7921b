"""Evaluate a saved policy with the harness's episode loop on held-out seeds.

:func:`evaluate` runs :func:`leaderboard.episode.run_episode` (truth-scored: success, dry,
kh, collisions) either over the episodes of a suite (the same env seeds and estimator
streams as ``parts-bench run``; suite seeds are SHA-256-derived, so training never used
them) or over plain integer seeds. The analytic controller (``policy="nav"``) runs through
the same loop for paired comparisons.

``python -m leaderboard.rl_evaluate runs/ppo-p1/ppo.zip --suite rl-v1 --parts 1`` prints one
JSON summary (success rate, means, per-episode lists under ``--episodes-out``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from parts_env.env import side_stream

__all__ = ["METRICS", "compare", "evaluate", "main"]

#: The metrics :func:`compare` pairs (success as 0/1 per episode).
METRICS: tuple[str, ...] = ("success", "dry", "kh", "collisions", "steps")


def _make_policy(policy: str, done_tol: float | None) -> tuple[Any, str, dict[str, Any]]:
    if policy == "nav":
        from baselines.nav import NavigationController

        return NavigationController(), "opt-pf", {"motion": "control-input"}
    if policy == "nav-nostop":
        from baselines.nav import NavigationController

        return NavigationController(stop=False), "opt-pf", {"motion": "control-input"}
    from baselines.rl.policy import load_policy

    pol = load_policy(policy, done_tol=done_tol)
    return pol, pol.estimator, dict(pol.estimator_kwargs)


#: One episode to run: the env's cell (``gym.make`` kwargs), its reset seed and the
#: estimator's stream.
_Run = tuple[dict[str, Any], int, np.random.Generator]


def _suite_runs(
    suite: str, n_parts: int | None, est_name: str, est_kwargs: dict[str, Any]
) -> tuple[list[_Run], dict[str, Any]]:
    """The non-reference dev episodes of ``suite`` (those with ``n_parts`` parts if given).

    Returns
    -------
    runs : list of (cell, env seed, estimator Generator)
    est_kwargs : dict
        The suite's ``[estimator_defaults]`` (without ``n_particles`` for ``raw``) updated
        by ``est_kwargs``.
    """
    from leaderboard.suites import load_suite

    s = load_suite(suite)
    defaults = dict(s.estimator_defaults)
    if est_name == "raw":
        defaults.pop("n_particles", None)
    runs: list[_Run] = []
    for e in s.episodes("dev"):
        if e.reference or (n_parts is not None and e.cell.get("n_parts") != n_parts):
            continue
        runs.append((dict(e.cell), e.env_seed, e.rng("estimator")))
    return runs, {**defaults, **est_kwargs}


def _seed_runs(
    seeds: Sequence[int] | None, n_parts: int | None, env_kwargs: dict[str, Any] | None
) -> list[_Run]:
    """Plain reset seeds on one cell (``n_parts`` (default 1), medium noise, ``env_kwargs``);
    the estimator's stream of seed ``sd`` is :func:`parts_env.env.side_stream` (as in
    ``parts-bench episode --seed``)."""
    if seeds is None:
        raise ValueError("give a suite or seeds")
    cell = {"n_parts": n_parts or 1, "noise": "medium", **(env_kwargs or {})}
    return [(dict(cell), int(sd), np.random.default_rng(side_stream(int(sd)))) for sd in seeds]


def _run_all(
    runs: Sequence[_Run], pol: Any, est_name: str, est_kwargs: Mapping[str, Any]
) -> tuple[list[dict[str, Any]], float]:
    """Run the policy on every episode (one env per distinct cell, a fresh estimator each).

    Returns
    -------
    summaries : list of dict
        :func:`leaderboard.episode.run_episode`'s ``summary`` per episode, in order.
    cpu_s : float
        Process CPU seconds of the episodes.
    """
    import gymnasium as gym

    import parts_env  # noqa: F401
    from estimators import make_estimator
    from leaderboard.episode import run_episode

    out: list[dict[str, Any]] = []
    envs: dict[str, Any] = {}
    t0 = time.process_time()
    for cell, env_seed, rng in runs:
        key = json.dumps(cell, sort_keys=True)
        if key not in envs:
            envs[key] = gym.make("PartsRearrange-v2", **cell)
        est = make_estimator(est_name, **est_kwargs)
        res = run_episode(envs[key], pol, est, seed=env_seed, estimator_rng=rng)
        out.append(res.summary)
    cpu = time.process_time() - t0
    for env in envs.values():
        env.close()
    return out, cpu


def _means(out: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Means of success, dry, kh, collisions, steps (and ``policy_done`` when the summaries
    have it, else None) over the episodes, and the share of each outcome (nan when none)."""
    from leaderboard.outcome import OUTCOMES, record_outcome

    def mean(k: str) -> float:
        return float(np.mean([float(r[k]) for r in out])) if out else float("nan")

    ends = [record_outcome(r) for r in out]
    return {
        "success": mean("success"),
        "dry": mean("dry"),
        "kh": mean("kh"),
        "collisions": mean("collisions"),
        "steps": mean("steps"),
        "policy_done": mean("policy_done") if out and "policy_done" in out[0] else None,
        "outcomes": {o: (ends.count(o) / len(out) if out else float("nan")) for o in OUTCOMES},
    }


def evaluate(
    policy: str,
    *,
    suite: str | None = "rl-v1",
    n_parts: int | None = None,
    seeds: Sequence[int] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    estimator: str | None = None,
    estimator_kwargs: dict[str, Any] | None = None,
    limit: int | None = None,
    done_tol: float | None = None,
) -> dict[str, Any]:
    """Run ``policy`` (a model path or ``"nav"``) and summarise the truth-scored metrics.

    Parameters
    ----------
    policy : str
        ``DIR/ALGO.zip`` (with its sidecar), ``"nav"`` or ``"nav-nostop"`` (the controller
        without its ``done`` stop).
    suite : str or None
        Take the episodes (cells, env seeds, estimator streams) of this suite's dev split,
        restricted to ``n_parts`` if given. None: use ``seeds`` and ``env_kwargs``.
    seeds : sequence of int, optional
        Reset seeds (with ``suite=None``); estimator streams ``side_stream(seed)``.
    estimator, estimator_kwargs : optional
        Override the policy's own estimator (default: the one it was trained on; ``nav``:
        ``opt-pf`` with the control-input motion model).
    limit : int, optional
        Only the first ``limit`` episodes.
    done_tol : float, optional
        Let a trained policy stop itself (:class:`baselines.rl.policy.SB3Policy`).

    Returns
    -------
    dict
        ``n``, ``success`` (rate), means of ``dry``, ``kh``, ``collisions``, ``steps``,
        ``cpu_s``, ``outcomes`` (the share of episodes per outcome: ``success``,
        ``policy_stop``, ``give_up``, ``truncated``; :mod:`leaderboard.outcome`), and
        ``episodes`` (per-episode summaries, each with its ``outcome``).
    """
    pol, est_name, est_kwargs = _make_policy(policy, done_tol)
    if estimator is not None:
        est_name, est_kwargs = estimator, dict(estimator_kwargs or {})
    if suite is not None:
        runs, est_kwargs = _suite_runs(suite, n_parts, est_name, est_kwargs)
    else:
        runs = _seed_runs(seeds, n_parts, env_kwargs)
    if limit is not None:
        runs = runs[: int(limit)]
    out, cpu = _run_all(runs, pol, est_name, est_kwargs)
    return {
        "policy": policy,
        "label": getattr(pol, "label", "nav"),
        "estimator": est_name,
        "estimator_kwargs": est_kwargs,
        "suite": suite,
        "n_parts": n_parts,
        "n": len(out),
        **_means(out),  # success, dry, kh, collisions, steps, policy_done, outcomes
        "done_tol": done_tol,
        "cpu_s": round(cpu, 1),
        "episodes": out,
    }


def compare(
    a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]], *, level: float = 0.95
) -> dict[str, dict[str, float]]:
    """Paired bootstrap CIs of ``mean(a − b)`` per metric over the same episodes.

    ``a`` and ``b`` are per-episode summaries (``evaluate(...)["episodes"]`` or the lines of
    ``--episodes-out``) on the same seeds; episodes are matched by ``seed``.
    """
    from leaderboard.stats import paired_difference

    by_seed = {r["seed"]: r for r in b}
    pairs = [(r, by_seed[r["seed"]]) for r in a if r["seed"] in by_seed]
    if not pairs:
        raise ValueError("the two runs share no episode seed")
    out: dict[str, dict[str, float]] = {}
    for m in METRICS:
        x = [float(p[0][m]) for p in pairs]
        y = [float(p[1][m]) for p in pairs]
        ci = paired_difference(x, y, level=level)
        out[m] = {
            "a": float(np.mean(x)),
            "b": float(np.mean(y)),
            "diff": ci.estimate,
            "lo": ci.low,
            "hi": ci.high,
            "n": ci.n,
        }
    return out


def _read_jsonl(path: str) -> list[dict[str, Any]]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m leaderboard.rl_evaluate MODEL|nav [--suite rl-v1] [--parts P] ...``."""
    ap = argparse.ArgumentParser(prog="python -m leaderboard.rl_evaluate")
    ap.add_argument(
        "policy", nargs="?", help="DIR/ALGO.zip, an rl-zoo3 run folder, nav or nav-nostop"
    )
    ap.add_argument(
        "--compare",
        nargs=2,
        metavar=("A.jsonl", "B.jsonl"),
        help="paired CIs of A - B from two --episodes-out files (no episodes run)",
    )
    ap.add_argument("--suite", default="rl-v1", help="suite whose dev episodes to run")
    ap.add_argument("--parts", type=int, default=None, help="restrict to this n_parts")
    ap.add_argument(
        "--seeds", default=None, help="instead of a suite: FIRST:LAST (plain reset seeds)"
    )
    ap.add_argument("--limit", type=int, default=None, help="first N episodes only")
    ap.add_argument("--done-tol", type=float, default=None, help="see SB3Policy.done_tol")
    ap.add_argument("--episodes-out", default=None, help="write per-episode JSON lines here")
    args = ap.parse_args(argv)
    if args.compare:
        print(json.dumps(compare(*(_read_jsonl(f) for f in args.compare))))
        return 0
    if not args.policy:
        ap.error("give a policy (or --compare A.jsonl B.jsonl)")
    seeds = None
    suite: str | None = args.suite
    if args.seeds:
        a, _, b = args.seeds.partition(":")
        seeds = list(range(int(a), int(b)))
        suite = None
    res = evaluate(
        args.policy,
        suite=suite,
        n_parts=args.parts,
        seeds=seeds,
        limit=args.limit,
        done_tol=args.done_tol,
    )
    eps = res.pop("episodes")
    if args.episodes_out:
        with open(args.episodes_out, "w") as fh:
            for r in eps:
                fh.write(json.dumps(r) + "\n")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
