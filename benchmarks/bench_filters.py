"""Benchmark the robot particle filters (issue 3, acceptance 5).

Prints µs per filter-step for ``opt-pf`` and ``sir-pf`` at N ∈ {100, 1000, 10⁵} (single
filter) and batched (B = 100 filters at N = 100), for each backend (``numpy``, the reference,
and ``numba`` when installed): the robot filter alone and the whole estimator step (obs
parsing, robot PF, the parts' Kalman filters with p = 6, the ``Estimate``; single filters
only: the estimator is one filter), a minimal reference numpy bootstrap PF written here as the
baseline, and two floors: drawing the same ``3N`` standard normals per filter with numpy's
``Generator.standard_normal`` (the issue's floor) and drawing the same values as the numba
backend does (``_kernels.draw_normals``: numba's implementation of the same method on the
same generators, one call for all ``B`` filters; ~3x faster than numpy's).
Control-input model, medium noise. Each figure is the mean over all steps of a
run, including those that resample; the median of ``--repeats`` runs is reported. The
kernels are compiled (or loaded from numba's on-disk cache) and warmed up before any timed
region; that one-off time is printed separately.

A last table times the closed-loop motion model (``f(x) = x + τu(x)``, the analytic
controller's law with the potential's gradient at each particle, p = 6; engage and move
subtasks bound through :func:`parts_env.control.closed_loop_map`) against the control-input
model, opt-pf single at N = 100 (target: ≤ 3×), with and without the law's compiled path.

Usage::

    .venv/bin/python benchmarks/bench_filters.py [--quick] [--repeats 5] [--backends numpy,numba]
    .venv/bin/python benchmarks/bench_filters.py --closed-loop-only
    .venv/bin/python benchmarks/bench_filters.py --configs 100x100 --no-closed-loop
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from estimators import OptimalParticleEstimator, ParticleFilter, SIRParticleEstimator
from estimators.noise import PoseNoise
from estimators.particle import numba_available
from parts_env import control
from parts_env.control import Subtask
from parts_env.law import LawParams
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
    """Median over ``repeats`` runs of ``fn`` (each returns its mean µs per step)."""
    return statistics.median(fn() for _ in range(repeats))


def time_filter(
    proposal: str,
    n: int,
    b: int,
    steps: int,
    repeats: int,
    backend: str = "numpy",
    maps: Sequence[Callable[[np.ndarray], np.ndarray]] | None = None,
) -> tuple[float, float]:
    """µs per filter-step of the robot filter alone; fraction of steps that resampled.

    ``maps`` (one per filter): the closed-loop motion model with these maps bound, else the
    control-input model.
    """
    z, delta = _inputs(steps, b)
    pn = PoseNoise.from_task(TASK)
    frac = [0.0]
    motion = "control-input" if maps is None else "closed-loop"

    def run() -> float:
        pf = ParticleFilter(n, pn, proposal=proposal, motion=motion, backend=backend)
        if maps is not None:
            pf.bind_closed_loop(list(maps))
        gens = [np.random.default_rng(s) for s in np.random.SeedSequence(1).spawn(b)]
        pf.reset(z[0], gens)
        for k in range(min(3, steps)):  # warm-up (first calls, buffer pool), not timed
            pf.step(z[k], delta[k])
        count = 0
        t0 = time.perf_counter()
        for k in range(steps):
            count += int(pf.step(z[k], delta[k]).resampled.sum())
        t = time.perf_counter() - t0
        frac[0] = count / (steps * b)
        return t / (steps * b) * 1e6

    return best_mean(run, repeats), frac[0]


def closed_loop_maps(phase: str) -> Callable[[np.ndarray], np.ndarray]:
    """The closed-loop motion model's map ``x + τu(x)`` for p = 6 parts around the benchmark's
    trajectory (it starts at (15, 15)): engage part 0, or move part 0 (grasp distance = the
    robot-part contact distance), with the parts' estimate fixed."""
    task = TASK.replace(goals=((6, 24), (12, 24), (18, 24), (24, 24), (6, 6), (24, 6)))
    rng = np.random.default_rng(5)
    parts = rng.uniform(3, 27, size=(task.n_parts, 2))
    if phase == "engage":
        sub = Subtask("engage", 0)
    else:
        sub = Subtask("move", 0, grasp_distance=float(task.robot_part_contact[0]))
    law = LawParams.for_task(task)
    return lambda poses: control.closed_loop_map(poses, parts, task, law, sub)


def _obs(robot: np.ndarray, parts: np.ndarray) -> dict[str, np.ndarray]:
    p = len(parts)
    vec = np.concatenate([robot, [0.0], np.zeros(p), parts.ravel()]).astype(np.float32)
    return {"observation": vec, "achieved_goal": vec[4 + p :], "desired_goal": vec[4 + p :]}


def time_estimator(
    cls: Callable[..., object], n: int, steps: int, repeats: int, backend: str = "numpy"
) -> float:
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
        est: object = cls(n, backend=backend)
        est.reset(obs[0], TASK, rng=np.random.default_rng(3))  # type: ignore[attr-defined]
        for k in range(1, min(4, steps)):  # warm-up, not timed
            est.step(actions[k], obs[k])  # type: ignore[attr-defined]
        t0 = time.perf_counter()
        for k in range(1, steps):
            est.step(actions[k], obs[k])  # type: ignore[attr-defined]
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


def normals_floor(n: int, b: int, steps: int, repeats: int, kernel: bool = False) -> float:
    """µs per filter-step to draw 3N standard normals per filter (its own generator, into a
    buffer): numpy's ``standard_normal`` once per filter, or with ``kernel`` as the numba
    backend draws them, one :func:`estimators._kernels.draw_normals` call for all ``B``
    filters (the same values, from the same generators)."""

    def run() -> float:
        gens = [np.random.default_rng(s) for s in range(b)]
        buf = np.empty((b, 3, n))
        if kernel:
            from estimators import _kernels

            typed = _kernels.generator_list(gens)
            _kernels.draw_normals(typed, buf)  # compiled / loaded before the clock starts
            t0 = time.perf_counter()
            for _ in range(steps):
                _kernels.draw_normals(typed, buf)
        else:
            t0 = time.perf_counter()
            for _ in range(steps):
                for i in range(b):
                    gens[i].standard_normal(out=buf[i])
        return (time.perf_counter() - t0) / (steps * b) * 1e6

    return best_mean(run, repeats)


def _env_note() -> str:
    keys = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS")
    env = ", ".join(f"{k}={os.environ.get(k, '(unset)')}" for k in keys)
    try:
        from threadpoolctl import threadpool_info

        blas = "; ".join(
            f"{i.get('internal_api')} {i.get('architecture')} x{i.get('num_threads')}"
            for i in threadpool_info()
        )
    except ImportError:
        blas = "threadpoolctl not installed"
    return f"env: {env}; BLAS: {blas} (the filters use no BLAS call in their step)"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (smoke run)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--backends",
        default="numpy,numba" if numba_available() else "numpy",
        help="comma-separated: numpy, numba",
    )
    ap.add_argument(
        "--closed-loop-only", action="store_true", help="only the closed-loop vs control-input rows"
    )
    ap.add_argument(
        "--no-closed-loop", action="store_true", help="skip the closed-loop vs control-input rows"
    )
    ap.add_argument(
        "--configs",
        default="100,1000,100000,100x100",
        help="comma-separated N or NxB (B filters of N particles); default: all four",
    )
    args = ap.parse_args(argv)
    rep = args.repeats
    backends = [b for b in args.backends.split(",") if b]
    print(_env_note())
    if "numba" in backends:
        from estimators import _kernels

        secs = _kernels.compile_seconds()
        print(f"numba kernels: first call (compile, or load from numba's cache) {secs:.2f} s")
    if args.closed_loop_only:
        closed_loop_section(backends, args.quick, rep)
        return
    configs = [_parse_config(c) for c in args.configs.split(",") if c]
    rows: list[dict[str, float | str]] = []
    for n, b in configs:
        steps = _steps_for(n, args.quick)
        if b > 1:
            steps = max(10, steps // 10)
        row: dict[str, float | str] = {"config": f"N={n:g}" + (f" B={b}" if b > 1 else "")}
        # one run of everything per repeat, interleaved, so that the ratios (medians of the
        # per-repeat ratios) compare runs made under the same load on a noisy machine
        runs: dict[str, list[float]] = {}
        for _ in range(rep):
            fl = normals_floor(n, b, steps, 1)
            runs.setdefault("normals floor", []).append(fl)
            if "numba" in backends:
                kfl = normals_floor(n, b, steps, 1, kernel=True)
                runs.setdefault("kernel floor", []).append(kfl)
            if b == 1:
                runs.setdefault("reference PF", []).append(reference_pf(n, steps, 1))
            for be in backends:
                for name, prop, cls in (
                    ("opt", "optimal", OptimalParticleEstimator),
                    ("sir", "bootstrap", SIRParticleEstimator),
                ):
                    t, frac = time_filter(prop, n, b, steps, 1, be)
                    runs.setdefault(f"{name}/{be} filter", []).append(t)
                    runs.setdefault(f"{name}/{be} filter/floor", []).append(t / fl)
                    if be == "numba":
                        runs.setdefault(f"{name}/{be} filter/kfloor", []).append(t / kfl)
                    row[f"{name}/{be} resampled"] = frac
                    if b == 1:
                        te = time_estimator(cls, n, steps, 1, be)
                        runs.setdefault(f"{name}/{be} estimator", []).append(te)
                opt, sir = runs[f"opt/{be} filter"][-1], runs[f"sir/{be} filter"][-1]
                runs.setdefault(f"opt/sir {be}", []).append(opt / sir)
        for key, vals in runs.items():
            row[key] = statistics.median(vals)
        if b > 1:
            row["reference PF"] = float("nan")
        rows.append(row)
    cols = [f"{p}/{be} {kind}" for be in backends for kind in ("filter", "estimator")
            for p in ("opt", "sir")]  # fmt: skip
    cols += ["reference PF", "normals floor"] + (["kernel floor"] if "numba" in backends else [])
    print()
    print(
        "µs per filter-step (control-input model, medium noise, p = 6; mean over the steps "
        f"of a run, median of {rep} runs; estimator = whole step with the parts' KFs)"
    )
    print(
        "normals floor = 3N standard normals per filter from numpy (Generator.standard_normal, "
        "one call per filter); kernel floor = the same values drawn as the numba backend does "
        "(_kernels.draw_normals, one call for all B)"
    )
    print(f"{'config':<12}" + "".join(f"{c:>20}" for c in cols))
    for row in rows:
        line = "".join(f"{float(row.get(c, float('nan'))):>20.1f}" for c in cols)
        print(f"{row['config']:<12}" + line)
    print()
    print("ratios per backend (filter alone; medians of the per-repeat ratios)")
    print(
        f"{'config':<12}{'backend':>8}{'opt/sir':>9}{'opt/floor':>11}{'sir/floor':>11}"
        f"{'opt/kfloor':>12}{'sir/kfloor':>12}{'opt/ref':>9}{'resampled opt/sir':>19}"
    )
    for row in rows:
        for be in backends:
            o, ref = float(row[f"opt/{be} filter"]), float(row["reference PF"])
            ratio = float(row[f"opt/sir {be}"])
            of, sf = float(row[f"opt/{be} filter/floor"]), float(row[f"sir/{be} filter/floor"])
            okf = float(row.get(f"opt/{be} filter/kfloor", float("nan")))
            skf = float(row.get(f"sir/{be} filter/kfloor", float("nan")))
            rs = f"{float(row[f'opt/{be} resampled']):.2f}/{float(row[f'sir/{be} resampled']):.2f}"
            print(
                f"{row['config']:<12}{be:>8}{ratio:>9.2f}{of:>11.2f}{sf:>11.2f}"
                f"{okf:>12.2f}{skf:>12.2f}{o / ref:>9.2f}{rs:>19}"
            )
    print()
    print("targets (issue 3, acceptance 5; filter alone, control-input model)")
    by = {str(r["config"]): r for r in rows}
    targets = (
        ("N=100", "N=100 single <= 15 µs", "filter", 15.0),
        ("N=100 B=100", "B=100 N=100 <= 5 µs", "filter", 5.0),
        ("N=100000", "N=1e5 <= 1.5 x floor", "filter/floor", 1.5),
    )
    for be in backends:
        checks = []
        for p in ("opt", "sir"):
            for cfg, label, key, limit in targets:
                if cfg in by:
                    val = float(by[cfg][f"{p}/{be} {key}"])
                    checks.append((f"{p} {label}", val, val <= limit))
        for cfg in ("N=100", "N=1000", "N=100000", "N=100 B=100"):
            if cfg not in by:
                continue
            ratio = float(by[cfg][f"opt/sir {be}"])
            checks.append((f"opt/sir {cfg} <= 1.1", ratio, ratio <= 1.1))
        # the targets are the default backend's (auto: numba when installed); with numba
        # present, the numpy rows are the reference the kernels are tested against
        ref = be == "numpy" and "numba" in backends
        for label, val, ok in checks:
            verdict = "met" if ok else ("reference path, no target" if ref else "MISSED")
            print(f"  [{be:>5}] {label:<28} {val:>9.2f}  {verdict}")
    if not args.no_closed_loop:
        closed_loop_section(backends, args.quick, rep)


def _parse_config(text: str) -> tuple[int, int]:
    """``"100"`` -> (100, 1); ``"100x100"`` -> (N=100, B=100)."""
    n, _, b = text.strip().partition("x")
    try:
        out = (int(float(n)), int(b) if b else 1)
    except ValueError:
        raise SystemExit(f"--configs: expected N or NxB (e.g. 100x100), got {text!r}") from None
    if min(out) < 1:
        raise SystemExit(f"--configs: N and B must be >= 1, got {text!r}")
    return out


def _max_m_note() -> str:
    m = getattr(control, "NUMBA_MAX_M", 0)
    return "" if m >= sys.maxsize else f", for batches of M <= {m} poses"


def closed_loop_section(backends: list[str], quick: bool, rep: int) -> None:
    """Closed-loop motion model (p = 6, the law with the potential's gradient per particle)
    vs the control-input model, opt-pf, single filter at N = 100, interleaved per repeat."""
    n = 100
    steps = _steps_for(n, quick)
    runs: dict[str, list[float]] = {}
    maps = {ph: closed_loop_maps(ph) for ph in ("engage", "move")}
    for _ in range(rep):
        for be in backends:
            ci, _f = time_filter("optimal", n, 1, steps, 1, be)
            runs.setdefault(f"{be} control-input", []).append(ci)
            for ph, fn in maps.items():
                cl, _f = time_filter("optimal", n, 1, steps, 1, be, maps=[fn])
                runs.setdefault(f"{be} closed-loop {ph}", []).append(cl)
                runs.setdefault(f"{be} ratio {ph}", []).append(cl / ci)
                saved = getattr(control, "NUMBA_MAX_M", 0)
                control.NUMBA_MAX_M = 0  # the numpy law
                try:
                    ref, _f = time_filter("optimal", n, 1, steps, 1, be, maps=[fn])
                finally:
                    control.NUMBA_MAX_M = saved
                runs.setdefault(f"{be} numpy-law {ph}", []).append(ref)
    med = {k: statistics.median(v) for k, v in runs.items()}
    print()
    print(
        f"closed-loop motion model (opt-pf, N = {n}, single, p = 6; µs per filter-step, median "
        f"of {rep} runs; ratio = median of per-repeat closed-loop / control-input)"
    )
    print(
        "(backend = the filter's; the law (parts_env.control) runs compiled when numba is "
        f"installed{_max_m_note()}; 'numpy law' columns force its numpy path)"
    )
    print(f"{'backend':>8}{'control-input':>15}{'engage':>10}{'move':>10}{'ratio eng':>11}"
          f"{'ratio move':>12}{'numpy law eng':>15}{'numpy law move':>16}")  # fmt: skip
    for be in backends:
        print(
            f"{be:>8}{med[f'{be} control-input']:>15.1f}{med[f'{be} closed-loop engage']:>10.1f}"
            f"{med[f'{be} closed-loop move']:>10.1f}{med[f'{be} ratio engage']:>11.2f}"
            f"{med[f'{be} ratio move']:>12.2f}{med[f'{be} numpy-law engage']:>15.1f}"
            f"{med[f'{be} numpy-law move']:>16.1f}"
        )
    print("targets (issue 3, acceptance 5; closed-loop <= 3 x control-input at N = 100)")
    for be in backends:
        for ph in ("engage", "move"):
            r = med[f"{be} ratio {ph}"]
            label = f"closed-loop {ph} <= 3 x control-input"
            print(f"  [{be:>5}] {label:<40} {r:>9.2f}  {'met' if r <= 3.0 else 'MISSED'}")


if __name__ == "__main__":
    main()
