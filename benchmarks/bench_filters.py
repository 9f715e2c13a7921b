"""Benchmark the robot particle filters (issue 3, acceptance 5).

Prints µs per filter-step for ``opt-pf`` and ``sir-pf`` at N ∈ {100, 1000, 10⁵} (single
filter) and batched (B = 100 filters at N = 100): the robot filter alone and the whole
estimator step (robot filter + the parts' Kalman filters, p = 6), a minimal reference
numpy bootstrap PF written here as the baseline, and the floor: drawing the same ``3N``
standard normals. Control-input model, medium noise; the time is the mean over all steps,
including those that resample (best of ``--repeats`` runs of that mean).

Usage::

    .venv/bin/python benchmarks/bench_filters.py [--quick] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from estimators import OptimalParticleEstimator, ParticleFilter, SIRParticleEstimator
from estimators.noise import PoseNoise
from parts_env.task import make_task

TASK = make_task(6, noise="medium")


def _steps_for(n: int, quick: bool) -> int:
    base = {100: 3000, 1000: 1000, 100_000: 40}.get(n, 200)
    return max(10, base // (5 if quick else 1))


def _inputs(steps: int, b: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    delta = rng.uniform(-0.4, 0.4, size=(steps, b, 3)) * [1, 1, 0.2]
    truth = np.array([15.0, 15.0, 0.0]) + np.cumsum(
        delta + rng.normal(size=(steps, b, 3)) * np.sqrt(np.diag(TASK.proc_cov)), axis=0
    )
    z = truth + rng.normal(size=(steps, b, 3)) * np.sqrt(np.diag(TASK.meas_cov))
    return z, delta


def best_mean(fn: Callable[[], float], repeats: int) -> float:
    return min(fn() for _ in range(repeats))


def time_filter(proposal: str, n: int, b: int, steps: int, repeats: int) -> tuple[float, float]:
    """µs per filter-step of the robot filter alone; fraction of steps that resampled."""
    z, delta = _inputs(steps, b)
    pn = PoseNoise.from_task(TASK)
    frac = [0.0]

    def run() -> float:
        pf = ParticleFilter(n, pn, proposal=proposal)
        gens = [np.random.default_rng(s) for s in np.random.SeedSequence(1).spawn(b)]
        pf.reset(z[0], gens)
        count = 0
        t0 = time.perf_counter()
        for k in range(steps):
            count += int(pf.step(z[k], delta[k]).resampled.sum())
        t = time.perf_counter() - t0
        frac[0] = count / (steps * b)
        return t / (steps * b) * 1e6

    return best_mean(run, repeats), frac[0]


def _obs(robot: np.ndarray, parts: np.ndarray) -> dict[str, np.ndarray]:
    p = len(parts)
    vec = np.concatenate([robot, [0.0], np.zeros(p), parts.ravel()]).astype(np.float32)
    return {"observation": vec, "achieved_goal": vec[4 + p :], "desired_goal": vec[4 + p :]}


def time_estimator(cls: type, n: int, steps: int, repeats: int) -> float:
    """µs per whole estimator step (obs parsing, robot PF, parts' KFs, Estimate)."""
    z, delta = _inputs(steps, 1)
    rng = np.random.default_rng(2)
    parts = rng.uniform(3, 27, size=(6, 2))
    obs = [_obs(z[k, 0], parts + rng.normal(size=(6, 2))) for k in range(steps)]
    speed = TASK.tau * TASK.max_speed
    actions = [
        np.array([delta[k, 0, 0] / speed, delta[k, 0, 1] / speed, 0.0, 0.0]) for k in range(steps)
    ]

    def run() -> float:
        est = cls(n)
        est.reset(obs[0], TASK, rng=np.random.default_rng(3))
        t0 = time.perf_counter()
        for k in range(1, steps):
            est.step(actions[k], obs[k])
        return (time.perf_counter() - t0) / (steps - 1) * 1e6

    return best_mean(run, repeats)


def reference_pf(n: int, steps: int, repeats: int) -> float:
    """A minimal, careful numpy bootstrap PF ((N, 3) layout, searchsorted systematic)."""
    z, delta = _inputs(steps, 1)
    q_sd = np.sqrt(np.diag(TASK.proc_cov))
    r_inv = 1.0 / np.diag(TASK.meas_cov)

    def run() -> float:
        rng = np.random.default_rng(4)
        x = z[0, 0] + rng.standard_normal((n, 3)) * np.sqrt(np.diag(TASK.meas_cov))
        logw = np.full(n, -np.log(n))
        t0 = time.perf_counter()
        for k in range(steps):
            x = x + delta[k, 0] + rng.standard_normal((n, 3)) * q_sd
            e = z[k, 0] - x
            e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
            logw = logw - 0.5 * (e * e) @ r_inv
            w = np.exp(logw - logw.max())
            w /= w.sum()
            _mean = w @ x
            if 1.0 / (w @ w) < 0.5 * n:
                cw = np.cumsum(w)
                idx = np.searchsorted(cw, (rng.random() + np.arange(n)) / n)
                x = x[np.minimum(idx, n - 1)]
                logw = np.full(n, -np.log(n))
            else:
                logw = np.log(w)
        return (time.perf_counter() - t0) / steps * 1e6

    return best_mean(run, repeats)


def normals_floor(n: int, b: int, steps: int, repeats: int) -> float:
    """µs per filter-step to draw 3N standard normals (per-filter generator, into a buffer)."""

    def run() -> float:
        gens = [np.random.default_rng(s) for s in range(b)]
        buf = np.empty((b, 3, n))
        t0 = time.perf_counter()
        for _ in range(steps):
            for i in range(b):
                gens[i].standard_normal(out=buf[i])
        return (time.perf_counter() - t0) / (steps * b) * 1e6

    return best_mean(run, repeats)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (smoke run)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    rep = args.repeats
    rows = []
    configs = [(100, 1), (1000, 1), (100_000, 1), (100, 100)]
    for n, b in configs:
        steps = _steps_for(n, args.quick)
        if b > 1:
            steps = max(10, steps // 20)
        row: dict[str, float | str] = {"config": f"N={n:g}" + (f" B={b}" if b > 1 else "")}
        for name, prop, cls in (
            ("opt", "optimal", OptimalParticleEstimator),
            ("sir", "bootstrap", SIRParticleEstimator),
        ):
            t, frac = time_filter(prop, n, b, steps, rep)
            row[f"{name}-pf filter"] = t
            row[f"{name} resampled"] = frac
            if b == 1:
                row[f"{name}-pf estimator"] = time_estimator(cls, n, steps, rep)
        row["reference PF"] = reference_pf(n, steps, rep) if b == 1 else float("nan")
        row["normals floor"] = normals_floor(n, b, steps, rep)
        rows.append(row)
    cols = [
        "opt-pf filter",
        "sir-pf filter",
        "opt-pf estimator",
        "sir-pf estimator",
        "reference PF",
        "normals floor",
    ]
    print("µs per filter-step (control-input model, medium noise, p = 6; mean over steps)")
    print(f"{'config':<14}" + "".join(f"{c:>18}" for c in cols))
    for row in rows:
        vals = "".join(f"{float(row.get(c, float('nan'))):>18.1f}" for c in cols)
        print(f"{row['config']:<14}" + vals)
    print()
    print("ratios")
    print(f"{'config':<14}{'opt/sir':>10}{'opt/floor':>11}{'opt/ref':>9}{'resampled opt/sir':>20}")
    for row in rows:
        o, s = float(row["opt-pf filter"]), float(row["sir-pf filter"])
        fl, ref = float(row["normals floor"]), float(row["reference PF"])
        rs = f"{float(row['opt resampled']):.2f}/{float(row['sir resampled']):.2f}"
        print(f"{row['config']:<14}{o / s:>10.2f}{o / fl:>11.2f}{o / ref:>9.2f}{rs:>20}")
    print()
    print(
        "targets: N=100 single <= 15 µs, B=100 N=100 <= 5 µs per filter-step, "
        "N=1e5 <= 1.5 x floor, opt <= 1.1 x sir"
    )


if __name__ == "__main__":
    main()
