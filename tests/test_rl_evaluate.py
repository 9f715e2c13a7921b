"""``leaderboard.rl_evaluate`` on plain seeds runs the episode ``parts-bench episode`` runs."""

from __future__ import annotations

import json

import pytest

from leaderboard.cli import main as cli_main
from leaderboard.rl_evaluate import evaluate


@pytest.mark.parametrize("seed", [3])
def test_plain_seed_matches_the_episode_command(
    seed: int, capsys: pytest.CaptureFixture[str]
) -> None:
    """Same reset seed, same estimator stream (``side_stream``), same controller: the two
    entry points give the same episode, step for step."""
    res = evaluate("nav", suite=None, seeds=[seed], n_parts=1)
    ep = res["episodes"][0]
    argv = ["episode", "--parts", "1", "--noise", "medium", "--seed", str(seed)]
    argv += ["--estimator", "opt-pf", "--motion", "control-input"]
    assert cli_main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("steps", "success", "dry", "kh", "collisions"):
        assert ep[key] == printed[key], key
