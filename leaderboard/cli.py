"""``parts-bench``: the command line of parts-rearrange.

Subcommands
-----------
episode
    Run one episode of the analytic controller and print one JSON object with its metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["main"]


def _difficulty(value: str) -> str | float | None:
    if value.lower() in ("none", "null"):
        return None
    try:
        return float(value)
    except ValueError:
        return value


def _add_episode(sub: Any) -> None:
    p = sub.add_parser(
        "episode",
        help="run one episode of the analytic controller and print its metrics as JSON",
        description="Run one seeded episode of the navigation-function controller on raw "
        "observations and print one JSON object: success, steps, dry, kh, collisions, "
        "collisions_by_kind, difficulty (achieved; null for one part) and seed.",
    )
    p.add_argument("--parts", type=int, default=6, help="number of parts p (default 6)")
    p.add_argument(
        "--difficulty",
        type=_difficulty,
        default=None,
        help="easy | medium | hard | a float | none (default: medium for p >= 2)",
    )
    p.add_argument("--noise", default="medium", help="none | low | medium | high (default medium)")
    p.add_argument(
        "--noise-model",
        default="gaussian",
        choices=["gaussian", "student_t", "outliers"],
        help="measurement noise distribution (default gaussian)",
    )
    p.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    p.add_argument("--gif", default=None, metavar="PATH", help="write an animation here")
    p.add_argument(
        "--gif-every", type=int, default=4, help="keep every n-th frame in the GIF (default 4)"
    )
    p.set_defaults(func=_cmd_episode)


def _cmd_episode(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import parts_env  # noqa: F401  (registers the env)
    from baselines.nav import NavigationController
    from leaderboard.episode import run_episode

    noise: str | float = args.noise
    try:
        noise = float(args.noise)
    except ValueError:
        pass
    render_mode = "rgb_array" if args.gif else None
    if render_mode:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(
        "PartsRearrange-v0",
        n_parts=args.parts,
        difficulty=args.difficulty,
        noise=noise,
        noise_model=args.noise_model,
        render_mode=render_mode,
    )
    frames: list[Any] | None = [] if args.gif else None
    try:
        result = run_episode(
            env, NavigationController(), seed=args.seed, frames=frames, frame_every=args.gif_every
        )
    finally:
        env.close()
    if args.gif and frames:
        _write_gif(args.gif, frames, fps=max(1, round(10 / 1)))
    print(json.dumps(result.summary))
    return 0


def _write_gif(path: str, frames: list[Any], fps: int) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def build_parser() -> argparse.ArgumentParser:
    """The ``parts-bench`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="parts-bench",
        description="parts-rearrange: environment, estimators and benchmark harness.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_episode(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``parts-bench`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, TypeError) as exc:
        print(f"parts-bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
