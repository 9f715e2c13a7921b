"""parts-rearrange: a Gymnasium environment for a disk robot rearranging disk parts.

``import parts_env`` registers ``PartsRearrange-v2`` (and the earlier dynamics ``-v1``, ``-v0``);
``gym.make("parts_env:PartsRearrange-v2")`` works without the import (Gymnasium imports the
module before the colon).
"""

from __future__ import annotations

import gymnasium

from parts_env.arrangement import Layout, sample_layout
from parts_env.env import PartsRearrangeEnv, TrueState
from parts_env.law import LawParams
from parts_env.task import Task, make_task

__all__ = [
    "LawParams",
    "Layout",
    "PartsRearrangeEnv",
    "Task",
    "TrueState",
    "__version__",
    "make_task",
    "sample_layout",
]

__version__ = "0.1.0"

#: The current environment id (free flight: the substeps where nothing can touch run in
#: closed form, the rest at a count set by the closing speed; docs/DESIGN.md, "Physics").
ENV_ID = "PartsRearrange-v2"
#: Session two's dynamics (every one of the 100 substeps in pymunk), kept so that its results
#: stay reproducible bit for bit; see CHANGELOG.md.
ENV_ID_V1 = "PartsRearrange-v1"
#: Round one's dynamics (a released part kept the carry's velocity and slid).
ENV_ID_V0 = "PartsRearrange-v0"

# the env owns truncation (task.max_episode_steps scales with p): no TimeLimit here
if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="parts_env.env:PartsRearrangeEnv",
        kwargs={},
        max_episode_steps=None,
    )
if ENV_ID_V1 not in gymnasium.registry:
    from parts_env.physics import PhysicsParams

    gymnasium.register(
        id=ENV_ID_V1,
        entry_point="parts_env.env:PartsRearrangeEnv",
        kwargs={"physics": PhysicsParams(free_flight=False)},
        max_episode_steps=None,
    )
if ENV_ID_V0 not in gymnasium.registry:
    from parts_env.physics import PhysicsParams

    gymnasium.register(
        id=ENV_ID_V0,
        entry_point="parts_env.env:PartsRearrangeEnv",
        kwargs={"physics": PhysicsParams(release_at_rest=False, free_flight=False)},
        max_episode_steps=None,
    )
