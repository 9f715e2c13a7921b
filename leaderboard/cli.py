"""``parts-bench``: the command line of parts-rearrange.

Subcommands
-----------
episode
    Run one episode of a method and print one JSON object with its metrics.
run
    Run a method on a benchmark suite, one JSON record per episode.
board
    Build the leaderboard from records.
reproduce
    Reproduce the paper's experiments (paper-v3 and crlb-v3): figures and summary.md.
train
    Train a Stable-Baselines3 policy (the ``rl`` extra).
zoo-sidecar
    Write the metadata sidecar of a model trained with rl-zoo3, from the zoo's run folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from parts_env.task import parse_difficulty, parse_noise

__all__ = ["main"]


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
        type=parse_difficulty,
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
    _add_method_flags(p)
    p.add_argument("--gif", default=None, metavar="PATH", help="write an animation here")
    p.add_argument(
        "--video",
        default=None,
        metavar="PATH.mp4",
        help="write the animation as an MP4 (needs the video extra: pip install -e '.[video]')",
    )
    p.add_argument(
        "--gif-every", type=int, default=4, help="keep every n-th frame in the GIF (default 4)"
    )
    p.set_defaults(func=_cmd_episode)


def _add_method_flags(p: argparse.ArgumentParser) -> None:
    """The flags that name a method (policy + estimator), shared by every command."""
    p.add_argument(
        "--policy",
        default="nav",
        help="nav (the analytic controller) | module:Class | path/file.py:Class | a saved "
        "SB3 model (.zip) | an rl-zoo3 run folder (default nav)",
    )
    p.add_argument(
        "--estimator",
        default=None,
        help="raw | kalman | sir-pf | opt-pf | module:Class | path/file.py:Class "
        "(default: raw observations)",
    )
    p.add_argument(
        "--estimator-kwargs",
        default=None,
        metavar="JSON",
        help="keyword arguments of the estimator as JSON, e.g. '{\"n_particles\": 1000}'",
    )
    p.add_argument(
        "--policy-kwargs",
        default=None,
        metavar="JSON",
        help="keyword arguments of the policy as JSON, e.g. '{\"stop\": false}'",
    )
    p.add_argument(
        "--particles", type=int, default=None, help="shorthand for estimator kwarg n_particles"
    )
    p.add_argument(
        "--motion",
        choices=["control-input", "closed-loop"],
        default=None,
        help="shorthand for estimator kwarg motion (particle filters)",
    )
    p.add_argument("--name", default=None, help="board label (default policy(estimator, ...))")


def _method(args: argparse.Namespace) -> Any:
    """The MethodSpec named by the method flags."""
    from leaderboard.records import MethodSpec

    kwargs = _json_object(args.estimator_kwargs, "--estimator-kwargs")
    policy_kwargs = _json_object(args.policy_kwargs, "--policy-kwargs")
    if args.particles is not None:
        kwargs["n_particles"] = args.particles
    if args.motion is not None:
        kwargs["motion"] = args.motion
    estimator = args.estimator or "raw"
    if kwargs and args.estimator is None:
        raise ValueError("estimator options need --estimator NAME")
    return MethodSpec(
        policy=args.policy,
        estimator=estimator,
        estimator_kwargs=kwargs,
        policy_kwargs=policy_kwargs,
        name=args.name,
    )


def _json_object(text: str | None, flag: str) -> dict[str, Any]:
    """A flag's JSON object (``{}`` when the flag is absent)."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{flag} must be a JSON object: {exc}") from exc
    if not isinstance(value, dict):
        raise ValueError(f"{flag} must be a JSON object, got {type(value).__name__}")
    return value


def _cmd_episode(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import parts_env  # noqa: F401  (registers the env)
    from leaderboard.episode import run_episode
    from leaderboard.methods import build_estimator, build_policy
    from parts_env.env import side_stream

    noise = parse_noise(args.noise)
    want_frames = bool(args.gif or args.video)
    if args.video:
        _check_video_writer()
    render_mode = "rgb_array" if want_frames else None
    if render_mode:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(
        "PartsRearrange-v2",
        n_parts=args.parts,
        difficulty=args.difficulty,
        noise=noise,
        noise_model=args.noise_model,
        render_mode=render_mode,
    )
    frames: list[Any] | None = [] if want_frames else None
    method = _method(args)
    try:
        policy = build_policy(method.policy, dict(method.policy_kwargs))
        estimator = None
        if args.estimator is not None:
            estimator = build_estimator(method.estimator, dict(method.estimator_kwargs), env)
        rng = np.random.default_rng(side_stream(args.seed))
        result = run_episode(
            env,
            policy,
            estimator,
            seed=args.seed,
            estimator_rng=rng,
            frames=frames,
            frame_every=args.gif_every,
        )
    finally:
        env.close()
    fps = max(1, round(env.metadata.get("render_fps", 10) / args.gif_every))
    if args.gif and frames:
        _write_gif(args.gif, frames, fps=fps)
    if args.video and frames:
        _write_video(args.video, frames, fps=fps)
    summary = dict(result.summary)
    if estimator is not None:
        summary["method"] = method.label
    print(json.dumps(summary))
    return 0


def _add_run(sub: Any) -> None:
    from leaderboard.suites import list_suites

    p = sub.add_parser(
        "run",
        help="run a method on a benchmark suite, appending one JSON record per episode",
        description="Run one method on every episode of a suite (a shipped one: "
        f"{', '.join(list_suites())}; or a TOML path). Records are appended atomically to "
        "OUT/SUITE-SPLIT.jsonl; a killed run resumes where it stopped.",
    )
    p.add_argument("--suite", required=True, help="suite name or TOML path")
    p.add_argument(
        "--quick",
        action="store_true",
        help="the suite's quick subset (the full run's first arrangements, same episodes)",
    )
    _add_method_flags(p)
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--executor", default=None, metavar="dask://HOST:PORT", help="run on a Dask cluster"
    )
    p.add_argument("--out", default="results", help="records folder (default results/)")
    p.add_argument("--split", default="dev", choices=["dev", "test"])
    p.add_argument(
        "--entropy",
        default=None,
        help="root entropy of the test split (or $PARTS_BENCH_TEST_ENTROPY); never stored",
    )
    p.add_argument("--retry-errors", action="store_true", help="rerun error/timeout records")
    p.add_argument(
        "--cell",
        action="append",
        type=_cell_value,
        default=None,
        metavar="KEY=VALUE",
        help="only the episodes of the cells with this value (repeatable), e.g. n_parts=2 "
        "for a policy trained for two parts",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_run)


def _cell_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key or not value:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. n_parts=2), got {text!r}")
    return key, value


def _cmd_run(args: argparse.Namespace) -> int:
    from leaderboard.runner import dask_executor, run_suite
    from leaderboard.suites import load_suite

    suite = load_suite(args.suite, quick=args.quick)
    kw: dict[str, Any] = dict(
        out_dir=args.out,
        split=args.split,
        entropy=args.entropy,
        workers=args.workers,
        retry_errors=args.retry_errors,
        progress=not args.no_progress,
        cells=dict(args.cell or []),
    )
    methods = [_method(args)]
    fn = "leaderboard.evaluate:evaluate_episode"
    try:
        if args.executor:
            with dask_executor(args.executor) as ex:
                summary = run_suite(suite, methods, fn, executor=ex, **kw)
        else:
            summary = run_suite(suite, methods, fn, **kw)
    except RuntimeError as exc:
        print(f"parts-bench: {exc}; rerun the same command to resume", file=sys.stderr)
        return 1
    print(json.dumps(dataclasses.asdict(summary), default=str))
    failed = summary.error + summary.timeout
    if failed:
        ran = summary.ok + failed
        print(
            f"parts-bench: {failed} of {ran} episodes failed ({summary.error} errors, "
            f"{summary.timeout} timeouts); their messages are in {summary.path}",
            file=sys.stderr,
        )
        return 1
    return 0


def _add_board(sub: Any) -> None:
    p = sub.add_parser(
        "board",
        help="derive the leaderboard (markdown and a static site) from records",
        description="Build LEADERBOARD.md and site/index.html from the records only.",
    )
    p.add_argument("records", nargs="*", default=["results"], help="record files or folders")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="write DIR/LEADERBOARD.md and DIR/site/index.html (default: next to the first "
        "records folder, or the folder of the first records file)",
    )
    p.add_argument("--out-md", default=None, help="the markdown file (overrides --out)")
    p.add_argument("--out-html", default=None, help="the page (overrides --out)")
    p.add_argument("--figures", nargs="*", default=[], help="PNG files to embed in the site")
    p.add_argument(
        "--verify",
        type=int,
        default=0,
        metavar="K",
        help="re-run K random records of every method on every suite first and leave out "
        "(and name) the methods whose records do not reproduce",
    )
    p.add_argument(
        "--suite-file",
        nargs="*",
        default=[],
        metavar="TOML",
        help="suite files of records whose suite is not shipped (for --verify)",
    )
    p.set_defaults(func=_cmd_board)


def _cmd_board(args: argparse.Namespace) -> int:
    from leaderboard.publish import write_board
    from leaderboard.records import read_records

    paths = args.records or ["results"]
    first = Path(paths[0])
    out = Path(args.out) if args.out else (first if first.is_dir() else first.parent)
    out_md = args.out_md or str(out / "LEADERBOARD.md")
    out_html = args.out_html or str(out / "site" / "index.html")
    refused: list[dict[str, Any]] = []
    if args.verify:
        from leaderboard.verify import verify_records

        refused = verify_records(
            read_records(paths).records,
            args.verify,
            progress=lambda line: print(line, file=sys.stderr),
            suite_files=args.suite_file,
        )
    board = write_board(
        paths, out_md=out_md, out_html=out_html, figures=args.figures, refused=refused
    )
    n = len(getattr(board, "rows", []))
    print(f"wrote {out_md} and {out_html} ({n} rows)")
    for r in refused:
        print(f"refused: {r['label']} on {r['suite']}: {r['reason']}", file=sys.stderr)
    return 1 if refused else 0


def _check_video_writer() -> None:
    """Fail before the episode runs when the video extra is missing."""
    try:
        import moviepy  # noqa: F401
    except ImportError as exc:
        raise SystemExit(
            "parts-bench: --video needs moviepy: pip install -e '.[video]' (or pip install "
            "'moviepy>=2,<3')"
        ) from exc


def _write_video(path: str, frames: list[Any], fps: int) -> None:
    """``frames`` (H, W, 3) uint8 as an H.264 MP4 (moviepy's bundled ffmpeg)."""
    from moviepy import ImageSequenceClip

    h, w = frames[0].shape[:2]  # H.264 wants even sides
    frames = [np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") for f in frames]
    ImageSequenceClip(list(frames), fps=fps).write_videofile(
        path, codec="libx264", audio=False, logger=None
    )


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
    from baselines.rl.train import add_train_parser

    add_train_parser(sub)
    from baselines.rl.zoo import add_zoo_parser

    add_zoo_parser(sub)
    _add_run(sub)
    _add_board(sub)
    from leaderboard.reproduce import add_reproduce_parser

    add_reproduce_parser(sub)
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
