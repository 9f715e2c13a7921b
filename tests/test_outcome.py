"""How an episode ended (leaderboard.outcome): run_episode's outcome, the records, the board."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import parts_env  # noqa: F401  (registers the env)
from leaderboard.board import build_board, render_markdown
from leaderboard.episode import run_episode
from leaderboard.evaluate import score
from leaderboard.outcome import (
    OUTCOMES,
    episode_outcome,
    fmt_share,
    outcome_counts,
    record_outcome,
    truncation_dominated,
)
from leaderboard.records import MethodSpec, make_record
from leaderboard.site import render_site
from parts_env.env import PartsRearrangeEnv

IDLE = np.zeros(4, dtype=np.float32)


class Idle:
    """Does nothing; reports ``done`` after ``stop_after`` actions (never when None)."""

    def __init__(self, stop_after: int | None = None, gave_up: bool | None = None) -> None:
        self.stop_after = stop_after
        self._gave_up = gave_up
        self.calls = 0

    def reset(self, obs: Any, task: Any) -> None:
        self.calls = 0

    def act(self, estimate: Any, obs: Any) -> np.ndarray:
        self.calls += 1
        return IDLE

    @property
    def done(self) -> bool:
        return self.stop_after is not None and self.calls > self.stop_after


class GivesUp(Idle):
    """Like :class:`Idle`, and says it gave up (the controller's ``gave_up`` property)."""

    @property
    def gave_up(self) -> bool:
        return self.done


class AlwaysGaveUp(Idle):
    """``gave_up`` true from the start, but never ``done``: the env ends the episode."""

    gave_up = True


def _env(**kw: Any) -> Any:
    return gym.make("PartsRearrange-v2", n_parts=1, noise="none", **kw)


def test_policy_stop() -> None:
    env = _env()
    r = run_episode(env, Idle(stop_after=3), seed=0)
    env.close()
    assert r.outcome == "policy_stop" and r.summary["outcome"] == "policy_stop"
    assert r.summary["policy_done"] is True and r.steps == 3
    assert not r.success and not r.truncated


def test_give_up() -> None:
    env = _env()
    r = run_episode(env, GivesUp(stop_after=2), seed=0)
    env.close()
    assert r.outcome == "give_up" and r.summary["outcome"] == "give_up"
    assert r.summary["policy_done"] is True and r.steps == 2


def test_truncated_by_the_step_limit() -> None:
    env = _env(max_episode_steps=5)  # a TimeLimit on top of the env's own limit
    r = run_episode(env, Idle(), seed=0)
    assert r.outcome == "truncated" and r.summary["outcome"] == "truncated"
    assert r.truncated and r.steps == 5 and r.summary["policy_done"] is False
    # gave_up without done does not stop the episode: still the env's truncation
    r = run_episode(env, AlwaysGaveUp(), seed=0)
    env.close()
    assert r.outcome == "truncated" and r.steps == 5


def test_truncated_by_the_envs_own_limit() -> None:
    env = PartsRearrangeEnv(n_parts=1, noise="none")
    r = run_episode(env, Idle(), seed=0)
    env.close()
    assert r.outcome == "truncated" and r.steps == env.task.max_episode_steps


def _at_goal_layout(env: PartsRearrangeEnv) -> dict[str, Any]:
    """A layout with the part already on its goal (and the robot clear of it)."""
    for seed in range(50):
        env.reset(seed=seed)
        st = env.true_state()
        goals = env.task.goals_array
        layout = {"robot": st.robot.tolist(), "parts": goals.tolist(), "goals": goals.tolist()}
        try:
            env.reset(seed=seed, options={"layout": layout})
        except ValueError:
            continue
        return layout
    raise AssertionError("no seed gave a valid at-goal layout")


def test_success_when_the_env_terminates() -> None:
    env = PartsRearrangeEnv(n_parts=1, noise="none")
    layout = _at_goal_layout(env)
    # the policy would stop later, but the env terminates on its first step
    r = run_episode(env, GivesUp(stop_after=10), seed=0, options={"layout": layout})
    assert r.outcome == "success" and r.summary["outcome"] == "success"
    assert r.success and r.steps == 1 and r.summary["policy_done"] is False
    # the record's metrics carry it (evaluate.score copies the summary)
    metrics = score(r, env.task, {})
    env.close()
    assert metrics["outcome"] == "success"


def test_eq9_records_carry_an_outcome() -> None:
    from leaderboard.eq9 import simulate_eq9

    env = PartsRearrangeEnv(n_parts=1, noise="medium")
    env.reset(seed=3)
    st = env.true_state()

    class Stay:
        def reset(self, obs: Any, task: Any, *, rng: Any) -> Any:
            return self.step(None, obs)

        def step(self, action: Any, obs: Any) -> Any:
            from estimators.base import Estimate

            flat = obs["observation"].astype(float)
            return Estimate(
                robot_mean=flat[:3],
                robot_cov=np.eye(3),
                parts_mean=flat[5:].reshape(1, 2),
                parts_cov=np.eye(2)[None],
            )

    rng = np.random.default_rng
    out = simulate_eq9(
        env.task,
        st.robot,
        st.parts,
        Stay(),
        meas_rng=rng(0),
        act_rng=rng(1),
        estimator_rng=rng(2),
        max_steps=3,
    )
    env.close()
    assert out["outcome"] == ("success" if out["success"] else "truncated")
    assert out["outcome"] == "truncated"  # three steps do not place a part


def test_outcome_rules_and_old_records() -> None:
    assert episode_outcome(terminated=True, truncated=True, policy_done=False) == "success"
    assert episode_outcome(terminated=False, truncated=True, policy_done=True) == "policy_stop"
    assert (
        episode_outcome(terminated=False, truncated=False, policy_done=True, gave_up=True)
        == "give_up"
    )
    assert episode_outcome(terminated=False, truncated=True, policy_done=False) == "truncated"
    with pytest.raises(ValueError, match="did not end"):
        episode_outcome(terminated=False, truncated=False, policy_done=False)
    # records written before the field existed
    assert record_outcome({"success": True, "policy_done": False}) == "success"
    assert record_outcome({"success": False, "policy_done": True}) == "policy_stop"
    assert record_outcome({"success": False, "policy_done": False, "steps": 1300}) == "truncated"
    assert record_outcome({"success": False, "steps": 500}) == "truncated"  # eq. 9 records
    assert record_outcome({"success": False, "outcome": "give_up"}) == "give_up"
    assert record_outcome({"rmse_robot": 1.0}) is None and record_outcome({}) is None
    assert fmt_share(28, 30) == "93 % (28/30)" and fmt_share(0, 0) == "– (0/0)"
    c = outcome_counts(
        [
            {"status": "ok", "metrics": {"outcome": "truncated"}},
            {"status": "ok", "metrics": {"success": False}},
            {"status": "ok", "metrics": {"outcome": "success"}},
            {"status": "error", "metrics": {}},
        ]
    )
    assert c["n"] == 3 and c["truncated"] == 2 and c["success"] == 1 and truncation_dominated(c)
    assert not truncation_dominated({"n": 4, "truncated": 2})


# --------------------------------------------------------------------------- board
VERSIONS = {"package": "0", "numpy": "0", "gymnasium": "0", "pymunk": "0", "python": "3"}
RAW = MethodSpec("nav", "raw")
KF = MethodSpec("nav", "kalman")


def _rec(
    method: MethodSpec, index: int, noise: str, metrics: dict[str, Any] | None, status: str = "ok"
) -> dict[str, Any]:
    return make_record(
        suite="toy-v1",
        suite_version=1,
        split="dev",
        method=method,
        episode={
            "index": index,
            "cell": {"n_parts": 1, "noise": noise},
            "arrangement": index,
            "replicate": 0,
            "reference": False,
            "seed_key": [0, index, 0],
        },
        seeds={"spawn_key": [0, index, 0]},
        metrics=metrics,
        status=status,
        message=None if status == "ok" else "boom",
        wall_time=0.1,
        versions_=VERSIONS,
    )


def _m(outcome: str | None, **old: Any) -> dict[str, Any]:
    m: dict[str, Any] = {"dry": 1.0, "kh": 0.5, "success": outcome == "success", "steps": 10}
    if outcome is not None:
        m["outcome"] = outcome
    m.update(old)
    return m


def board_records() -> list[dict[str, Any]]:
    """toy-v1: at low noise raw ends 2 success, 1 policy stop, 1 truncated (+1 error) and
    kalman 3 give up, 1 truncated; at high noise both are truncated 3 of 4 (old records
    without ``outcome`` among them)."""
    recs = []
    low = {
        RAW: ["success", "success", "policy_stop", "truncated"],
        KF: ["give_up", "give_up", "give_up", "truncated"],
    }
    for m, outs in low.items():
        recs += [_rec(m, i, "low", _m(o)) for i, o in enumerate(outs)]
    recs.append(_rec(RAW, 4, "low", None, status="error"))
    for m in (RAW, KF):
        recs += [_rec(m, 10 + i, "high", _m("truncated")) for i in range(2)]
        recs.append(_rec(m, 12, "high", _m(None, policy_done=False)))  # old: truncated
        recs.append(_rec(m, 13, "high", _m(None, policy_done=True)))  # old: policy stop
    return recs


def test_board_outcome_shares_per_cell() -> None:
    board = build_board(board_records(), n_boot=200)
    md = render_markdown(board)
    assert "### How episodes ended (outcome shares per cell)" in md
    head = "| cell | method | split | n | success | policy stop | give up | truncated | failed |"
    assert head in md
    assert (
        "| noise=low | nav(raw) | dev | 4 | 50 % (2/4) | 25 % (1/4) | 0 % (0/4) | 25 % (1/4) | 1 |"
        in md
    )
    assert (
        "| noise=low | nav(kalman) | dev | 4 | 0 % (0/4) | 0 % (0/4) | 75 % (3/4) | "
        "25 % (1/4) | 0 |" in md
    )
    for label in ("nav(raw)", "nav(kalman)"):
        assert (
            f"| noise=high | {label} | dev | 4 | 0 % (0/4) | 25 % (1/4) | 0 % (0/4) | "
            "75 % (3/4) † | 0 |" in md
        )
    # the failure table still counts the error record on its own
    assert "### Episodes and failures per method" in md
    assert md.index("How episodes ended") < md.index("Episodes and failures per method")
    entries = {(e["cell"], e["label"]): e for e in board.outcomes}
    e = entries[("noise=low", "nav(raw)")]
    assert (e["n"], e["failed"], e["success"], e["policy_stop"], e["truncated"]) == (4, 1, 2, 1, 1)
    assert sum(e[o] for o in OUTCOMES) == e["n"]
    page = render_site(board)
    assert "<h3>How episodes ended (outcome shares per cell)</h3>" in page
    assert (
        "<td>noise=low</td><td>nav(raw)</td><td>dev</td><td>4</td><td>50 % (2/4)</td>"
        "<td>25 % (1/4)</td><td>0 % (0/4)</td><td>25 % (1/4)</td><td>1</td>" in page
    )
    assert "<td>75 % (3/4)</td>" in page and "<td>75 % (3/4) †</td>" in page


def test_metric_rows_of_truncation_dominated_cells_are_marked() -> None:
    """A method whose episodes in a cell mostly ran to the step limit has its metric rows
    there marked († after the label, and the note above the tables), on the board and the
    site; its rows in the other cells are not."""
    board = build_board(board_records(), n_boot=200)
    md = render_markdown(board)
    rows = [line for line in md.splitlines() if line.startswith("| noise=")]
    dry = [r for r in rows if "| dev |" in r and " [" in r]  # metric rows (CIs)
    high = [r for r in dry if r.startswith("| noise=high |")]
    low = [r for r in dry if r.startswith("| noise=low |")]
    assert high and all(("nav(raw) †" in r) or ("nav(kalman) †" in r) for r in high)
    assert low and not any("†" in r for r in low)
    assert "† after a method: more than half of its episodes" in md
    page = render_site(board)
    assert "nav(raw) †" in page and "† after a method: more than half" in page
    # without a dominated cell there is neither a mark nor the note
    calm = [r for r in board_records() if r["episode"]["cell"]["noise"] == "low"]
    md_low = render_markdown(build_board(calm, n_boot=200))
    assert "† after a method" not in md_low
