"""parts-rearrange: a Gymnasium environment for a disk robot rearranging disk parts.

``import parts_env`` registers ``PartsRearrange-v0``; ``gym.make("parts_env:PartsRearrange-v0")``
works without the import (Gymnasium imports the module before the colon).
"""

from __future__ import annotations

import gymnasium

from parts_env.arrangement import Layout, sample_layout
from parts_env.env import PartsRearrangeEnv, TrueState
from parts_env.task import Task, make_task

__all__ = [
    "Layout",
    "PartsRearrangeEnv",
    "Task",
    "TrueState",
    "__version__",
    "make_task",
    "sample_layout",
]

__version__ = "0.1.0"

ENV_ID = "PartsRearrange-v0"

if ENV_ID not in gymnasium.registry:
    # the env owns truncation (task.max_episode_steps scales with p): no TimeLimit here
    gymnasium.register(
        id=ENV_ID,
        entry_point="parts_env.env:PartsRearrangeEnv",
        kwargs={},
        max_episode_steps=None,
    )
