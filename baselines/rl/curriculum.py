"""A training curriculum for p >= 2: some episodes start with one part already placed.

:class:`PrePlacedCurriculum` wraps the bare environment (below the estimator wrapper, so
that the filter sees the arrangement it is given). With probability ``prob`` a reset draws
an arrangement from the env's own generator settings and moves one part, chosen at random,
onto its goal: the episode is then a one-part task inside the p-part observation, which a
policy learns as fast as p = 1, while the other episodes keep the full task.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from parts_env.arrangement import Layout, sample_layout, validate_layout
from parts_env.env import side_stream

__all__ = ["PrePlacedCurriculum"]


class PrePlacedCurriculum(gym.Wrapper):
    """Start a fraction ``prob`` of the episodes with one part on its goal.

    Parameters
    ----------
    env : gymnasium.Env
        A ``PartsRearrange`` env (any wrappers below; the layout is set through
        ``reset(options={"layout": ...})``).
    prob : float
        Probability in ``[0, 1]`` that an episode starts with one part placed.

    Notes
    -----
    Randomness: the wrapper's own generator, seeded from the ``seed`` of a seeded reset
    (a child of ``SeedSequence(seed)`` that the env does not use), so a seeded reset gives
    the same episode every time. A reset with an explicit ``layout`` option passes through.
    ``info["preplaced"]`` names the placed part (``-1``: none).
    """

    def __init__(self, env: gym.Env, prob: float = 0.5) -> None:
        super().__init__(env)
        if not (0.0 <= float(prob) <= 1.0):
            raise ValueError(f"prob must be in [0, 1], got {prob!r}")
        self.prob = float(prob)
        self._rng = np.random.default_rng()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            # the env spawns three children of SeedSequence(seed); the fourth is ours
            self._rng = np.random.default_rng(side_stream(seed))
        if (options and "layout" in options) or self._rng.random() >= self.prob:
            obs, info = self.env.reset(seed=seed, options=options)
            info["preplaced"] = -1
            return obs, info
        base = self.env.unwrapped.base_task  # type: ignore[attr-defined]
        goals = base.goals_array if base.goals is not None else None
        layout = sample_layout(base, self._rng, goals=goals)
        j = int(self._rng.integers(base.n_parts))
        parts = np.array(layout.parts, dtype=float)
        parts[j] = layout.goals[j]
        try:
            placed = validate_layout(base, Layout(layout.robot, parts, layout.goals))
        except ValueError:  # the robot stands on that goal: keep the drawn arrangement
            placed, j = layout, -1
        obs, info = self.env.reset(seed=seed, options={**(options or {}), "layout": placed})
        info["preplaced"] = j
        return obs, info
