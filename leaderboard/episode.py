"""Run one episode of a policy (and optionally an estimator) and score it on the truth."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from estimators.base import validate_estimate
from leaderboard.outcome import episode_outcome
from parts_env import metrics
from parts_env.arrangement import difficulty
from parts_env.metrics import episode_collisions

__all__ = ["EpisodeResult", "check_estimate", "run_episode"]


@dataclass
class EpisodeResult:
    """Recorded truth, estimates and scores of one episode.

    Attributes
    ----------
    robot : (K+1, 3) ndarray
        True robot poses.
    parts : (K+1, p, 2) ndarray
        True part positions.
    estimates : (K+1, 3) ndarray or None
        Estimated robot poses (None without an estimator: the raw observation is used).
    parts_estimates : (K+1, p, 2) ndarray or None
        Estimated part positions.
    robot_covs : (K+1, 3, 3) ndarray or None
        The estimator's robot pose covariances.
    parts_covs : (K+1, p, 2, 2) ndarray or None
        The estimator's part covariances.
    infos : list of dict
        The env's per-step ``info``.
    outcome : str
        How the episode ended: ``success`` (the env terminated), ``policy_stop`` (the policy
        reported ``done``), ``give_up`` (it did, with ``gave_up`` true) or ``truncated``
        (the env's step limit); see :mod:`leaderboard.outcome`.
    """

    seed: int | None
    robot: NDArray[np.float64]
    parts: NDArray[np.float64]
    estimates: NDArray[np.float64] | None
    parts_estimates: NDArray[np.float64] | None
    robot_covs: NDArray[np.float64] | None
    parts_covs: NDArray[np.float64] | None
    infos: list[dict[str, Any]]
    success: bool
    steps: int
    truncated: bool
    wall_time: float
    outcome: str
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Trace:
    """What :func:`run_episode` records as the episode runs."""

    truth: list[Any] = field(default_factory=list)  # the env's true states, (K+1)
    infos: list[dict[str, Any]] = field(default_factory=list)  # per-step info, (K)
    est_hist: list[NDArray[np.float64]] = field(default_factory=list)  # (3,) robot means
    part_hist: list[NDArray[np.float64]] = field(default_factory=list)  # (p, 2) part means
    rcov_hist: list[NDArray[np.float64]] = field(default_factory=list)  # (3, 3)
    pcov_hist: list[NDArray[np.float64]] = field(default_factory=list)  # (p, 2, 2)

    def keep(self, est: Any) -> None:
        """Append an estimate's means and covariances (as float arrays)."""
        self.est_hist.append(np.asarray(est.robot_mean, dtype=float))
        self.part_hist.append(np.asarray(est.parts_mean, dtype=float))
        self.rcov_hist.append(np.asarray(est.robot_cov, dtype=float))
        self.pcov_hist.append(np.asarray(est.parts_cov, dtype=float))


class _Ending(NamedTuple):
    """How the step loop of :func:`run_episode` ended."""

    steps: int
    terminated: bool
    truncated: bool
    policy_done: bool
    gave_up: bool


def check_estimate(est: Any, n_parts: int, k: int) -> None:
    """Validate the estimator's output at step ``k`` (:func:`estimators.base.validate_estimate`:
    shapes, finite values, symmetric PSD covariances); the error names the step and field."""
    try:
        validate_estimate(est, n_parts)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"the estimator's output at step {k}: {exc}") from exc


def _start(
    policy: Any,
    estimator: Any,
    obs: Any,
    task: Any,
    estimator_rng: np.random.Generator | None,
    on_estimate: Any,
    trace: _Trace,
) -> Any:
    """Reset the estimator (bind its closed-loop model to the policy) and the policy.

    Returns
    -------
    Estimate or None
        The estimator's first estimate (kept in ``trace``), None without an estimator.

    Raises
    ------
    ValueError
        An estimator without ``estimator_rng``, or a closed-loop one with a policy that has
        no ``closed_loop_map``.
    """
    est = None
    if estimator is not None:
        if estimator_rng is None:
            raise ValueError("an estimator needs estimator_rng= (its own random stream)")
        est = estimator.reset(obs, task, rng=estimator_rng)
        check_estimate(est, task.n_parts, 0)
        trace.keep(est)
        if on_estimate is not None:
            on_estimate(0, est)
    if getattr(estimator, "motion", None) == "closed-loop":
        if not hasattr(policy, "closed_loop_map"):
            raise ValueError(
                "the closed-loop motion model evaluates the analytic controller's law at each "
                f"particle, but the policy {type(policy).__name__} exposes no closed_loop_map; "
                "use the 'nav' policy or motion='control-input'"
            )
        estimator.bind_closed_loop(policy.closed_loop_map)
    policy.reset(obs, task)
    return est


def _frame(env: Any, est: Any, policy: Any, k: int) -> Any:
    """``env.render()`` with the estimate drawn over the scene and a caption: the step and,
    for the analytic controller, its phase and target part."""
    caption = f"step {k}"
    phase, target = getattr(policy, "phase", None), getattr(policy, "target", None)
    if phase is not None:
        caption += f" · {phase}" + (f" part {target}" if target is not None else "")
    env.unwrapped.set_overlay(est, caption=caption)
    return env.render()


def _loop(
    env: Any,
    policy: Any,
    estimator: Any,
    est: Any,
    obs: Any,
    trace: _Trace,
    *,
    frames: list[NDArray[np.uint8]] | None,
    frame_every: int,
    on_estimate: Any,
    deadline: float | None,
) -> _Ending:
    """Step the env with the policy's actions until it ends or the policy reports done.

    Returns
    -------
    _Ending

    Raises
    ------
    TimeoutError
        Past ``deadline`` (checked every 64 steps).
    """
    base = env.unwrapped
    terminated = truncated = False
    k = 0
    if frames is not None:
        frames.append(_frame(env, est, policy, 0))
    policy_done = gave_up = False
    while not (terminated or truncated):
        action = policy.act(est, obs)
        if getattr(policy, "done", False):
            # the policy stops: it believes the task is finished (the seed's t_f) or, with
            # gave_up, it has given up on some part
            policy_done = True
            gave_up = bool(getattr(policy, "gave_up", False))
            break
        obs, _, terminated, truncated, info = env.step(action)
        k += 1
        trace.infos.append(info)
        trace.truth.append(base.true_state())
        if estimator is not None:
            est = estimator.step(action, obs)
            check_estimate(est, base.task.n_parts, k)
            trace.keep(est)
            if on_estimate is not None:
                on_estimate(k, est)
        if deadline is not None and k % 64 == 0 and time.monotonic() > deadline:
            raise TimeoutError(f"episode exceeded its time budget after {k} steps")
        if frames is not None and (k % frame_every == 0 or terminated or truncated):
            frames.append(_frame(env, est, policy, k))
    return _Ending(k, bool(terminated), bool(truncated), policy_done, gave_up)


def _result(seed: int | None, trace: _Trace, end: _Ending, t0: float) -> EpisodeResult:
    """The :class:`EpisodeResult` of a finished episode (its summary not yet filled in)."""
    return EpisodeResult(
        seed=seed,
        robot=np.array([s.robot for s in trace.truth]),
        parts=np.array([s.parts for s in trace.truth]),
        estimates=np.array(trace.est_hist) if trace.est_hist else None,
        parts_estimates=np.array(trace.part_hist) if trace.part_hist else None,
        robot_covs=np.array(trace.rcov_hist) if trace.rcov_hist else None,
        parts_covs=np.array(trace.pcov_hist) if trace.pcov_hist else None,
        infos=trace.infos,
        success=end.terminated,
        steps=end.steps,
        truncated=end.truncated,
        wall_time=time.perf_counter() - t0,
        outcome=episode_outcome(
            terminated=end.terminated,
            truncated=end.truncated,
            policy_done=end.policy_done,
            gave_up=end.gave_up,
        ),
    )


def _summary(result: EpisodeResult, task: Any, policy_done: bool) -> dict[str, Any]:
    """The episode's JSON summary: success, steps, dry, kh, outcome, collisions, difficulty,
    seed, and (with estimates) the RMSE of the robot position and of the parts."""
    robot, parts = result.robot, result.parts
    n_coll, by_kind = episode_collisions(result.infos)
    summary = {
        "success": result.success,
        "steps": result.steps,
        "dry": metrics.dry(robot[:, :2], parts[0], task),
        "kh": metrics.kh(parts[-1], task),
        "policy_done": policy_done,
        "outcome": result.outcome,
        "collisions": int(n_coll),
        "collisions_by_kind": {key: int(v) for key, v in by_kind.items()},
        "difficulty": difficulty(task.goals_array, task.radii),
        "seed": result.seed,
    }
    if result.estimates is not None:
        err = result.estimates[:, :2] - robot[:, :2]
        summary["rmse_robot"] = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
        assert result.parts_estimates is not None
        perr = result.parts_estimates - parts
        summary["rmse_parts"] = float(np.sqrt(np.mean(np.sum(perr**2, axis=2))))
    return summary


def run_episode(
    env: Any,
    policy: Any,
    estimator: Any = None,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    estimator_rng: np.random.Generator | None = None,
    frames: list[NDArray[np.uint8]] | None = None,
    frame_every: int = 1,
    on_estimate: Any = None,
    deadline: float | None = None,
) -> EpisodeResult:
    """Run ``policy`` (fed by ``estimator``, or the raw observation) until the episode ends.

    The episode ends when the env terminates (true success) or truncates, or when the policy
    reports ``done`` (the analytic controller does once every part looks placed on its
    estimate: the seed's ``t_f``; ``summary["policy_done"]`` then says so).

    ``summary["outcome"]`` (and ``EpisodeResult.outcome``) says which: ``success`` when the
    env terminated; ``give_up`` when the policy reported ``done`` with a true ``gave_up``
    attribute (bounded retries on some part exhausted; a policy without the attribute never
    gives up), ``policy_stop`` when it reported ``done`` otherwise (``policy_done`` is true
    for both); ``truncated`` when the env truncated (:mod:`leaderboard.outcome`).

    Parameters
    ----------
    env : gymnasium.Env
        A ``PartsRearrange`` env (any wrappers); the truth is read from ``env.unwrapped``.
    policy : baselines.Policy
    estimator : estimators.Estimator, optional
        Without one, the policy gets ``None`` and uses the raw observation.
    seed : int, optional
        Reset seed.
    estimator_rng : numpy.random.Generator, optional
        The estimator's stream (required with an estimator).
    frames : list, optional
        If given (and the env renders ``rgb_array``), frames are appended to it.
    on_estimate : callable, optional
        ``on_estimate(k, estimate)`` after every estimator update (diagnostics such as the
        posterior kurtosis need the particles).
    deadline : float, optional
        A ``time.monotonic()`` deadline; past it the episode raises ``TimeoutError``.
    """
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed, options=options)
    base = env.unwrapped
    task = base.task
    trace = _Trace(truth=[base.true_state()])
    est = _start(policy, estimator, obs, task, estimator_rng, on_estimate, trace)
    end = _loop(
        env,
        policy,
        estimator,
        est,
        obs,
        trace,
        frames=frames,
        frame_every=frame_every,
        on_estimate=on_estimate,
        deadline=deadline,
    )
    result = _result(seed, trace, end, t0)
    result.summary = _summary(result, task, end.policy_done)
    return result
