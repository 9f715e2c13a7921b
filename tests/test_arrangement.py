"""Difficulty formula and the seeded layout generator."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from parts_env.arrangement import (
    Layout,
    difficulty,
    difficulty_range,
    sample_goals,
    sample_layout,
    validate_layout,
)
from parts_env.task import make_task


def _difficulty_by_hand(goals: np.ndarray, radii: np.ndarray) -> float:
    """The seed's §5 formula written plainly (plus reading, natural log)."""
    log_beta = 0.0
    pairs = list(itertools.combinations(range(len(goals)), 2))
    for i, j in pairs:
        d2 = (goals[i][0] - goals[j][0]) ** 2 + (goals[i][1] - goals[j][1]) ** 2
        log_beta += math.log(d2 - (radii[i] + radii[j]) ** 2)
    return 100.0 * len(pairs) / log_beta


def test_difficulty_matches_formula() -> None:
    rng = np.random.default_rng(3)
    for p in (2, 3, 6):
        goals = rng.random((p, 2)) * 30
        radii = 0.5 + rng.random(p)
        if (
            min(
                np.hypot(*(goals[i] - goals[j])) - radii[i] - radii[j]
                for i, j in itertools.combinations(range(p), 2)
            )
            < 0.5
        ):
            continue
        assert difficulty(goals, radii) == pytest.approx(_difficulty_by_hand(goals, radii))
    assert difficulty([[1.0, 1.0]], [1.0]) is None
    assert difficulty([[0.0, 0.0], [1.0, 0.0]], [1.0, 1.0]) == math.inf  # overlapping


def test_hexagon_reference_from_paper_notes() -> None:
    # docs/MODEL.md §1.2: a regular hexagon of unit disks has difficulty 30 at side 4.01
    ang = np.arange(6) * np.pi / 3
    hexagon = 4.01 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert difficulty(hexagon, np.ones(6)) == pytest.approx(30.0, abs=0.05)


@pytest.mark.parametrize("p", [2, 3, 6])
@pytest.mark.parametrize("level", ["easy", "medium", "hard"])
def test_generator_hits_difficulty_without_overlaps(p: int, level: str) -> None:
    task = make_task(p, difficulty=level)
    rng = np.random.default_rng(7)
    for _ in range(20):
        layout = sample_layout(task, rng)
        achieved = _difficulty_by_hand(layout.goals, task.radii)
        assert abs(achieved - task.difficulty) <= 0.05
        validate_layout(task, layout)  # no overlaps, inside the workspace
        assert layout.robot.shape == (3,) and -np.pi < layout.robot[2] <= np.pi


def test_generator_is_seeded() -> None:
    task = make_task(6, difficulty="hard")
    a = sample_layout(task, np.random.default_rng(11))
    b = sample_layout(task, np.random.default_rng(11))
    c = sample_layout(task, np.random.default_rng(12))
    np.testing.assert_array_equal(a.parts, b.parts)
    np.testing.assert_array_equal(a.goals, b.goals)
    assert not np.array_equal(a.parts, c.parts)


def test_unreachable_difficulty_names_the_range() -> None:
    lo, hi = difficulty_range(make_task(6))
    assert 10 < lo < 23 and 30 < hi < 100
    with pytest.raises(ValueError, match=r"difficulty 200.0 cannot be reached.*reachable range"):
        sample_goals(make_task(6, difficulty=200.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="cannot be reached"):
        sample_goals(make_task(6, difficulty=5.0), np.random.default_rng(0))


def test_one_part_free_goal_in_centre() -> None:
    task = make_task(1)
    g = sample_goals(task, np.random.default_rng(0))
    assert g.shape == (1, 2) and np.all((g > 3) & (g < 27))


def test_validate_layout_errors() -> None:
    task = make_task(2).replace(goals=((12.0, 15.0), (18.0, 15.0)))
    good = {"robot": [5.0, 5.0], "parts": [[10.0, 25.0], [20.0, 25.0]]}
    layout = validate_layout(task, good)
    assert isinstance(layout, Layout) and layout.robot[2] == 0.0
    with pytest.raises(ValueError, match="robot and part 0 overlap"):
        validate_layout(task, {"robot": [10.0, 24.0], "parts": good["parts"]})
    with pytest.raises(ValueError, match=r"part 1 .* outside the workspace"):
        validate_layout(task, {"robot": [5.0, 5.0], "parts": [[10.0, 25.0], [29.5, 25.0]]})
    with pytest.raises(ValueError, match=r"parts must have shape \(2, 2\)"):
        validate_layout(task, {"robot": [5.0, 5.0], "parts": [[10.0, 25.0]]})
    with pytest.raises(ValueError, match="unknown layout key"):
        validate_layout(task, {**good, "walls": []})
    with pytest.raises(ValueError, match="must be finite"):
        validate_layout(task, {"robot": [np.nan, 5.0], "parts": good["parts"]})


def test_targeted_goals_have_a_documented_part_limit() -> None:
    """p > MAX_TARGETED_PARTS fails at once with the limit and the fix (it used to hang in
    the shape sampler); p = 13 with fixed goals still runs."""
    from parts_env.arrangement import MAX_TARGETED_PARTS
    from parts_env.env import PartsRearrangeEnv

    assert MAX_TARGETED_PARTS == 12
    with pytest.raises(ValueError, match=r"at most 12 parts.*n_parts=13.*goals="):
        sample_goals(make_task(13, difficulty=26.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"at most 12 parts.*n_parts=50"):
        PartsRearrangeEnv(n_parts=50)
    goals = tuple((3.0 + 4.0 * (i % 5), 5.0 + 5.0 * (i // 5)) for i in range(13))
    env = PartsRearrangeEnv(n_parts=13, goals=goals, noise="none")
    obs, _ = env.reset(seed=1)
    assert obs["desired_goal"].shape == (26,)
