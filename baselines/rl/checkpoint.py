"""Checkpoints of a ``parts-bench train`` run, and resuming one exactly.

A checkpoint is taken at a rollout boundary: SB3's ``on_rollout_start``, after the last
update and before the next action is drawn, and at the end of a run that was not stopped
mid-rollout. It is the folder ``DIR/checkpoint/``:

``model.zip``
    ``model.save``: the networks' weights and every optimizer's state (Adam's moments).
``replay_buffer.pkl``
    Off-policy algorithms (SAC, SAC+HER) only: ``model.save_replay_buffer``.
``state.pkl``
    What the rest of the run depends on: SB3's counters and last observation
    (``num_timesteps``, ``_last_obs``, ``_last_episode_starts``, RecurrentPPO's LSTM state),
    every random stream (Python's ``random``, NumPy's global generator, torch's CPU
    generator, the model's action space), the training and evaluation envs mid-episode
    (:class:`ReplayableEnv`) and the evaluation callback's history.
``progress.csv``
    The training log up to the checkpoint; a resumed run continues it.
``checkpoint.json``
    The run's identity (algorithm, task, estimator, seed, hyperparameters, ...), the step
    count, the CPU and wall time spent so far and the versions.

A new checkpoint is written to ``DIR/checkpoint.tmp/`` and renamed into place, so a kill
while writing leaves the previous one (``checkpoint.old`` for the moment between the two
renames, which :func:`find_checkpoint` also accepts).

Envs mid-episode are not pickled as they stand: a pickled pymunk space does not step
bit-identically to the original once bodies touch (not all of the solver's warm-start
state, such as the joints' accumulated impulses, is pickled). :class:`ReplayableEnv` keeps a
pickle of the env stack taken right after each reset, when the world is new and has nothing
to warm-start, and the actions since; restoring unpickles it and replays the actions. The
env, the estimators and the wrappers draw only from their own generators, so the replay
gives the env bit for bit.
"""

from __future__ import annotations

import json
import pickle
import random
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CHECKPOINT_DIR",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "ReplayableEnv",
    "check_resumable",
    "checkpoint_callback",
    "find_checkpoint",
    "read_checkpoint",
    "restore_checkpoint",
    "restore_progress_log",
    "write_checkpoint",
]

#: The checkpoint folder's name inside the run folder.
CHECKPOINT_DIR = "checkpoint"
#: ``checkpoint.json``'s ``format``: a reader refuses another.
CHECKPOINT_FORMAT = 1
#: SB3 model attributes a checkpoint keeps (those the model has).
_MODEL_ATTRS: tuple[str, ...] = (
    "num_timesteps",
    "_n_updates",
    "_episode_num",
    "_current_progress_remaining",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "_last_lstm_states",
    "ep_info_buffer",
    "ep_success_buffer",
)
#: ``EvalCallback`` attributes a checkpoint keeps (its history and best reward).
_EVAL_ATTRS: tuple[str, ...] = (
    "evaluations_results",
    "evaluations_timesteps",
    "evaluations_length",
    "evaluations_successes",
    "best_mean_reward",
    "last_mean_reward",
)


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or written by another run."""


class ReplayableEnv(gym.Wrapper):
    """The outermost training-env wrapper: its state can be saved and restored mid-episode.

    Each reset pickles the env stack below (a new world, nothing to warm-start); each step
    records the action. :meth:`replay_state` returns both; :meth:`restore_replay_state`
    unpickles the snapshot and replays the actions, which restores the env, its estimator
    and its wrappers exactly. Observations, rewards and infos pass through unchanged.

    Parameters
    ----------
    env : gymnasium.Env
        The env stack of one training (or evaluation) env.

    Notes
    -----
    An env stack that cannot be pickled (a user's estimator holding a file, say) does not
    stop training: :meth:`replay_state` then reports the error and no checkpoint is written.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._snapshot: bytes | None = None
        self._actions: list[NDArray[Any]] = []
        self._error: str | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        out = self.env.reset(seed=seed, options=options)
        self._actions = []
        try:
            self._snapshot = pickle.dumps(self.env, protocol=pickle.HIGHEST_PROTOCOL)
            self._error = None
        except Exception as exc:  # reported by replay_state
            self._snapshot = None
            self._error = f"{type(exc).__name__}: {exc}"
        return out

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        self._actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def replay_state(self) -> dict[str, Any] | None:
        """The snapshot taken at the last reset and the actions since (None before any
        reset; ``{"error": message}`` when the env stack could not be pickled)."""
        if self._error is not None:
            return {"error": self._error}
        if self._snapshot is None:
            return None
        return {"snapshot": self._snapshot, "actions": [a.copy() for a in self._actions]}

    def restore_replay_state(self, state: Mapping[str, Any]) -> None:
        """Unpickle ``state["snapshot"]`` and step it through ``state["actions"]``."""
        env = pickle.loads(state["snapshot"])
        for a in state["actions"]:
            env.step(a)
        self.env = env
        self._snapshot = state["snapshot"]
        self._actions = [np.array(a, copy=True) for a in state["actions"]]
        self._error = None


def _vec_env_state(venv: Any) -> dict[str, Any]:
    """Every sub-env's :meth:`ReplayableEnv.replay_state` and the pending reset seeds."""
    states = venv.env_method("replay_state")
    errors = [s["error"] for s in states if s is not None and "error" in s]
    if errors:
        raise CheckpointError(f"an env cannot be pickled, so no checkpoint: {errors[0]}")
    return {
        "envs": states,
        "seeds": list(getattr(venv, "_seeds", [])),
        "options": list(getattr(venv, "_options", [])),
    }


def _restore_vec_env(venv: Any, state: Mapping[str, Any]) -> None:
    envs = state["envs"]
    if len(envs) != venv.num_envs:
        raise CheckpointError(
            f"the checkpoint holds {len(envs)} envs, this run has {venv.num_envs} (--n-envs)"
        )
    for i, s in enumerate(envs):
        if s is not None:
            venv.env_method("restore_replay_state", s, indices=[i])
    if hasattr(venv, "_seeds"):
        venv._seeds = list(state["seeds"])
    if hasattr(venv, "_options"):
        venv._options = list(state["options"])


def _rng_state(model: Any) -> dict[str, Any]:
    import torch

    return {
        "python": random.getstate(),
        # SB3 shuffles minibatches and samples replay buffers with the legacy global generator
        "numpy": np.random.get_state(),  # noqa: NPY002
        "torch": torch.get_rng_state(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def _restore_rng(model: Any, state: Mapping[str, Any]) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    model.action_space.np_random.bit_generator.state = state["action_space"]


def _off_policy(model: Any) -> bool:
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    return isinstance(model, OffPolicyAlgorithm)


def write_checkpoint(
    run_dir: Path,
    *,
    model: Any,
    venv: Any,
    eval_env: Any,
    eval_callback: Any | None,
    meta: dict[str, Any],
) -> Path:
    """Write ``run_dir/checkpoint/`` (atomically: a temporary folder renamed into place).

    Parameters
    ----------
    run_dir : Path
        The run folder (its ``progress.csv`` is copied in).
    model : stable_baselines3 algorithm
        At a rollout boundary.
    venv, eval_env : VecEnv
        Training and evaluation envs, every sub-env a :class:`ReplayableEnv`.
    eval_callback : EvalCallback or None
        Its history is kept.
    meta : dict
        ``checkpoint.json``'s content (``format`` is added).

    Returns
    -------
    Path
        The checkpoint folder.

    Raises
    ------
    CheckpointError
        An env could not be pickled (nothing is written then).
    """
    state = {
        "model": {k: getattr(model, k) for k in _MODEL_ATTRS if hasattr(model, k)},
        "envs": _vec_env_state(venv),
        "eval_env": _vec_env_state(eval_env),
        "eval_callback": (
            {k: getattr(eval_callback, k) for k in _EVAL_ATTRS}
            if eval_callback is not None
            else None
        ),
        "rng": _rng_state(model),
    }
    tmp, final, old = (run_dir / f"{CHECKPOINT_DIR}{s}" for s in (".tmp", "", ".old"))
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    if _off_policy(model):
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
    with open(tmp / "state.pkl", "wb") as fh:
        pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL)
    if (run_dir / "progress.csv").is_file():
        shutil.copyfile(run_dir / "progress.csv", tmp / "progress.csv")
    body = {**meta, "format": CHECKPOINT_FORMAT}
    (tmp / "checkpoint.json").write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def find_checkpoint(resume: str | Path | bool, run_dir: Path) -> Path:
    """The checkpoint folder to resume: ``run_dir/checkpoint`` for ``resume=True``, else
    ``resume`` itself (a checkpoint folder, or a run folder holding one).

    Returns
    -------
    Path
        The folder holding ``checkpoint.json``, ``model.zip`` and ``state.pkl``.

    Raises
    ------
    CheckpointError
        No complete checkpoint there.
    """
    base = run_dir if isinstance(resume, bool) else Path(resume)
    if (base / "checkpoint.json").is_file():
        candidates = [base]
    else:
        candidates = [base / CHECKPOINT_DIR, base / f"{CHECKPOINT_DIR}.old"]
    for c in candidates:
        if all((c / f).is_file() for f in ("checkpoint.json", "model.zip", "state.pkl")):
            return c
    raise CheckpointError(
        f"no checkpoint to resume in {str(base)!r} (looked for "
        f"{str(base / CHECKPOINT_DIR / 'checkpoint.json')!r}): the run wrote none (it ran "
        "with --checkpoint-freq 0, or was killed before its first checkpoint, which comes "
        "--checkpoint-freq steps in). Start it afresh without --resume, or pass "
        "--resume PATH to a checkpoint folder."
    )


def read_checkpoint(folder: Path) -> dict[str, Any]:
    """``checkpoint.json`` of ``folder``, with its format checked."""
    try:
        meta: dict[str, Any] = json.loads((folder / "checkpoint.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read {str(folder / 'checkpoint.json')!r}: {exc}") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{str(folder)!r} is checkpoint format {meta.get('format')!r}; this version "
            f"reads format {CHECKPOINT_FORMAT} only. Start the run afresh without --resume."
        )
    return meta


def _differences(expected: Any, actual: Any, key: str) -> list[tuple[str, Any, Any]]:
    """``(key, checkpoint value, this run's value)`` for each differing (sub-)entry."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        out: list[tuple[str, Any, Any]] = []
        for k in sorted(set(expected) | set(actual)):
            out += _differences(
                expected.get(k, "<absent>"), actual.get(k, "<absent>"), f"{key}.{k}"
            )
        return out
    return [] if expected == actual else [(key, expected, actual)]


def check_resumable(
    meta: Mapping[str, Any],
    identity: Mapping[str, Any],
    steps: int,
    folder: Path,
    options: Mapping[str, str],
) -> None:
    """Refuse to resume a checkpoint of another run, or one already at ``steps``.

    Parameters
    ----------
    meta : dict
        The checkpoint's ``checkpoint.json``.
    identity : dict
        This run's identity (JSON values; the same keys as ``meta["identity"]``).
    steps : int
        The total steps this run asks for.
    folder : Path
        The checkpoint (named in the messages).
    options : dict
        The command-line option of each identity key (named in the messages).

    Raises
    ------
    CheckpointError
        Naming every differing entry with the checkpoint's and this run's value, and the fix.
    """
    found: list[tuple[str, Any, Any]] = []
    saved = meta.get("identity", {})
    for k in sorted(set(saved) | set(identity)):
        found += _differences(saved.get(k, "<absent>"), identity.get(k, "<absent>"), k)
    if found:
        lines = [
            f"  {k}: the checkpoint has {a!r}, this run has {b!r} "
            f"({options.get(k.split('.')[0], k)})"
            for k, a, b in found
        ]
        raise CheckpointError(
            f"cannot resume {str(folder)!r}: it was written by a run with other settings:\n"
            + "\n".join(lines)
            + f"\nResume with the checkpoint's settings (listed in "
            f"{str(folder / 'checkpoint.json')!r}, 'identity'), or start a new run without "
            "--resume (in another --out folder to keep this one)."
        )
    done = int(meta["steps"])
    if steps <= done:
        raise CheckpointError(
            f"the checkpoint {str(folder)!r} is at {done} steps and this run asks for {steps} "
            f"(--steps): nothing is left to train; pass --steps larger than {done} to train on"
        )


def restore_checkpoint(
    folder: Path,
    *,
    model: Any,
    venv: Any,
    eval_env: Any,
    callbacks: Sequence[Any],
    eval_callback: Any | None,
) -> None:
    """Load ``folder`` into a freshly built run (the same settings, checked before).

    The weights and optimizer states, the replay buffer (off-policy), SB3's counters and
    last observation, the envs (replayed), the evaluation history, every callback's call
    count (``num_timesteps / n_envs``, as in an unbroken run) and, last, the random streams.

    Parameters
    ----------
    folder : Path
        The checkpoint (:func:`find_checkpoint`).
    model : stable_baselines3 algorithm
        Built as the run that wrote the checkpoint built it, not yet trained.
    venv, eval_env : VecEnv
        The training and evaluation envs, every sub-env a :class:`ReplayableEnv`.
    callbacks : sequence of BaseCallback
        The built-in callbacks; their ``n_calls`` is set.
    eval_callback : EvalCallback or None
        Given its history back.
    """
    from stable_baselines3.common.save_util import load_from_zip_file, recursive_setattr

    _data, params, variables = load_from_zip_file(folder / "model.zip", device="cpu")
    if params is None:
        raise CheckpointError(f"{str(folder / 'model.zip')!r} holds no parameters")
    model.set_parameters(params, exact_match=True, device="cpu")
    for name, value in (variables or {}).items():
        recursive_setattr(model, f"{name}.data", value.data)
    if _off_policy(model):
        model.load_replay_buffer(folder / "replay_buffer.pkl", truncate_last_traj=False)
    with open(folder / "state.pkl", "rb") as fh:
        state = pickle.load(fh)
    for k, v in state["model"].items():
        setattr(model, k, v)
    _restore_vec_env(venv, state["envs"])
    _restore_vec_env(eval_env, state["eval_env"])
    if eval_callback is not None and state["eval_callback"] is not None:
        for k, v in state["eval_callback"].items():
            setattr(eval_callback, k, v)
    for cb in callbacks:
        cb.n_calls = int(model.num_timesteps) // int(venv.num_envs)
    _restore_rng(model, state["rng"])


def restore_progress_log(folder: Path, model: Any) -> None:
    """Write the checkpoint's ``progress.csv`` rows back into the model's CSV log (the
    logger truncated the file when it opened it), so the log reads as one run.

    Parameters
    ----------
    folder : Path
        The checkpoint (without ``progress.csv``: nothing to do).
    model : stable_baselines3 algorithm
        Its logger's CSV output receives the rows; later rows are appended after them.
    """
    from stable_baselines3.common.logger import CSVOutputFormat

    src = folder / "progress.csv"
    if not src.is_file():
        return
    lines = src.read_text().splitlines()
    for fmt in model.logger.output_formats:
        if isinstance(fmt, CSVOutputFormat) and lines:
            fmt.keys = lines[0].split(fmt.separator)
            fmt.file.write("\n".join(lines) + "\n")
            fmt.file.flush()


def checkpoint_callback(
    freq: int, start_steps: int, write: Callable[[], None], on_error: Callable[[str], None]
) -> Any:
    """The SB3 callback that calls ``write()`` at rollout boundaries.

    Parameters
    ----------
    freq : int
        Write when at least ``freq`` steps passed since the last checkpoint (or the start),
        and at the end of a run that was not stopped mid-rollout (a CPU budget stops one
        mid-rollout: then the last periodic checkpoint stands).
    start_steps : int
        The step count at the start (a resumed run's checkpoint).
    write : callable
        Writes the checkpoint (:func:`write_checkpoint` with the run's objects).
    on_error : callable
        Called with the message when ``write`` raises :class:`CheckpointError` (training
        goes on; no further checkpoint is tried).

    Returns
    -------
    BaseCallback
        The callback (its ``last`` is the step count of the last checkpoint written).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class CheckpointCallback(BaseCallback):
        """Checkpoint at rollout boundaries (see :func:`checkpoint_callback`)."""

        def __init__(self) -> None:
            super().__init__()
            self.last = int(start_steps)
            self.boundary = True
            self.failed = False

        def _write(self) -> None:
            if self.failed or self.model.num_timesteps <= self.last:
                return
            try:
                write()
            except CheckpointError as exc:
                self.failed = True
                on_error(str(exc))
                return
            self.last = int(self.model.num_timesteps)

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps - self.last >= freq:
                self._write()
            self.boundary = False

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.boundary = True

        def _on_training_end(self) -> None:
            if self.boundary:
                self._write()

    return CheckpointCallback()
