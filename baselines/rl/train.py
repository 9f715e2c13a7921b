"""``parts-bench train``: train a Stable-Baselines3 policy on ``PartsRearrange-v2``.

The policy sees the *belief*: the env is wrapped in
:class:`estimators.wrapper.EstimatorWrapper` (``--estimator raw`` gives the raw noisy
readings), then :class:`baselines.rl.features.FeatureWrapper` (normalised features, the
network input), optionally :class:`baselines.rl.features.ShapingWrapper` (potential-based
shaping, on-policy algorithms only) and a ``TimeLimit`` (``--max-episode-steps``; the env's
own limit, ``800 + 500 p`` steps, is long for RL).

Algorithms: ``ppo`` (``MultiInputPolicy``), ``ppo --recurrent`` (sb3-contrib
``RecurrentPPO``, ``MultiInputLstmPolicy``: the learned-memory side of the POMDP
comparison), ``sac [--her]`` (``HerReplayBuffer``, future strategy). Hyperparameters come
from ``baselines/hyperparams/parts_rearrange.yml`` (rl-zoo3 format; :data:`HYPERPARAMS` is the
same table, used when PyYAML is missing).

Outputs in ``--out DIR``: ``ALGO.zip`` (``ppo``, ``sac``, ``recurrentppo``; ``ppo-residual``
and the like with ``--residual``) and its sidecar
``ALGO.json`` (algorithm, estimator, env settings, seed, steps, CPU time: what
:func:`baselines.rl.policy.load_policy` needs), ``best/best_model.zip`` (+ sidecar: the best
periodic evaluation), ``eval/evaluations.npz``, ``progress.csv``, TensorBoard event files
when ``tensorboard`` is importable, and ``checkpoint/`` (the last checkpoint, every
``--checkpoint-freq`` steps and at the end: :mod:`baselines.rl.checkpoint`).

Reproducible and resumable: a run is a function of its settings and seed (bit-identical
weights on the same torch version, thread count and CPU; ``tests/test_rl_determinism.py``),
and ``--resume`` continues a killed run from its last checkpoint to ``--steps`` with the
weights an unbroken run would have given (docs/RL.md, "Reproducible and resumable runs").

Examples
--------
::

    parts-bench train --algo ppo --parts 1 --noise medium --estimator opt-pf \\
        --shaping potential --steps 1000000 --seed 0 --out runs/ppo-p1
    # killed? the same command with --resume continues from runs/ppo-p1/checkpoint
    parts-bench train --algo ppo --parts 1 --noise medium --estimator opt-pf \\
        --shaping potential --steps 1000000 --seed 0 --out runs/ppo-p1 --resume
    python -m baselines.rl.train --algo sac --her --parts 1 --steps 200000 --out runs/sac-p1
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import resource
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from parts_env.task import parse_difficulty, parse_noise

__all__ = [
    "ALGOS",
    "DEFAULT_HYPERPARAMS_FILE",
    "HYPERPARAMS",
    "SHAPING_DEFAULTS",
    "TrainConfig",
    "add_train_parser",
    "cmd_train",
    "default_max_episode_steps",
    "hyperparameters",
    "main",
    "make_env",
    "model_label",
    "train",
]

#: Algorithm names (also the saved model's file stem).
ALGOS: tuple[str, ...] = ("ppo", "sac", "recurrentppo")
#: The rl-zoo3 hyperparameter file shipped with the package.
DEFAULT_HYPERPARAMS_FILE: Path = (
    Path(__file__).resolve().parents[1] / "hyperparams" / ("parts_rearrange.yml")
)
#: SAC and SAC+HER share these (HER adds its replay buffer)
_SAC: dict[str, Any] = {
    "policy": "MultiInputPolicy",
    "n_envs": 1,
    "buffer_size": 300000,
    "batch_size": 256,
    "learning_rate": 1.0e-3,
    "gamma": 0.98,
    "tau": 0.05,
    "learning_starts": 1000,
    "train_freq": 1,
    "gradient_steps": 1,
    "policy_kwargs": "dict(net_arch=[256, 256])",
}

#: Hyperparameters by algorithm key (``ppo``, ``sac``, ``sac_her``, ``recurrentppo``): the
#: same values as the YAML file (a test checks), in rl-zoo3 form (kwargs as strings).
HYPERPARAMS: dict[str, dict[str, Any]] = {
    "ppo": {
        "policy": "MultiInputPolicy",
        "n_envs": 2,
        "n_steps": 1024,
        "batch_size": 256,
        "n_epochs": 10,
        "learning_rate": 3.0e-4,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        "max_grad_norm": 0.5,
        "policy_kwargs": "dict(net_arch=[128, 128], log_std_init=-0.5)",
    },
    "recurrentppo": {
        "policy": "MultiInputLstmPolicy",
        "n_envs": 2,
        "n_steps": 1024,
        "batch_size": 512,
        "n_epochs": 5,
        "learning_rate": 3.0e-4,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        "max_grad_norm": 0.5,
        "policy_kwargs": "dict(net_arch=[128], lstm_hidden_size=64, log_std_init=-0.5)",
    },
    "sac": dict(_SAC),
    "sac_her": {
        **_SAC,
        "replay_buffer_class": "HerReplayBuffer",
        "replay_buffer_kwargs": "dict(goal_selection_strategy='future', n_sampled_goal=4)",
    },
}
#: ``--shaping potential`` defaults (:class:`~baselines.rl.features.ShapingWrapper` kwargs):
#: the env's dense reward at weight 0.01, the potential at scale 1, 10 on success.
SHAPING_DEFAULTS: dict[str, float] = {"scale": 1.0, "env_weight": 0.01, "success_bonus": 10.0}
_ZOO_ONLY = {"n_timesteps", "env_wrapper", "normalize", "n_envs", "frame_stack", "callback"}


def default_max_episode_steps(n_parts: int) -> int:
    """The training ``TimeLimit`` when ``--max-episode-steps`` is not given: ``200 + 200 p``."""
    return 200 + 200 * int(n_parts)


def _hp_key(algo: str, her: bool) -> str:
    return "sac_her" if (algo == "sac" and her) else algo


def _literal_kwargs(text: str) -> dict[str, Any]:
    """Parse rl-zoo3's ``"dict(a=1, b=[2, 3])"`` strings without ``eval``."""
    node = ast.parse(text.strip(), mode="eval").body
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
        raise ValueError(f"expected 'dict(key=value, ...)', got {text!r}")
    if node.func.id != "dict" or node.args:
        raise ValueError(f"expected 'dict(key=value, ...)', got {text!r}")
    return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords if kw.arg}


def hyperparameters(algo: str, her: bool = False, path: str | Path | None = None) -> dict[str, Any]:
    """Hyperparameters of ``algo`` from the rl-zoo3 file (or :data:`HYPERPARAMS`).

    The file maps ``ppo`` / ``sac`` / ``sac_her`` / ``recurrentppo`` to rl-zoo3 entries
    keyed by env id (``PartsRearrange-v2``). Returns the constructor kwargs with
    ``policy_kwargs`` / ``replay_buffer_kwargs`` parsed to dicts (``n_envs`` kept).
    """
    key = _hp_key(algo, her)
    raw: dict[str, Any] | None = None
    p = Path(path) if path is not None else DEFAULT_HYPERPARAMS_FILE
    try:
        import yaml
    except ImportError:
        if path is not None:
            raise ImportError("reading a hyperparameter file needs PyYAML") from None
    else:
        if p.is_file():
            with open(p) as fh:
                table = yaml.safe_load(fh)
            try:
                raw = dict(table[key]["PartsRearrange-v2"])
            except (KeyError, TypeError):
                raise ValueError(
                    f"{p} has no entry {key!r} -> 'PartsRearrange-v2' (keys: "
                    f"{sorted(table) if isinstance(table, dict) else type(table).__name__})"
                ) from None
        elif path is not None:
            raise ValueError(f"hyperparameter file {str(p)!r} does not exist")
    if raw is None:
        raw = dict(HYPERPARAMS[key])
    out: dict[str, Any] = {}
    for k, v in raw.items():
        if k in _ZOO_ONLY and k != "n_envs":
            continue
        if k in ("policy_kwargs", "replay_buffer_kwargs") and isinstance(v, str):
            v = _literal_kwargs(v)
        out[k] = v
    return out


def model_label(algo: str, estimator: str, estimator_kwargs: dict[str, Any] | None) -> str:
    """Board label, ``ppo(opt-pf, control-input)``: the harness's ``method_label``."""
    from baselines.labels import method_label

    return method_label(algo, estimator, estimator_kwargs)


def _explicit_estimator_kwargs(estimator: str, kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """Estimator kwargs with the particle filters' motion model made explicit (the label)."""
    out = dict(kwargs or {})
    if estimator in ("sir-pf", "opt-pf"):
        out.setdefault("motion", "control-input")
        if out["motion"] != "control-input":
            raise ValueError(
                "a learned policy cannot feed the closed-loop motion model (it needs the "
                f"analytic controller's map); got motion={out['motion']!r}"
            )
    return out


def make_env(
    *,
    n_parts: int,
    difficulty: str | float | None = None,
    noise: str | float = "medium",
    noise_model: str = "gaussian",
    estimator: str = "opt-pf",
    estimator_kwargs: dict[str, Any] | None = None,
    max_episode_steps: int | None = None,
    reward_scale: float = 0.1,
    shaping: str = "none",
    shaping_kwargs: dict[str, Any] | None = None,
    gamma: float = 0.99,
    seed: int | None = None,
    monitor: bool = True,
    preplaced: float = 0.0,
    residual: float = 0.0,
    expert: bool = False,
    subtask: bool = False,
) -> Any:
    """One training env: ``gym.make`` → ``EstimatorWrapper`` → [``ResidualWrapper`` or
    ``ExpertWrapper``] → [``ShapingWrapper``] → ``FeatureWrapper`` → ``Monitor``.

    Parameters
    ----------
    max_episode_steps : int or None
        ``TimeLimit`` added by ``gym.make`` (None: the env's own limit only).
    shaping : {"none", "potential"}
        ``potential`` adds :class:`~baselines.rl.features.ShapingWrapper` (discount ``gamma``).
    seed : int, optional
        Seed of the estimator wrapper's generator (used until the first seeded reset).
    preplaced : float
        Curriculum: the fraction of episodes that start with one part on its goal
        (:class:`~baselines.rl.curriculum.PrePlacedCurriculum`, below the estimator wrapper;
        0: none).
    residual : float
        ``> 0``: the policy's action is a residual on the analytic controller's, scaled by
        this (:class:`~baselines.rl.residual.ResidualWrapper`); 0: none.
    expert, subtask : bool
        Add :class:`~baselines.rl.imitation.ExpertWrapper` (the controller's action on the
        belief, for DAgger; with ``subtask`` also its subtask in the observation, the
        policy's input); not with ``residual``.
    """
    import gymnasium as gym

    import parts_env  # noqa: F401  (registers the env)
    from baselines.rl.features import FeatureWrapper, ShapingWrapper
    from estimators.wrapper import EstimatorWrapper

    kwargs: dict[str, Any] = dict(
        n_parts=n_parts, difficulty=difficulty, noise=noise, noise_model=noise_model
    )
    if max_episode_steps:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    env: Any = gym.make("PartsRearrange-v2", **kwargs)
    if preplaced:
        from baselines.rl.curriculum import PrePlacedCurriculum

        env = PrePlacedCurriculum(env, preplaced)
    env = EstimatorWrapper(env, estimator, estimator_kwargs or None, seed=seed)
    env = _controller_wrapper(env, residual, expert, subtask)
    if shaping == "potential":
        env = ShapingWrapper(env, gamma=gamma, **{**SHAPING_DEFAULTS, **(shaping_kwargs or {})})
    elif shaping != "none":
        raise ValueError(f"shaping must be 'none' or 'potential', got {shaping!r}")
    env = FeatureWrapper(env, reward_scale=reward_scale)
    if monitor:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env, info_keywords=("is_success",))
    return env


def _controller_wrapper(env: Any, residual: float, expert: bool, subtask: bool) -> Any:
    """``env`` under the wrapper that runs the analytic controller on the belief, if any."""
    if residual and (expert or subtask):
        raise ValueError(
            "expert=True and subtask=True run their own controller; not with a residual"
        )
    if residual:
        from baselines.rl.residual import ResidualWrapper

        return ResidualWrapper(env, residual)
    if expert or subtask:
        from baselines.rl.imitation import ExpertWrapper

        return ExpertWrapper(env, subtask=subtask)
    return env


def _progress_callback(total: int, initial: int = 0) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class TqdmCallback(BaseCallback):
        """A tqdm bar over environment steps (SB3's own bar needs ``rich``)."""

        def __init__(self) -> None:
            super().__init__()
            self.bar: Any = None

        def _on_training_start(self) -> None:
            self.bar = tqdm(
                total=total, initial=initial, unit="step", dynamic_ncols=True, file=sys.stderr
            )

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            buf = getattr(self.model, "ep_success_buffer", None)
            if buf:
                self.bar.set_postfix(success=f"{sum(buf) / len(buf):.2f}", refresh=False)
            return True

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    return TqdmCallback()


def _budget_callback(seconds: float, start: float) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class CPUBudgetCallback(BaseCallback):
        """Stop training once this process (and its children) used ``seconds`` of CPU."""

        def _on_step(self) -> bool:
            if self.n_calls % 256:
                return True
            return _cpu_seconds() - start < seconds

    return CPUBudgetCallback()


def _log_formats(verbose: int) -> list[str]:
    formats = ["csv"]
    if verbose > 0:
        formats.append("stdout")
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        pass
    else:
        formats.append("tensorboard")
    return formats


def _cpu_seconds() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return float(me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime)


@dataclass(frozen=True)
class TrainConfig:
    """What :func:`train` trains, on what, and how (the command line's options).

    Attributes
    ----------
    algo : {"ppo", "sac"}
    her : bool
        SAC with ``HerReplayBuffer`` (needs ``algo="sac"`` and ``shaping="none"``).
    recurrent : bool
        PPO as sb3-contrib ``RecurrentPPO`` (needs ``algo="ppo"``).
    n_parts, difficulty, noise, noise_model
        The task (:func:`parts_env.task.make_task`).
    estimator, estimator_kwargs
        The belief the policy sees (:class:`estimators.wrapper.EstimatorWrapper`).
    steps, seed, out
        PPO's environment steps (0 with ``dagger``: the DAgger policy, no PPO), the seed of
        every stream, the output folder.
    n_envs, vec_env
        Training envs (default the hyperparameter file's) in one process (``"dummy"``) or
        in subprocesses (``"subproc"``).
    eval_freq, eval_episodes
        Periodic evaluation on its own env (no shaping, no curriculum); 0 turns it off.
    max_episode_steps
        ``None``: :func:`default_max_episode_steps`; 0: the env's own limit only.
    reward_scale
        ``None``: 1.0 with potential shaping, else 0.1.
    shaping, shaping_kwargs
        ``"none"`` or ``"potential"`` (:class:`baselines.rl.features.ShapingWrapper`).
    preplaced
        Share of training episodes that start with parts already placed (curriculum).
    residual
        ``> 0``: residual RL on the analytic controller, the residual scaled by this
        (:mod:`baselines.rl.residual`; PPO or SAC without HER); 0: off.
    subtask
        The policy also sees the analytic controller's subtask (its target part and phase,
        :func:`baselines.rl.imitation.subtask_features`); at evaluation
        :class:`~baselines.rl.policy.SB3Policy` runs the controller for it. PPO only, not
        with ``residual``.
    dagger, dagger_episodes
        ``> 0``: before PPO, that many rounds of DAgger from the analytic controller (round 0
        the controller drives, then the policy; :mod:`baselines.rl.imitation`), each of
        ``dagger_episodes`` episodes; 0: off. PPO without ``recurrent`` or ``residual``.
    init_from
        A saved feed-forward PPO model (``.zip``, e.g. a ``dagger`` run with ``steps=0``):
        PPO starts from its policy and value weights instead of a fresh initialisation,
        except the action log-std, which is the hyperparameters' ``log_std_init`` (a
        fine-tune sets its own exploration). Its observation and action spaces must be this
        run's. Not with ``dagger`` (run the DAgger first, then fine-tune from its model).
    hyperparams_file, overrides
        The rl-zoo3 file (default :data:`DEFAULT_HYPERPARAMS_FILE`) and replacements.
    torch_threads, cpu_budget_s, progress, verbose
        Torch threads; stop after this much CPU time of this process (``vec_env="subproc"``
        workers are not counted; the sidecar records the steps taken); a progress bar; SB3's
        verbosity.
    checkpoint_freq
        Write ``out/checkpoint/`` at the first rollout boundary at least this many steps
        after the last one, and at the end (0: never; :mod:`baselines.rl.checkpoint`).
    resume
        ``True``: continue the run from ``out/checkpoint`` up to ``steps`` (the settings
        must be the checkpoint's; ``steps``, ``cpu_budget_s``, ``vec_env``, ``progress``,
        ``verbose`` and ``checkpoint_freq`` may change); a path: that checkpoint folder (or
        the run folder holding it). The result is the unbroken run's, bit for bit, when the
        torch version, thread count and CPU are the same. ``False``: a fresh run.
    """

    algo: str = "ppo"
    her: bool = False
    recurrent: bool = False
    n_parts: int = 1
    difficulty: str | float | None = None
    noise: str | float = "medium"
    noise_model: str = "gaussian"
    estimator: str = "opt-pf"
    estimator_kwargs: dict[str, Any] | None = None
    steps: int = 100_000
    seed: int = 0
    out: str | Path = "runs/rl"
    n_envs: int | None = None
    vec_env: str = "dummy"
    eval_freq: int = 25_000
    eval_episodes: int = 10
    max_episode_steps: int | None = None
    reward_scale: float | None = None
    shaping: str = "none"
    shaping_kwargs: dict[str, Any] | None = None
    preplaced: float = 0.0
    residual: float = 0.0
    subtask: bool = False
    dagger: int = 0
    dagger_episodes: int = 40
    init_from: str | Path | None = None
    hyperparams_file: str | Path | None = None
    overrides: dict[str, Any] | None = None
    torch_threads: int = 1
    cpu_budget_s: float | None = None
    progress: bool = True
    verbose: int = 0
    checkpoint_freq: int = 100_000
    resume: bool | str | Path = False

    def __post_init__(self) -> None:
        if self.algo not in ("ppo", "sac"):
            raise ValueError(f"algo must be 'ppo' or 'sac', got {self.algo!r}")
        if self.her and self.algo != "sac":
            raise ValueError("--her needs --algo sac (HER relabels an off-policy replay buffer)")
        if self.recurrent and self.algo != "ppo":
            raise ValueError("--recurrent needs --algo ppo (sb3-contrib RecurrentPPO)")
        if self.her and self.shaping != "none":
            raise ValueError(
                "shaping is not a function of the goals alone, so HER's relabelled rewards "
                "would drop it; use --shaping none with --her"
            )
        if self.residual:
            from baselines.rl.residual import check_scale

            check_scale(self.residual)
            if (self.shaping_kwargs or {}).get("path_cost"):
                raise ValueError(
                    "shaping path_cost charges the command the policy gives, and a residual "
                    "policy's action is not the command; drop path_cost or --residual"
                )
            if self.her:
                raise ValueError(
                    "--residual cannot be used with --her (a relabelled goal would not be the "
                    "one the controller acted on)"
                )
        if self.dagger:
            self._check_dagger()
        if self.init_from is not None:
            self._check_init_from()
        if self.subtask and (self.algo != "ppo" or self.recurrent or self.residual):
            raise ValueError(
                "--subtask feeds the controller's subtask to a feed-forward PPO policy: it "
                "needs --algo ppo without --recurrent and without --residual"
            )
        if self.steps < (0 if self.dagger else 1):
            raise ValueError(
                f"steps must be >= 1 (>= 0 with --dagger: 0 saves the DAgger policy without "
                f"PPO), got {self.steps}"
            )
        if self.vec_env not in ("dummy", "subproc"):
            raise ValueError(f"vec_env must be 'dummy' or 'subproc', got {self.vec_env!r}")
        if self.n_envs is not None and self.n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {self.n_envs}")
        if self.checkpoint_freq < 0:
            raise ValueError(
                f"checkpoint_freq must be >= 0 (0: no checkpoints), got {self.checkpoint_freq}"
            )
        if not isinstance(self.resume, (bool, str, Path)) or self.resume == "":
            raise ValueError(
                f"resume must be True, False or a checkpoint path, got {self.resume!r}"
            )

    def _check_dagger(self) -> None:
        if not (isinstance(self.dagger, int) and self.dagger >= 0):
            raise ValueError(f"dagger must be an int >= 0 (0: off), got {self.dagger!r}")
        if not (isinstance(self.dagger_episodes, int) and self.dagger_episodes >= 1):
            raise ValueError(f"dagger_episodes must be an int >= 1, got {self.dagger_episodes!r}")
        if self.algo != "ppo" or self.recurrent or self.residual:
            raise ValueError(
                "--dagger warm-starts a feed-forward PPO policy: it needs --algo ppo without "
                "--recurrent and without --residual"
            )

    def _check_init_from(self) -> None:
        if self.algo != "ppo" or self.recurrent or self.residual or self.her:
            raise ValueError(
                "--init-from fine-tunes a feed-forward PPO policy: it needs --algo ppo without "
                "--recurrent and without --residual"
            )
        if self.dagger:
            raise ValueError(
                "--init-from and --dagger both set the starting weights: run the DAgger alone "
                "(--dagger ROUNDS --steps 0), then fine-tune from its model with --init-from"
            )
        if not Path(self.init_from).is_file():  # type: ignore[arg-type]
            raise ValueError(
                f"--init-from needs a saved PPO model file (DIR/ppo.zip), got {self.init_from!r}, "
                "which is not a file"
            )

    @property
    def name(self) -> str:
        """The algorithm's name and the saved model's file stem (:data:`ALGOS`)."""
        return "recurrentppo" if self.recurrent else self.algo

    @property
    def stem(self) -> str:
        """The saved model's file stem and the label's policy name: :attr:`name`, with
        ``-residual`` for a residual policy (``ppo-residual.zip``)."""
        return f"{self.name}-residual" if self.residual else self.name


class _Settings(NamedTuple):
    """What :func:`train` derives from a :class:`TrainConfig` before it starts."""

    hp: dict[str, Any]  # hyperparameters passed to the algorithm (without n_envs, policy)
    policy: str
    n_envs: int
    max_episode_steps: int
    est_kwargs: dict[str, Any]
    reward_scale: float
    shaping_kwargs: dict[str, Any] | None


def _settings(cfg: TrainConfig) -> _Settings:
    hp = hyperparameters(cfg.name, cfg.her, cfg.hyperparams_file)
    for k, v in (cfg.overrides or {}).items():
        # --hp takes the file's "dict(...)" strings too, parsed as the file's are
        kwargs_string = k in ("policy_kwargs", "replay_buffer_kwargs") and isinstance(v, str)
        hp[k] = _literal_kwargs(v) if kwargs_string else v
    n = int(cfg.n_envs if cfg.n_envs is not None else hp.pop("n_envs", 1))
    hp.pop("n_envs", None)
    if n < 1:
        raise ValueError(f"n_envs must be >= 1, got {n} (from the hyperparameter file)")
    max_steps = cfg.max_episode_steps
    if max_steps is None:
        max_steps = default_max_episode_steps(cfg.n_parts)
    reward_scale = cfg.reward_scale
    if reward_scale is None:
        reward_scale = 1.0 if cfg.shaping == "potential" else 0.1
    shaping_kwargs = cfg.shaping_kwargs
    if cfg.shaping == "potential":
        shaping_kwargs = {**SHAPING_DEFAULTS, **(shaping_kwargs or {})}
    policy = hp.pop("policy")
    return _Settings(
        hp=hp,
        policy=policy,
        n_envs=n,
        max_episode_steps=max_steps,
        est_kwargs=_explicit_estimator_kwargs(cfg.estimator, cfg.estimator_kwargs),
        reward_scale=reward_scale,
        shaping_kwargs=shaping_kwargs,
    )


def _env_kwargs(cfg: TrainConfig, st: _Settings) -> dict[str, Any]:
    """The :func:`make_env` keywords every env of a run shares (training, evaluation, DAgger)."""
    return dict(
        n_parts=cfg.n_parts,
        difficulty=cfg.difficulty,
        noise=cfg.noise,
        noise_model=cfg.noise_model,
        estimator=cfg.estimator,
        estimator_kwargs=st.est_kwargs,
        max_episode_steps=st.max_episode_steps or None,
        reward_scale=st.reward_scale,
        gamma=float(st.hp.get("gamma", 0.99)),
        residual=cfg.residual,
        subtask=cfg.subtask,
    )


def _vec_envs(cfg: TrainConfig, st: _Settings, replayable: bool = False) -> tuple[Any, Any]:
    """The training envs (seeds ``seed + rank``) and the evaluation env (no shaping, no
    curriculum: it runs the task itself); with ``replayable`` each env is wrapped in
    :class:`~baselines.rl.checkpoint.ReplayableEnv` (it can be checkpointed mid-episode)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from baselines.rl.checkpoint import ReplayableEnv

    env_kwargs = _env_kwargs(cfg, st)

    def factory(rank: int, training: bool) -> Callable[[], Any]:
        def _make() -> Any:
            env = make_env(
                **env_kwargs,
                shaping=cfg.shaping if training else "none",
                shaping_kwargs=st.shaping_kwargs,
                seed=cfg.seed + rank,
                preplaced=cfg.preplaced if training else 0.0,
            )
            return ReplayableEnv(env) if replayable else env

        return _make

    vec_cls: Any = SubprocVecEnv if cfg.vec_env == "subproc" else DummyVecEnv
    venv = vec_cls([factory(i, True) for i in range(st.n_envs)])
    venv.seed(cfg.seed)
    eval_env = DummyVecEnv([factory(10_000, False)])
    eval_env.seed(cfg.seed + 1_000_000)
    return venv, eval_env


def _make_model(cfg: TrainConfig, st: _Settings, venv: Any, out_dir: Path) -> Any:
    """The SB3 (or sb3-contrib) model, logging to ``out_dir``."""
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import PPO, SAC, HerReplayBuffer
    from stable_baselines3.common.logger import configure

    cls: Any = {"ppo": PPO, "sac": SAC, "recurrentppo": RecurrentPPO}[cfg.name]
    hp = dict(st.hp)
    if hp.get("replay_buffer_class") == "HerReplayBuffer":
        hp["replay_buffer_class"] = HerReplayBuffer
    model = cls(st.policy, venv, seed=cfg.seed, device="cpu", verbose=cfg.verbose, **hp)
    model.set_logger(configure(str(out_dir), _log_formats(cfg.verbose)))
    return model


def _callbacks(
    cfg: TrainConfig, st: _Settings, eval_env: Any, out_dir: Path, cpu0: float, initial: int = 0
) -> list[Any]:
    """Periodic evaluation (best model kept), the progress bar (from ``initial`` steps) and
    the CPU budget (counted from ``cpu0``, which a resumed run backdates by the checkpoint's
    CPU time)."""
    from stable_baselines3.common.callbacks import EvalCallback

    callbacks: list[Any] = []
    if cfg.eval_freq > 0:
        callbacks.append(
            EvalCallback(
                eval_env,
                n_eval_episodes=int(cfg.eval_episodes),
                eval_freq=max(int(cfg.eval_freq) // st.n_envs, 1),
                best_model_save_path=str(out_dir / "best"),
                log_path=str(out_dir / "eval"),
                deterministic=True,
                verbose=cfg.verbose,
            )
        )
    if cfg.progress:
        callbacks.append(_progress_callback(int(cfg.steps), initial))
    if cfg.cpu_budget_s:
        callbacks.append(_budget_callback(float(cfg.cpu_budget_s), cpu0))
    return callbacks


def _versions() -> dict[str, Any]:
    """:func:`parts_env.provenance.versions` and those of SB3, sb3-contrib and torch."""
    from parts_env.provenance import versions

    out = dict(versions())
    try:
        from importlib import metadata

        out["stable_baselines3"] = metadata.version("stable-baselines3")
        out["sb3_contrib"] = metadata.version("sb3-contrib")
        out["torch"] = metadata.version("torch")
    except Exception:  # pragma: no cover - metadata missing
        pass
    return out


def _hp_names(hp: dict[str, Any]) -> dict[str, Any]:
    """Hyperparameters with classes named by their names, as the file gives them."""
    return {k: (v.__name__ if isinstance(v, type) else v) for k, v in hp.items()}


@dataclass
class _Clock:
    """CPU and wall time of a run over its segments (a resumed run adds the checkpoint's)."""

    cpu0: float
    wall0: float
    cpu_before: float = 0.0
    wall_before: float = 0.0
    resumed_from: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    #: The DAgger rounds of the run (:class:`baselines.rl.imitation.DaggerRound` as dicts),
    #: carried through checkpoints.
    dagger: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def elapsed(self) -> tuple[float, float]:
        """``(cpu, wall)`` seconds of the run so far, earlier segments included."""
        return (
            self.cpu_before + _cpu_seconds() - self.cpu0,
            self.wall_before + time.perf_counter() - self.wall0,
        )


def _sidecar(
    cfg: TrainConfig, st: _Settings, model: Any, clock: _Clock, out_dir: Path
) -> dict[str, Any]:
    """The model's sidecar: what was trained, how, on which versions, and its evaluations."""
    import numpy as np

    cpu, wall = clock.elapsed()
    hp = st.hp
    meta: dict[str, Any] = {
        "format": 1,
        "algo": cfg.name,
        "her": bool(cfg.her),
        "label": model_label(cfg.stem, cfg.estimator, st.est_kwargs),
        "estimator": cfg.estimator,
        "estimator_kwargs": st.est_kwargs,
        "env_id": "PartsRearrange-v2",
        "env_kwargs": dict(
            n_parts=cfg.n_parts,
            difficulty=cfg.difficulty,
            noise=cfg.noise,
            noise_model=cfg.noise_model,
        ),
        "max_episode_steps": st.max_episode_steps or None,
        "features": "baselines.rl.features:features",
        "reward_scale": st.reward_scale,
        "shaping": cfg.shaping,
        "shaping_kwargs": dict(st.shaping_kwargs or {}),
        "preplaced": cfg.preplaced,
        "residual": cfg.residual,
        "subtask": bool(cfg.subtask),
        "seed": cfg.seed,
        "steps": int(model.num_timesteps),
        "steps_requested": int(cfg.steps),
        "cpu_budget_s": cfg.cpu_budget_s,
        "n_envs": st.n_envs,
        "vec_env": cfg.vec_env,
        "hyperparams": _hp_names(hp) | {"policy": st.policy},
        "cpu_time_s": round(cpu, 1),
        # SubprocVecEnv workers are children of SB3's forkserver, not of this process
        "cpu_time_scope": "this process" if cfg.vec_env == "dummy" else "learner process only",
        "wall_time_s": round(wall, 1),
        "torch_threads": int(cfg.torch_threads),
        "checkpoint_freq": int(cfg.checkpoint_freq),
        "versions": _versions(),
    }
    if clock.dagger:
        meta["dagger"] = {
            "rounds": int(cfg.dagger),
            "episodes_per_round": int(cfg.dagger_episodes),
            "steps": sum(int(r["steps"]) for r in clock.dagger),
            "cpu_time_s": round(sum(float(r["cpu_time_s"]) for r in clock.dagger), 1),
            "log": list(clock.dagger),
        }
    if cfg.init_from is not None:
        meta["init_from"] = _init_from_record(cfg)
    if clock.resumed_from:
        # CPU and wall time count the segments up to each checkpoint resumed from, not the
        # work a killed process did after its last checkpoint (the resumed run redid it)
        meta["resumed_from"] = list(clock.resumed_from)
    evals = out_dir / "eval" / "evaluations.npz"
    if evals.is_file():
        data = np.load(evals)
        meta["evaluations"] = {
            "timesteps": data["timesteps"].tolist(),
            "mean_reward": data["results"].mean(axis=1).round(3).tolist(),
            "success": (
                data["successes"].mean(axis=1).round(3).tolist()
                if "successes" in data and data["successes"].size
                else None
            ),
        }
    return meta


#: The command-line option behind each entry of a run's identity (named when a checkpoint's
#: identity differs from the resuming run's).
_IDENTITY_OPTIONS: dict[str, str] = {
    "algo": "--algo / --recurrent",
    "her": "--her",
    "n_parts": "--parts",
    "difficulty": "--difficulty",
    "noise": "--noise",
    "noise_model": "--noise-model",
    "estimator": "--estimator",
    "estimator_kwargs": "--estimator-kwargs",
    "seed": "--seed",
    "n_envs": "--n-envs",
    "max_episode_steps": "--max-episode-steps",
    "reward_scale": "--reward-scale",
    "shaping": "--shaping",
    "shaping_kwargs": "--shaping-kwargs",
    "preplaced": "--preplaced",
    "residual": "--residual",
    "dagger": "--dagger / --dagger-episodes",
    "subtask": "--subtask",
    "init_from": "--init-from",
    "policy": "--hyperparams",
    "hyperparams": "--hyperparams / --hp",
    "eval_freq": "--eval-freq",
    "eval_episodes": "--eval-episodes",
}


def _identity(cfg: TrainConfig, st: _Settings) -> dict[str, Any]:
    """What a run's weights depend on (as JSON values): a checkpoint resumes only into a run
    with the same identity. ``steps``, the CPU budget, the vec env class (both give the same
    weights), the progress bar, the verbosity and the checkpoint frequency are not in it."""
    ident = {
        "algo": cfg.name,
        "her": bool(cfg.her),
        "n_parts": cfg.n_parts,
        "difficulty": cfg.difficulty,
        "noise": cfg.noise,
        "noise_model": cfg.noise_model,
        "estimator": cfg.estimator,
        "estimator_kwargs": st.est_kwargs,
        "seed": cfg.seed,
        "n_envs": st.n_envs,
        "max_episode_steps": st.max_episode_steps,
        "reward_scale": st.reward_scale,
        "shaping": cfg.shaping,
        "shaping_kwargs": st.shaping_kwargs,
        "preplaced": cfg.preplaced,
        "policy": st.policy,
        "hyperparams": _hp_names(st.hp),
        "eval_freq": cfg.eval_freq,
        "eval_episodes": cfg.eval_episodes,
    }
    if cfg.residual:  # only when on, so the checkpoints of earlier runs stay resumable
        ident["residual"] = cfg.residual
    if cfg.dagger:
        ident["dagger"] = [cfg.dagger, cfg.dagger_episodes]
    if cfg.subtask:
        ident["subtask"] = True
    if cfg.init_from is not None:
        ident["init_from"] = _file_sha256(cfg.init_from)
    out: dict[str, Any] = json.loads(json.dumps(ident, sort_keys=True, default=str))
    return out


def _resume_point(cfg: TrainConfig, st: _Settings) -> tuple[Path, dict[str, Any]] | None:
    """The checkpoint folder and its ``checkpoint.json`` to resume (None for a fresh run),
    checked against this run (:func:`baselines.rl.checkpoint.check_resumable`)."""
    if cfg.resume is False:
        return None
    from baselines.rl.checkpoint import check_resumable, find_checkpoint, read_checkpoint

    folder = find_checkpoint(cfg.resume, Path(cfg.out))
    meta = read_checkpoint(folder)
    check_resumable(meta, _identity(cfg, st), int(cfg.steps), folder, _IDENTITY_OPTIONS)
    now = {"torch_threads": int(cfg.torch_threads), "torch": _versions().get("torch")}
    then = {"torch_threads": meta.get("torch_threads"), "torch": meta["versions"].get("torch")}
    changed = [f"{k} {then[k]} -> {now[k]}" for k in now if then[k] != now[k]]
    if changed:
        warnings.warn(
            f"resuming {str(folder)!r} with {', '.join(changed)}: the run goes on, but its "
            "weights need not be bit-identical to an unbroken run's",
            RuntimeWarning,
            stacklevel=3,
        )
    return folder, meta


def _checkpointing(
    cfg: TrainConfig,
    st: _Settings,
    objects: dict[str, Any],
    clock: _Clock,
    out_dir: Path,
) -> Any:
    """The callback that checkpoints ``objects`` (model, venv, eval_env, eval_callback) into
    ``out_dir/checkpoint`` every ``cfg.checkpoint_freq`` steps."""
    from baselines.rl.checkpoint import checkpoint_callback, write_checkpoint

    model = objects["model"]
    identity = _identity(cfg, st)

    def write() -> None:
        cpu, wall = clock.elapsed()
        meta = {
            "algo": cfg.name,
            "steps": int(model.num_timesteps),
            "steps_requested": int(cfg.steps),
            "identity": identity,
            "cpu_time_s": round(cpu, 3),
            "wall_time_s": round(wall, 3),
            "resumed_from": clock.resumed_from,
            "dagger": clock.dagger,
            "torch_threads": int(cfg.torch_threads),
            "vec_env": cfg.vec_env,
            "versions": _versions(),
        }
        write_checkpoint(out_dir, meta=meta, **objects)

    def on_error(message: str) -> None:
        warnings.warn(f"checkpoints are off for this run: {message}", RuntimeWarning, stacklevel=2)

    return checkpoint_callback(int(cfg.checkpoint_freq), int(model.num_timesteps), write, on_error)


#: Offset of the DAgger env's estimator seed and reset seeds from the run's seed (the
#: training envs use ``seed + rank``, the evaluation env ``seed + 10000`` and resets from
#: ``seed + 1000000``).
DAGGER_SEED_OFFSET = 3_000_000


def _dagger(cfg: TrainConfig, st: _Settings, model: Any) -> list[dict[str, Any]]:
    """Run :func:`baselines.rl.imitation.dagger` on ``model`` in its own env (the training
    stack with the controller's labels, the training shaping); the rounds as dicts."""
    from baselines.rl.imitation import dagger

    seed = cfg.seed + DAGGER_SEED_OFFSET
    env = make_env(
        **_env_kwargs(cfg, st),
        shaping=cfg.shaping,
        shaping_kwargs=st.shaping_kwargs,
        seed=seed,
        expert=True,
        monitor=False,
    )
    try:
        rounds = dagger(
            model,
            env,
            rounds=int(cfg.dagger),
            episodes=int(cfg.dagger_episodes),
            seed=seed,
            progress=cfg.progress,
        )
    finally:
        env.close()
    return [dataclasses.asdict(r) for r in rounds]


def _file_sha256(path: str | Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _init_from(cfg: TrainConfig, model: Any) -> None:
    """Load the policy and value weights of ``cfg.init_from`` into ``model`` (all but the
    action log-std, which keeps ``model``'s ``log_std_init``)."""
    from stable_baselines3 import PPO

    try:
        source = PPO.load(str(cfg.init_from), device="cpu")
    except Exception as exc:  # a zip of another algorithm, or not a model at all
        raise ValueError(
            f"--init-from {cfg.init_from}: cannot be loaded as a PPO model "
            f"({type(exc).__name__}: {exc}); pass a feed-forward PPO model (DIR/ppo.zip)"
        ) from exc
    for what in ("observation_space", "action_space"):
        ours, theirs = getattr(model, what), getattr(source, what)
        if ours != theirs:
            raise ValueError(
                f"--init-from {cfg.init_from}: its {what} is {theirs}, this run's is {ours}; "
                "train with the source model's task, estimator and --subtask setting"
            )
    state = source.policy.state_dict()
    own = model.policy.state_dict()
    if set(state) != set(own) or any(state[k].shape != own[k].shape for k in own):
        shapes = {k: tuple(v.shape) for k, v in state.items()}
        raise ValueError(
            f"--init-from {cfg.init_from}: its network {shapes} is not this run's "
            f"{ {k: tuple(v.shape) for k, v in own.items()} }; pass the source's net_arch in "
            "--hp policy_kwargs"
        )
    if "log_std" in own:
        state["log_std"] = own["log_std"].clone()
    model.policy.load_state_dict(state)


def _init_from_record(cfg: TrainConfig) -> dict[str, Any]:
    """The sidecar's record of the starting model: its path, SHA-256, and its own sidecar's
    steps and CPU time (so a fine-tune's total cost can be read off)."""
    path = Path(cfg.init_from)  # type: ignore[arg-type]
    rec: dict[str, Any] = {"path": str(cfg.init_from), "sha256": _file_sha256(path)}
    side = path.with_suffix(".json")
    if side.is_file():
        src = json.loads(side.read_text())
        rec["steps"] = src.get("steps")
        rec["cpu_time_s"] = src.get("cpu_time_s")
        if "dagger" in src:
            rec["dagger_steps"] = src["dagger"].get("steps")
    return rec


def _learn(
    cfg: TrainConfig,
    st: _Settings,
    objects: dict[str, Any],
    resume: tuple[Path, dict[str, Any]] | None,
    extra: Sequence[Any],
) -> _Clock:
    """Restore the checkpoint (if resuming), then ``model.learn`` up to ``cfg.steps``."""
    from stable_baselines3.common.callbacks import CallbackList, EvalCallback

    from baselines.rl.checkpoint import restore_checkpoint, restore_progress_log

    model, out_dir = objects["model"], Path(cfg.out)
    clock = _Clock(cpu0=_cpu_seconds(), wall0=time.perf_counter())
    if resume is not None:
        meta = resume[1]
        clock.cpu_before, clock.wall_before = float(meta["cpu_time_s"]), float(meta["wall_time_s"])
        clock.resumed_from = [
            *meta.get("resumed_from", []),
            {"steps": int(meta["steps"]), "cpu_time_s": float(meta["cpu_time_s"])},
        ]
        clock.dagger = list(meta.get("dagger", []))
    elif cfg.dagger:
        clock.dagger = _dagger(cfg, st, objects["model"])
    elif cfg.init_from is not None:
        _init_from(cfg, objects["model"])
    done = int(resume[1]["steps"]) if resume is not None else 0
    callbacks = _callbacks(
        cfg, st, objects["eval_env"], out_dir, clock.cpu0 - clock.cpu_before, initial=done
    )
    eval_cb = next((c for c in callbacks if isinstance(c, EvalCallback)), None)
    objects = {**objects, "eval_callback": eval_cb}
    if resume is not None:
        restore_checkpoint(resume[0], callbacks=callbacks, **objects)
        restore_progress_log(resume[0], model)
    if cfg.checkpoint_freq > 0:
        callbacks.append(_checkpointing(cfg, st, objects, clock, out_dir))
    model.learn(
        total_timesteps=int(cfg.steps) - int(model.num_timesteps),
        callback=CallbackList([*callbacks, *extra]),
        reset_num_timesteps=resume is None,
    )
    return clock


def train(
    config: TrainConfig | None = None, /, *, callbacks: Sequence[Any] = (), **kwargs: Any
) -> Path:
    """Train one model and save it with its sidecar; returns the model's path.

    Parameters
    ----------
    config : TrainConfig, optional
        The run; keyword arguments are :class:`TrainConfig` fields and replace the config's
        (``train(n_parts=2, steps=10_000)`` is ``train(TrainConfig(n_parts=2, steps=10_000))``).
    callbacks : sequence of stable_baselines3 callbacks
        Called after the built-in ones (evaluation, progress bar, CPU budget, checkpoints).

    Returns
    -------
    Path
        ``out/ALGO.zip``; its sidecar is ``out/ALGO.json`` (the best periodic evaluation's
        model, if any, is ``out/best/best_model.zip``).

    Raises
    ------
    baselines.rl.checkpoint.CheckpointError
        ``resume`` finds no checkpoint, or one written with other settings (a ValueError).
    """
    import torch

    cfg = dataclasses.replace(config, **kwargs) if config is not None else TrainConfig(**kwargs)
    st = _settings(cfg)
    resume = _resume_point(cfg, st)
    torch.set_num_threads(int(cfg.torch_threads))
    out_dir = Path(cfg.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    venv, eval_env = _vec_envs(cfg, st, replayable=cfg.checkpoint_freq > 0 or resume is not None)
    try:
        model = _make_model(cfg, st, venv, out_dir)
        objects = {"model": model, "venv": venv, "eval_env": eval_env}
        clock = _learn(cfg, st, objects, resume, callbacks)
    finally:
        venv.close()
        eval_env.close()
    meta = _sidecar(cfg, st, model, clock, out_dir)
    path = out_dir / f"{cfg.stem}.zip"
    model.save(path)
    _write_json(path.with_suffix(".json"), meta)
    best = out_dir / "best" / "best_model.zip"
    if best.is_file():
        _write_json(best.with_suffix(".json"), {**meta, "selected": "best periodic evaluation"})
    return path


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
    shutil.move(str(tmp), str(path))


def _json_dict(value: str) -> dict[str, Any]:
    try:
        out = json.loads(value)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc}): {value!r}") from None
    if not isinstance(out, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {value!r}")
    return out


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to a ``parts-bench`` subparsers object.

    The parser's default ``func`` is :func:`cmd_train` (``args.func(args) -> int``).
    """
    p: argparse.ArgumentParser = subparsers.add_parser(
        "train",
        help="train a Stable-Baselines3 policy (PPO, SAC+HER, RecurrentPPO) on the belief",
        description="Train PPO, SAC (+HER) or RecurrentPPO on PartsRearrange-v2 through "
        "EstimatorWrapper (the policy sees the estimator's belief; --estimator raw: the raw "
        "noisy readings). Saves DIR/ALGO.zip and its JSON sidecar for --policy PATH. "
        "Needs the rl extra: pip install 'parts-rearrange[rl]'.",
    )
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    p.add_argument("--her", action="store_true", help="SAC with HerReplayBuffer (future, k=4)")
    p.add_argument(
        "--recurrent", action="store_true", help="PPO with an LSTM (sb3-contrib RecurrentPPO)"
    )
    _add_task_arguments(p)
    _add_run_arguments(p)
    _add_reward_arguments(p)
    _add_algorithm_arguments(p)
    p.set_defaults(func=cmd_train)
    return p


def _add_task_arguments(p: argparse.ArgumentParser) -> None:
    """The task and the belief the policy sees."""
    p.add_argument("--parts", type=int, default=1, help="number of parts p (default 1)")
    p.add_argument(
        "--difficulty",
        type=parse_difficulty,
        default=None,
        help="easy | medium | hard | a float | none (default: medium for p >= 2)",
    )
    p.add_argument("--noise", type=parse_noise, default="medium", help="none|low|medium|high")
    p.add_argument(
        "--noise-model", default="gaussian", choices=["gaussian", "student_t", "outliers"]
    )
    p.add_argument(
        "--estimator", default="opt-pf", help="raw | kalman | sir-pf | opt-pf | module:Class"
    )
    p.add_argument(
        "--estimator-kwargs",
        type=_json_dict,
        default=None,
        metavar="JSON",
        help="estimator keyword arguments, e.g. '{\"n_particles\": 100}'",
    )


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Steps, seed, output, parallel envs, evaluation."""
    p.add_argument("--steps", type=int, default=100_000, help="environment steps (total)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--n-envs", type=int, default=None, help="parallel envs (default from the yml)")
    p.add_argument(
        "--vec-env",
        choices=["dummy", "subproc"],
        default="dummy",
        help="DummyVecEnv (default, one process) or SubprocVecEnv",
    )
    p.add_argument(
        "--eval-freq", type=int, default=25_000, help="evaluate every F steps (0: never)"
    )
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    p.add_argument(
        "--checkpoint-freq",
        type=int,
        default=100_000,
        metavar="N",
        help="write DIR/checkpoint (weights, optimizer, replay buffer, envs, random streams) "
        "every N steps, at a rollout boundary, and at the end (default 100000; 0: never)",
    )
    p.add_argument(
        "--resume",
        nargs="?",
        const=True,
        default=False,
        metavar="CHECKPOINT",
        help="continue a killed or finished run from DIR/checkpoint (or the CHECKPOINT folder) "
        "up to --steps, with the same settings as the run that wrote it (they are checked). "
        "Exact: the weights equal an unbroken run's on the same torch version, thread count "
        "and CPU; work after the last checkpoint is redone",
    )


def _add_reward_arguments(p: argparse.ArgumentParser) -> None:
    """Episode limit, reward scale, shaping and the curriculum."""
    p.add_argument(
        "--max-episode-steps",
        type=int,
        default=None,
        help="training TimeLimit (default 200 + 200 p; 0: the env's own 800 + 500 p)",
    )
    p.add_argument(
        "--reward-scale",
        type=float,
        default=None,
        help="multiplier of the (shaped) reward (default 0.1, or 1 with --shaping potential)",
    )
    p.add_argument(
        "--shaping",
        choices=["none", "potential"],
        default="none",
        help="potential-based shaping on the belief (PPO only; default none)",
    )
    p.add_argument(
        "--preplaced",
        type=float,
        default=0.0,
        metavar="P",
        help="curriculum: fraction of training episodes that start with one part on its goal "
        "(default 0; evaluation always runs the full task)",
    )
    p.add_argument(
        "--residual",
        type=float,
        default=0.0,
        metavar="SCALE",
        help="residual RL: the action is the analytic controller's plus SCALE (in (0, 1]) "
        "times the policy's output, which also sees the controller's action (default 0: off)",
    )
    p.add_argument(
        "--subtask",
        action="store_true",
        help="the policy also sees the analytic controller's subtask (target part, phase); "
        "at evaluation the controller runs inside the policy (PPO only)",
    )
    p.add_argument(
        "--dagger",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="warm start: ROUNDS rounds of DAgger from the analytic controller before PPO "
        "(round 0 the controller drives, then the policy; default 0: off)",
    )
    p.add_argument(
        "--dagger-episodes",
        type=int,
        default=40,
        metavar="N",
        help="episodes per DAgger round (default 40)",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="MODEL.zip",
        help="fine-tune: PPO starts from this saved PPO model's weights (e.g. a --dagger "
        "--steps 0 run), its action log-std reset to the hyperparameters' log_std_init",
    )
    p.add_argument(
        "--shaping-kwargs",
        type=_json_dict,
        default=None,
        metavar="JSON",
        help="ShapingWrapper/potential kwargs (default "
        '{"scale": 1, "env_weight": 0.01, "success_bonus": 10}; also path_cost, w_goal, '
        "w_bearing, grasp_bonus)",
    )


def _add_algorithm_arguments(p: argparse.ArgumentParser) -> None:
    """Hyperparameters, threads, the CPU budget, output verbosity."""
    p.add_argument(
        "--hyperparams", default=None, metavar="YML", help="rl-zoo3 file (default: shipped)"
    )
    p.add_argument(
        "--hp",
        type=_json_dict,
        default=None,
        metavar="JSON",
        help="hyperparameter overrides, e.g. '{\"learning_rate\": 1e-4}'",
    )
    p.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads (default 1; the weights depend on it)",
    )
    p.add_argument(
        "--cpu-budget",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop after this much CPU time (the sidecar records the steps taken)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--verbose", type=int, default=0)


def cmd_train(args: argparse.Namespace) -> int:
    """Run :func:`train` from parsed arguments; prints the sidecar as JSON."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print(
            "parts-bench train needs the rl extra: pip install 'parts-rearrange[rl]'",
            file=sys.stderr,
        )
        return 2
    path = train(
        algo=args.algo,
        her=args.her,
        recurrent=args.recurrent,
        n_parts=args.parts,
        difficulty=args.difficulty,
        noise=args.noise,
        noise_model=args.noise_model,
        estimator=args.estimator,
        estimator_kwargs=args.estimator_kwargs,
        steps=args.steps,
        seed=args.seed,
        out=args.out,
        n_envs=args.n_envs,
        vec_env=args.vec_env,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        max_episode_steps=args.max_episode_steps,
        reward_scale=args.reward_scale,
        shaping=args.shaping,
        shaping_kwargs=args.shaping_kwargs,
        preplaced=args.preplaced,
        residual=args.residual,
        subtask=args.subtask,
        dagger=args.dagger,
        dagger_episodes=args.dagger_episodes,
        init_from=args.init_from,
        hyperparams_file=args.hyperparams,
        overrides=args.hp,
        torch_threads=args.torch_threads,
        cpu_budget_s=args.cpu_budget,
        progress=not args.no_progress,
        verbose=args.verbose,
        checkpoint_freq=args.checkpoint_freq,
        resume=args.resume,
    )
    meta = json.loads(path.with_suffix(".json").read_text())
    summary = {k: meta[k] for k in ("label", "steps", "cpu_time_s", "wall_time_s")}
    summary["model"] = str(path)
    if meta.get("evaluations"):
        summary["last_eval_success"] = (meta["evaluations"]["success"] or [None])[-1]
    print(json.dumps(summary))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m baselines.rl.train ...`` (the same options as ``parts-bench train``)."""
    parser = argparse.ArgumentParser(prog="python -m baselines.rl.train")
    sub = parser.add_subparsers(dest="command")
    add_train_parser(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "train":
        argv = ["train", *argv]
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, TypeError) as exc:
        print(f"train: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
