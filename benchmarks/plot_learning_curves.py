"""Learning curves of trained models from their JSON sidecars (the periodic evaluations).

Every model ``parts-bench train`` writes has a sidecar ``ALGO.json`` whose ``evaluations``
hold the timesteps, mean reward and success of each periodic evaluation
(``--eval-freq``/``--eval-episodes``, on the training seeds). This script draws success
against environment steps, one line per model, one panel per ``--panel`` group, and prints
the numbers it drew.

Example (the belief-against-memory comparison of docs/RL.md)::

    M=baselines/models
    python benchmarks/plot_learning_curves.py --out docs/img/belief-vs-memory.png \\
        --panel "p = 1" $M/ppo-p1-3m/ppo.json $M/rppo-p1-3m/recurrentppo.json \\
        --panel "p = 2" $M/ppo-p2-3m/ppo.json $M/rppo-p2-3m/recurrentppo.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")


def _curve(path: Path) -> tuple[str, list[int], list[float]]:
    """``(label, timesteps, success)`` of one sidecar; a ``ValueError`` names what is missing."""
    meta: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    ev = meta.get("evaluations")
    if not ev or ev.get("success") is None:
        raise ValueError(f"{path}: no periodic evaluations with success (train with --eval-freq)")
    label = f"{meta.get('label', path.stem)}, {meta.get('steps', '?'):,} steps"
    return label, list(ev["timesteps"]), [float(s) for s in ev["success"]]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--panel",
        nargs="+",
        action="append",
        required=True,
        metavar=("TITLE", "SIDECAR"),
        help="a panel title followed by the sidecars (ALGO.json) drawn in it",
    )
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    args = ap.parse_args(argv)
    import matplotlib.pyplot as plt

    panels = [(p[0], [Path(s) for s in p[1:]]) for p in args.panel]
    for title, files in panels:
        if not files:
            ap.error(f"--panel {title!r} names no sidecar")
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 3.8), squeeze=False)
    for ax, (title, files) in zip(axes[0], panels, strict=True):
        print(title)
        for f in files:
            label, steps, success = _curve(f)
            ax.plot([s / 1e6 for s in steps], success, marker=".", label=label)
            pts = ", ".join(f"{s / 1e6:.1f}M: {v:.2f}" for s, v in zip(steps, success, strict=True))
            print(f"  {label}: {pts}")
        ax.set_title(title)
        ax.set_xlabel("environment steps (millions)")
        ax.set_ylabel("evaluation success")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
