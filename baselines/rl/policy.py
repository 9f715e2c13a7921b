"""A trained Stable-Baselines3 model as a :class:`baselines.Policy` (the policy protocol of
docs/DESIGN.md, "Key interfaces").

The harness feeds a policy the estimate of the method's estimator; :class:`SB3Policy` builds
from it the observation dict that :class:`estimators.wrapper.EstimatorWrapper` would have
produced during training (:func:`baselines.rl.features.belief_observation`), maps it to the
network input (:func:`baselines.rl.features.features`) and calls ``model.predict``
(deterministic by default). A recurrent model keeps its LSTM state across ``act`` calls;
``reset`` clears it.

Each model ``DIR/ALGO.zip`` has a JSON sidecar ``DIR/ALGO.json`` written by
:func:`baselines.rl.train.train` (algorithm, estimator and its kwargs, env settings, seed,
steps, CPU time); :func:`load_policy` reads both. A model trained with rl-zoo3 has no
sidecar: :func:`read_metadata` builds it from the zoo's run folder
(:func:`baselines.rl.zoo.zoo_metadata`), and a run that normalised observations
(``normalize``) has its ``VecNormalize`` statistics applied to the features.

Examples
--------
>>> from baselines.rl.policy import load_policy          # doctest: +SKIP
>>> pol = load_policy("runs/ppo-p1/ppo.zip")             # doctest: +SKIP
>>> pol.label, pol.estimator, pol.estimator_kwargs       # doctest: +SKIP
('ppo(opt-pf, control-input)', 'opt-pf', {'motion': 'control-input'})
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.rl.features import belief_observation, features
from parts_env.spaces import make_observation_space
from parts_env.task import Task

__all__ = ["SB3Policy", "load_policy", "read_metadata", "sidecar_path"]


def sidecar_path(model_path: str | os.PathLike[str]) -> Path:
    """``DIR/ALGO.json`` beside ``DIR/ALGO.zip``."""
    p = Path(model_path)
    if p.suffix != ".zip":
        p = p.with_name(p.name + ".zip") if not p.is_file() else p
    return p.with_suffix(".json")


def read_metadata(model_path: str | os.PathLike[str]) -> dict[str, Any]:
    """The sidecar of a saved model, or the metadata of an rl-zoo3 run.

    ``DIR/ALGO.json`` when it exists; else, for a model in an rl-zoo3 run folder (or the
    folder itself), :func:`baselines.rl.zoo.zoo_metadata` of the zoo's ``config.yml`` and
    ``args.yml``.

    Raises
    ------
    ValueError
        Neither a sidecar nor a zoo run (the message names both and the fixes), or a zoo
        run the adapter cannot feed.
    """
    return _model_and_metadata(model_path)[1]


def _model_and_metadata(model_path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    """The model file and its metadata (the sidecar's, else the zoo run's)."""
    side = sidecar_path(model_path)
    if side.is_file():
        meta: dict[str, Any] = json.loads(side.read_text())
        return side.with_suffix(".zip"), meta
    from baselines.rl.zoo import find_zoo_run, zoo_metadata

    run = find_zoo_run(model_path)
    if run is None:
        raise ValueError(
            f"no metadata sidecar {str(side)!r} beside the model {str(model_path)!r}, and "
            f"{str(side.parent)!r} is not an rl-zoo3 run folder (no ENV/config.yml and "
            "ENV/args.yml); models saved by 'parts-bench train' have a sidecar (algo, "
            "estimator, env settings); for an rl-zoo3 model pass the zoo's run folder "
            "(logs/ppo/PartsRearrange-v2_1) or a .zip in it, or write the sidecar there "
            "with 'parts-bench zoo-sidecar RUN' and keep it beside the model"
        )
    return run.model, zoo_metadata(run)


class SB3Policy:
    """A saved SB3 model behind the :class:`baselines.Policy` protocol.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        PPO, SAC or RecurrentPPO trained on :func:`~baselines.rl.features.features`.
    metadata : dict
        The sidecar (``algo``, ``estimator``, ``estimator_kwargs``, ``env_kwargs``, ...).
    deterministic : bool
        Use the mean action (default) instead of sampling.
    done_tol : float, optional
        If given, :attr:`done` turns True once every part's *estimate* is within
        ``done_tol`` of its goal (the harness then stops the episode, as it does when the
        analytic controller declares its ``t_f``; ``0.15 = release_fraction · goal_tol`` is
        the controller's own release rule). Default None: the policy never stops itself and
        the episode ends by the env (true success, or truncation at ``800 + 500 p`` steps).
    obs_normalizer : stable_baselines3.common.vec_env.VecNormalize, optional
        Statistics of a run trained with ``VecNormalize`` (rl-zoo3's ``normalize``): its
        ``normalize_obs`` is applied to the features before ``model.predict``. Default
        None (the models of ``parts-bench train``).

    Attributes
    ----------
    label : str
        Board label, e.g. ``ppo(opt-pf, control-input)``.
    estimator, estimator_kwargs : str, dict
        The estimator the model was trained on: run the policy with it (a different one
        works, but is not what the policy learned to read).
    recurrent : bool
        True for RecurrentPPO (state kept across ``act``).
    residual : float
        The sidecar's ``residual`` scale (0: none). A residual model acts as
        :func:`baselines.rl.residual.combine` of the analytic controller's action on the
        same estimate and its own output, and sees the controller's action as an input.
    """

    def __init__(
        self,
        model: Any,
        metadata: dict[str, Any],
        *,
        deterministic: bool = True,
        done_tol: float | None = None,
        obs_normalizer: Any = None,
    ) -> None:
        self.model = model
        self.obs_normalizer = obs_normalizer
        self.done_tol = None if done_tol is None else float(done_tol)
        self.done = False
        self.metadata = dict(metadata)
        self.deterministic = bool(deterministic)
        self.algo: str = str(metadata.get("algo", type(model).__name__.lower()))
        self.estimator: str = str(metadata.get("estimator", "raw"))
        self.estimator_kwargs: dict[str, Any] = dict(metadata.get("estimator_kwargs") or {})
        self.label: str = str(metadata.get("label") or self._default_label())
        self.recurrent = self.algo == "recurrentppo"
        self.residual = float(metadata.get("residual") or 0.0)
        self.subtask = bool(metadata.get("subtask", False))
        self._controller: Any = None
        if self.residual or self.subtask:
            from baselines.nav import NavigationController

            self._controller = NavigationController()
        self._task: Task | None = None
        self._space: Any = None
        self._state: Any = None
        self._start = True

    def _default_label(self) -> str:
        from baselines.labels import method_label

        return method_label(self.algo, self.estimator, self.estimator_kwargs)

    def reset(self, obs: dict[str, NDArray[np.float32]], task: Task) -> None:
        """Start an episode: remember the task, clear the recurrent state."""
        n = int(self.metadata.get("env_kwargs", {}).get("n_parts", task.n_parts))
        if n != task.n_parts:
            raise ValueError(
                f"{self.label} was trained with n_parts={n}, the episode has "
                f"n_parts={task.n_parts}; train a model for this p"
            )
        self._task = task
        self._space = make_observation_space(task)
        self._state = None
        self._start = True
        self.done = False
        if self._controller is not None:
            self._controller.reset(obs, task)

    def observation(
        self,
        estimate: Any,
        obs: dict[str, Any],
        controller_action: NDArray[np.floating] | None = None,
        subtask: Any = None,
    ) -> dict[str, NDArray[np.float32]]:
        """The network input for ``estimate`` (None: the raw observation) and ``obs``; a
        residual policy also takes the controller's action ``(4,)``, a subtask policy the
        controller that has just acted, whose subtask it reads
        (:func:`baselines.rl.imitation.subtask_features`; :meth:`act` passes them)."""
        if self._task is None:
            raise RuntimeError("call reset(obs, task) before act()")
        belief = (
            obs
            if estimate is None
            else belief_observation(obs, estimate, self._task, self._space)[0]
        )
        if controller_action is not None:
            from baselines.rl.residual import CONTROLLER_KEY

            belief = {**belief, CONTROLLER_KEY: np.asarray(controller_action, dtype=np.float32)}
        elif self.residual:
            raise ValueError("a residual policy's input needs the controller's action")
        if subtask is not None:
            from baselines.rl.imitation import SUBTASK_KEY, subtask_features

            belief = {**belief, SUBTASK_KEY: subtask_features(subtask, belief, self._task)}
        elif self.subtask:
            raise ValueError("a subtask policy's input needs the controller's subtask")
        return features(belief, self._task)

    def act(self, estimate: Any, obs: dict[str, NDArray[np.float32]]) -> NDArray[np.float32]:
        """The model's action for this step, ``(4,)`` float32 in ``[-1, 1]``."""
        a_c = None
        if self._controller is not None:  # it acts every step: its state follows the episode
            a = np.asarray(self._controller.act(estimate, obs), dtype=np.float32)
            a_c = a if self.residual else None
        x = self.observation(estimate, obs, a_c, self._controller if self.subtask else None)
        if self.done_tol is not None:
            assert self._task is not None
            d = (x["achieved_goal"] - x["desired_goal"]).reshape(-1, 2)
            half = (
                max(
                    self._task.workspace[2] - self._task.workspace[0],
                    self._task.workspace[3] - self._task.workspace[1],
                )
                / 2
            )
            self.done = bool(np.all(np.hypot(d[:, 0], d[:, 1]) * half <= self.done_tol))
        if self.obs_normalizer is not None:
            x = self.obs_normalizer.normalize_obs(x)
        if self.recurrent:
            action, self._state = self.model.predict(
                x,
                state=self._state,
                episode_start=np.array([self._start]),
                deterministic=self.deterministic,
            )
        else:
            action, _ = self.model.predict(x, deterministic=self.deterministic)
        self._start = False
        if a_c is not None:
            from baselines.rl.residual import combine

            return combine(a_c, action, self.residual)
        return np.clip(np.asarray(action, dtype=np.float32).reshape(4), -1.0, 1.0)


def load_policy(
    path: str | os.PathLike[str],
    *,
    deterministic: bool = True,
    done_tol: float | None = None,
    device: str = "cpu",
    torch_threads: int | None = 1,
) -> SB3Policy:
    """Load ``DIR/ALGO.zip`` and its sidecar as a :class:`SB3Policy` (``--policy PATH``).

    Parameters
    ----------
    path : path-like
        The model file (``.zip`` may be omitted), or an rl-zoo3 run folder
        (``logs/ppo/PartsRearrange-v2_1``: its ``PartsRearrange-v2.zip``); a zoo model
        without a sidecar takes its metadata from the run (:func:`read_metadata`).
    deterministic : bool
        Mean actions (default).
    done_tol : float, optional
        See :class:`SB3Policy` (None: never declares ``done``).
    device : str
        Torch device (default ``cpu``).
    torch_threads : int or None
        ``torch.set_num_threads`` for this process (default 1: harness workers run one
        episode each, and torch's default of one thread per core oversubscribes them);
        None leaves it alone.

    Raises
    ------
    ValueError
        No sidecar and no zoo run, an unknown algorithm, or a missing ``vecnormalize``
        file.
    ImportError
        Without the ``rl`` extra.
    """
    model_file, meta = _model_and_metadata(path)
    try:
        from stable_baselines3 import PPO, SAC
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "loading a trained policy needs the rl extra: pip install 'parts-rearrange[rl]'"
        ) from exc
    algo = meta.get("algo")
    if algo == "recurrentppo":
        from sb3_contrib import RecurrentPPO

        cls: Any = RecurrentPPO
    elif algo in ("ppo", "sac"):
        cls = {"ppo": PPO, "sac": SAC}[algo]
    else:
        raise ValueError(
            f"{sidecar_path(path)}: algo must be 'ppo', 'sac' or 'recurrentppo', got {algo!r}"
        )
    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))
    custom: dict[str, Any] = {}
    if algo == "sac":  # no replay buffer for prediction (HER's needs the env to build)
        custom = {"replay_buffer_class": None, "replay_buffer_kwargs": {}, "buffer_size": 1}
    model = cls.load(str(model_file), device=device, custom_objects=custom)
    normalizer = _obs_normalizer(model_file, meta.get("vecnormalize"))
    return SB3Policy(
        model, meta, deterministic=deterministic, done_tol=done_tol, obs_normalizer=normalizer
    )


def _obs_normalizer(model_file: Path, name: str | None) -> Any:
    """The ``VecNormalize`` statistics named by the metadata (relative to the model)."""
    if not name:
        return None
    pkl = model_file.parent / name
    if not pkl.is_file():
        raise ValueError(
            f"the metadata of {str(model_file)!r} names the VecNormalize statistics "
            f"{name!r}, but {str(pkl)!r} does not exist; copy the zoo's vecnormalize.pkl "
            "there (the model's inputs are normalised with it)"
        )
    import pickle

    with open(pkl, "rb") as fh:  # what VecNormalize.load does, without an env to attach
        normalizer = pickle.load(fh)
    normalizer.training = False
    normalizer.norm_reward = False
    return normalizer
