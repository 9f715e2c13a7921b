"""Regenerate every committed record, figure, ``summary.md`` and the board at HEAD.

One command for all of ``leaderboard/results/`` (run it whenever a change moves a number)::

    python benchmarks/regenerate.py              # resumes: delete a records file to rerun it
    python benchmarks/regenerate.py --fresh      # moves the old records aside first

It runs, with the runner's resume (a killed run continues where it stopped):

* ``paper-v3``'s extra rows (the truth-fed ``oracle`` reference and ``sir-pf``), and
  ``withheld-v2`` (the eq. 9 truth with the command withheld: the closed-loop PFs against the
  random-walk Kalman filter and the EKF), then ``parts-bench reproduce`` (``paper-v3`` and
  ``crlb-v3``: Figs 1–6, ``summary.md``, which also reads the ``withheld-v2`` records);
* ``filters-v3``, ``robust-v3`` and ``loop-v2`` for the built-in estimators and, on the
  first two, the third-party example ``docs/examples/gated_kalman.py``; on ``loop-v2`` also
  the estimators with the grasp outcome as a measurement (``grasp_update=True``) and the
  controller with its closing options off (``baselines.nav.CLOSING_OFF``, the
  controller of the suites before it), paired with the defaults on the same episodes;
* ``rl-v1``: the controller's row and the committed RL models (``baselines/models/``; skipped
  with a message when the ``rl`` extra is missing);
* ``rl-v2``: the controller's rows, with its all-placed stop and without it
  (``stop=False``), and the committed residual-PPO and DAgger models (p = 2, 3);
* ``parts-bench board`` over the records: ``leaderboard/LEADERBOARD.md`` and
  ``leaderboard/site/index.html``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from baselines.labels import method_label  # noqa: E402
from baselines.nav import CLOSING_OFF  # noqa: E402
from leaderboard.records import MethodSpec  # noqa: E402

RESULTS = ROOT / "leaderboard" / "results"
GATED = "docs/examples/gated_kalman.py:GatedKalman"
CI = {"motion": "control-input"}
CL = {"motion": "closed-loop"}
GRASP = {"grasp_update": True}

FILTERS = (
    MethodSpec(estimator="raw"),
    MethodSpec(estimator="kalman"),
    MethodSpec(estimator="opt-pf", estimator_kwargs=CI),
    MethodSpec(estimator="opt-pf", estimator_kwargs=CL),
    MethodSpec(estimator=GATED),
)
ROBUST = (*FILTERS[:2], MethodSpec(estimator="sir-pf"), *FILTERS[2:])
# paper-v3's rows beyond the reproduction's own methods (the truth-fed reference, sir-pf)
PAPER_EXTRA = (MethodSpec(estimator="oracle"), MethodSpec(estimator="sir-pf"))
LOOP = (
    MethodSpec(estimator="oracle"),
    MethodSpec(estimator="kalman"),
    MethodSpec(estimator="sir-pf"),
    MethodSpec(estimator="opt-pf", estimator_kwargs=CI),
    # the grasp outcome as a measurement of the robot's pose (estimators/grasp.py)
    MethodSpec(estimator="kalman", estimator_kwargs=GRASP),
    MethodSpec(estimator="sir-pf", estimator_kwargs=GRASP),
    MethodSpec(estimator="opt-pf", estimator_kwargs={**CI, **GRASP}),
    # the closing options off (the controller before them) on the same episodes
    *(
        MethodSpec(
            policy_kwargs=CLOSING_OFF,
            name=method_label("nav-off", est, kw),
            estimator=est,
            estimator_kwargs=kw,
        )
        for est, kw in (("oracle", {}), ("kalman", {}), ("opt-pf", CI))
    ),
)
# rl-v2's controller rows: the all-placed stop, and without it (runs until the env ends it)
RL2 = (
    MethodSpec(estimator="opt-pf", estimator_kwargs=CI),
    MethodSpec(
        policy_kwargs={"stop": False},
        name=method_label("nav-nostop", "opt-pf", CI),
        estimator="opt-pf",
        estimator_kwargs=CI,
    ),
)
# rl-v2's learned rows: residual PPO on the controller (docs/RL.md, "rl-v2") and DAgger, one
# model per p
RL2_MODELS = (
    ("baselines/models/ppo-residual-p2/ppo-residual.zip", "ppo-residual-p2(opt-pf, control-input)"),
    ("baselines/models/ppo-residual-p3/ppo-residual.zip", "ppo-residual-p3(opt-pf, control-input)"),
    # DAgger from the controller with its subtask as input, no PPO (docs/RL.md, "DAgger")
    ("baselines/models/ppo-dagger-p2/ppo.zip", "dagger-subtask-p2(opt-pf, control-input)"),
    ("baselines/models/ppo-dagger-p3/ppo.zip", "dagger-subtask-p3(opt-pf, control-input)"),
    ("baselines/models/ppo-dagger12-p3/ppo.zip", "dagger12-subtask-p3(opt-pf, control-input)"),
    ("baselines/models/ppo-dagger-p6/ppo.zip", "dagger-subtask-p6(opt-pf, control-input)"),
    # PPO fine-tuned from the p = 2 DAgger model (--init-from; docs/RL.md, "Fine-tuning")
    ("baselines/models/ppo-finetune-p2/ppo.zip", "ppo-finetune-p2(opt-pf, control-input)"),
)
RL_MODELS = (
    ("baselines/models/ppo-p1/ppo.zip", "opt-pf", CI, None),
    ("baselines/models/rppo-p1/recurrentppo.zip", "raw", {}, None),
    ("baselines/models/ppo-p2/ppo.zip", "opt-pf", CI, "ppo-p2(opt-pf, control-input)"),
    # belief against memory at equal environment steps (3M each; docs/RL.md)
    ("baselines/models/ppo-p1-3m/ppo.zip", "opt-pf", CI, "ppo-3m-p1(opt-pf, control-input)"),
    ("baselines/models/rppo-p1-3m/recurrentppo.zip", "raw", {}, "recurrentppo-3m-p1(raw)"),
    ("baselines/models/ppo-p2-3m/ppo.zip", "opt-pf", CI, "ppo-3m-p2(opt-pf, control-input)"),
    ("baselines/models/rppo-p2-3m/recurrentppo.zip", "raw", {}, "recurrentppo-3m-p2(raw)"),
    # DAgger from the controller, then PPO (docs/RL.md, "DAgger from the controller")
    (
        "baselines/models/ppo-dagger-p1/ppo.zip",
        "opt-pf",
        CI,
        "ppo-dagger-p1(opt-pf, control-input)",
    ),
)


def _rl_methods() -> tuple[MethodSpec, ...]:
    out = [MethodSpec(estimator="opt-pf", estimator_kwargs=CI)]
    if importlib.util.find_spec("stable_baselines3") is None:
        print("regenerate: rl-v1 without its RL rows (install the rl extra)", file=sys.stderr)
        return tuple(out)
    for policy, est, kw, name in RL_MODELS:
        if not (ROOT / policy).is_file():
            print(f"regenerate: rl-v1 without {policy} (not trained here)", file=sys.stderr)
            continue
        out.append(MethodSpec(policy=policy, estimator=est, estimator_kwargs=kw, name=name))
    return tuple(out)


def _rl2_learned() -> list[tuple[MethodSpec, int]]:
    """rl-v2's learned rows, each with the p it was trained for (its sidecar's): a model
    runs on its own cell only (``run_suite(cells=...)``)."""
    if importlib.util.find_spec("stable_baselines3") is None:
        print("regenerate: rl-v2 without its RL rows (install the rl extra)", file=sys.stderr)
        return []
    out = []
    for policy, name in RL2_MODELS:
        path = ROOT / policy
        if not path.is_file():
            print(f"regenerate: rl-v2 without {policy} (not trained here)", file=sys.stderr)
            continue
        p = int(json.loads(path.with_suffix(".json").read_text())["env_kwargs"]["n_parts"])
        spec = MethodSpec(policy=policy, estimator="opt-pf", estimator_kwargs=CI, name=name)
        out.append((spec, p))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fresh", action="store_true", help="move the old records aside first")
    ap.add_argument(
        "--only",
        nargs="+",
        help="a subset: paper-extra withheld reproduce filters robust loop rl rl2 board",
    )
    args = ap.parse_args(argv)
    from leaderboard.publish import write_board
    from leaderboard.reproduce import WITHHELD_METHODS, reproduce
    from leaderboard.runner import run_suite

    os.chdir(ROOT)  # the example's path spec is relative to the repository
    if args.fresh and RESULTS.exists():
        old = RESULTS.with_name(f"results.old-{int(time.time())}")
        shutil.move(str(RESULTS), str(old))
        print(f"regenerate: old records moved to {old}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    steps = (
        "paper-extra", "withheld", "reproduce", "filters", "robust", "loop", "rl", "rl2", "board"
    )  # fmt: skip
    want = set(args.only or steps)
    fn = "leaderboard.evaluate:evaluate_episode"
    if "paper-extra" in want:
        s = run_suite("paper-v3", PAPER_EXTRA, fn, out_dir=RESULTS, workers=args.workers)
        print(f"regenerate: paper-v3 (extra rows): {s.ok} ok, {s.error} error")
    if "withheld" in want:  # before reproduce: its summary reads these records
        s = run_suite("withheld-v2", WITHHELD_METHODS, fn, out_dir=RESULTS, workers=args.workers)
        print(f"regenerate: withheld-v2: {s.ok} ok, {s.error} error, {s.timeout} timeout")
    if "reproduce" in want:  # runs its own methods (resumed when present), then summarises
        reproduce(RESULTS, workers=args.workers)
    runs: dict[str, tuple[str, Callable[[], tuple[MethodSpec, ...]]]] = {
        "filters": ("filters-v3", lambda: FILTERS),
        "robust": ("robust-v3", lambda: ROBUST),
        "loop": ("loop-v2", lambda: LOOP),
        "rl": ("rl-v1", _rl_methods),
        "rl2": ("rl-v2", lambda: RL2),
    }
    for key, (suite, methods) in runs.items():
        if key not in want:
            continue
        ms = methods()
        s = run_suite(suite, ms, fn, out_dir=RESULTS, workers=args.workers)
        print(f"regenerate: {suite}: {s.ok} ok, {s.error} error, {s.timeout} timeout")
    if "rl2" in want:
        for spec, p in _rl2_learned():
            cells = {"n_parts": p}
            s = run_suite("rl-v2", [spec], fn, out_dir=RESULTS, workers=args.workers, cells=cells)
            print(f"regenerate: rl-v2 {spec.label} (p = {p}): {s.ok} ok, {s.error} error")
    if "board" in want:
        figures = sorted((RESULTS / "figures").glob("fig*.png"))
        write_board(
            [RESULTS],
            out_md=ROOT / "leaderboard" / "LEADERBOARD.md",
            out_html=ROOT / "leaderboard" / "site" / "index.html",
            figures=figures,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
