"""Reinforcement-learning baselines (Stable-Baselines3): training and the policy adapter.

Needs the ``rl`` extra (``pip install 'parts-rearrange[rl]'``). :mod:`baselines.rl.features`
(belief observation, network features, shaping) depends only on numpy and Gymnasium;
:mod:`baselines.rl.train` and :mod:`baselines.rl.policy` import Stable-Baselines3 lazily.
"""

__all__ = ["features", "policy", "train"]
