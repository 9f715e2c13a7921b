"""The harness's episode function: build a method, run it on a suite episode, score it.

:func:`evaluate_episode` is what :func:`leaderboard.runner.run_suite` calls in every worker
(``"leaderboard.evaluate:evaluate_episode"``). It builds the env of the episode's cell, the
method's policy (``nav``, ``module:Class``, ``path.py:Class`` or a saved SB3 model) and
estimator (a built-in name, a third-party spec, or the harness-internal ``oracle``), runs the
episode, and returns JSON metrics. The method only ever sees observations and the task; the
truth is read here, from the unwrapped env.

Suites whose truth is the seed's eq. 9 (``crlb-v3``, ``withheld-v2``) are run by
:mod:`leaderboard.eq9`; there the estimator is handed no command and its closed-loop map
comes from a controller run on its own estimate, so outside the ``oracle`` reference no
estimator receives anything computed from the truth in any suite.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.model import VARIANCE_FLOOR, floored_cov
from leaderboard import crlb
from leaderboard.consistency import excess_kurtosis, nees_metrics
from leaderboard.episode import EpisodeResult, run_episode
from leaderboard.isolation import is_remote
from leaderboard.methods import OracleEstimator, build_estimator, build_policy
from leaderboard.records import MethodSpec
from leaderboard.suites import EpisodeSpec
from parts_env.env import PartsRearrangeEnv
from parts_env.geometry import wrap_angle
from parts_env.task import Task

__all__ = [
    "OracleEstimator",
    "build_estimator",
    "build_policy",
    "consistency_metrics",
    "env_bound",
    "evaluate_episode",
    "excess_kurtosis",
    "parts_bound_gap",
]


def env_bound(task: Task, steps: int) -> NDArray[np.float64]:
    """Position CRLB per step for the environment's truth (``F̃ = I``, docs/MODEL.md §6.4).

    With the command a known input the full bound is the Kalman covariance of the position;
    returns ``(steps + 1,)`` values of ``sqrt(J⁻¹[x,x] + J⁻¹[y,y])``.
    """
    eye = np.broadcast_to(np.eye(2), (steps, 2, 2))
    q = task.proc_cov[:2, :2]
    r = floored_cov(task.meas_cov[:2, :2], VARIANCE_FLOOR)
    j = crlb.posterior_crlb(eye, q, r)
    return crlb.crlb_position(j)


def _make_env(episode: EpisodeSpec) -> PartsRearrangeEnv:
    cell = dict(episode.cell)
    known = {"n_parts", "difficulty", "noise", "noise_model"}
    overrides = {k: v for k, v in cell.items() if k not in known}
    return PartsRearrangeEnv(
        n_parts=int(cell.get("n_parts", 6)),
        difficulty=cell.get("difficulty"),
        noise=cell.get("noise", "medium"),
        noise_model=cell.get("noise_model", "gaussian"),
        **overrides,
    )


def _layout_options(env: PartsRearrangeEnv, episode: EpisodeSpec) -> dict[str, Any] | None:
    """Reset options that fix the arrangement when it comes from another seed."""
    if episode.arrangement_seed == episode.env_seed:
        return None
    env.reset(seed=episode.arrangement_seed)
    st = env.true_state()
    goals = env.task.goals_array
    return {"layout": {"robot": st.robot.tolist(), "parts": st.parts.tolist(), "goals": goals}}


def parts_bound_gap(result: EpisodeResult, task: Task) -> float | None:
    """``crlb_gap`` of the parts on their contact-free stretches from the start.

    A part that nothing has touched, grasped or held since the episode began is a static
    2-D position read every step with ``N(0, σ² I)`` noise: after ``k + 1`` readings its
    bound is ``J⁻¹ = σ²/(k + 1) I`` (the same prior as the filters' ``N(z₀, σ² I)``), so
    ``CRLB_k² = 2σ²/(k + 1)``. Each part's stretch ends at the step of its first contact
    (``info["touched"]``) or grasp; the gap is the RMS ratio over every (part, step) of the
    stretches (1 = efficient). None without part estimates, under noise ``none`` or a
    non-Gaussian noise model (no Gaussian bound).
    """
    if result.parts_estimates is None or task.noise_free or task.noise_model != "gaussian":
        return None
    k_all, p = result.parts_estimates.shape[:2]
    end = np.full(p, k_all)
    for k, info in enumerate(result.infos, start=1):
        for j in info["touched"]:
            end[j] = min(end[j], k)
        if info.get("grasped") is not None:
            end[int(info["grasped"])] = min(end[int(info["grasped"])], k)
    var = float(floored_cov(task.part_meas_cov, VARIANCE_FLOOR)[0, 0])
    err2: list[float] = []
    bound2: list[float] = []
    for j in range(p):
        n = int(end[j])
        if n == 0:
            continue
        e = result.parts_estimates[:n, j] - result.parts[:n, j]
        err2.extend(np.sum(e * e, axis=1).tolist())
        bound2.extend((2.0 * var / np.arange(1, n + 1)).tolist())
    if not err2:
        return None
    return float(np.sqrt(np.mean(err2)) / np.sqrt(np.mean(bound2)))


def consistency_metrics(
    result: EpisodeResult, free: NDArray[np.bool_] | None = None
) -> dict[str, Any]:
    """NEES of the robot pose (3-D, heading error wrapped) and of the parts (2-D per part),
    over every step and over the contact-free steps ``free``
    (:func:`leaderboard.consistency.nees_metrics`; each value is the mean NEES divided by the
    dimension, ideal 1, and the share inside the per-step 95 % χ² interval, ideal 0.95)."""
    if result.estimates is None or result.robot_covs is None or result.parts_covs is None:
        return {}
    assert result.parts_estimates is not None
    err = result.estimates - result.robot
    err[:, 2] = wrap_angle(err[:, 2])
    perr = result.parts_estimates - result.parts
    out: dict[str, Any] = {}
    for name, mask in (("", None), ("_free", free)):
        if name and mask is None:
            continue
        robot = nees_metrics(err, result.robot_covs, mask)
        parts = nees_metrics(perr, result.parts_covs, mask)
        out[f"nees_robot{name}"] = robot["nees"]
        out[f"nees_robot_inside{name}"] = robot["inside"]
        out[f"nees_parts{name}"] = parts["nees"]
        out[f"nees_parts_inside{name}"] = parts["inside"]
    return out


def score(
    result: EpisodeResult,
    task: Task,
    extra: dict[str, Any],
    *,
    bound: str = "env",
    consistency: bool = True,
) -> dict[str, Any]:
    """JSON metrics of an episode on the environment's truth.

    ``bound`` is the suite's: ``"none"`` (e.g. heavy-tailed noise, where no Gaussian bound
    applies) records no ``crlb_gap``, ``crlb_gap_free`` or ``crlb_gap_parts``.
    ``consistency`` adds the NEES of the robot and the parts (:func:`consistency_metrics`);
    the harness turns it off for the ``oracle`` reference (a point mass has no NEES) and it
    is skipped on noise-free tasks (the covariances there are the filters' variance floor).
    """
    metrics: dict[str, Any] = dict(result.summary)
    metrics.pop("seed", None)
    contact = np.zeros(result.steps + 1, dtype=bool)
    for k, info in enumerate(result.infos, start=1):
        c = info["contacts"]
        contact[k] = bool(c["robot_part"] or c["held_part"] or c["wall"]) or bool(info["touched"])
    metrics["contact_steps"] = int(contact.sum())
    # contact-free stretches: a contact step and the one after it are left out
    free = ~(contact | np.roll(contact, 1))
    free[0] = True
    if result.estimates is not None and not task.noise_free and bound != "none":
        err = result.estimates[:, :2] - result.robot[:, :2]
        per_step = env_bound(task, result.steps)
        metrics["crlb_gap"] = crlb.crlb_gap(err, per_step)
        metrics["crlb_gap_free"] = crlb.crlb_gap(err, per_step, mask=free)
        gap_parts = parts_bound_gap(result, task)
        if gap_parts is not None:
            metrics["crlb_gap_parts"] = gap_parts
    if consistency and result.estimates is not None and not task.noise_free:
        metrics.update(consistency_metrics(result, free))
    metrics.update(extra)
    return metrics


def evaluate_episode(method: MethodSpec, episode: EpisodeSpec) -> dict[str, Any]:
    """Run ``method`` on ``episode`` and return its metrics (the runner's episode function)."""
    if episode.truth == "eq9":
        from leaderboard.eq9 import evaluate_eq9

        return evaluate_eq9(method, episode)
    if episode.truth != "env":
        raise ValueError(f"unknown truth process {episode.truth!r}; expected 'env' or 'eq9'")
    env = _make_env(episode)
    try:
        options = _layout_options(env, episode)
        policy = build_policy(
            method.policy, dict(method.policy_kwargs), defaults=episode.policy_defaults
        )
        estimator = build_estimator(
            method.estimator,
            dict(method.estimator_kwargs),
            env,
            defaults=episode.estimator_defaults,
        )
        kurt: list[float] = []

        def on_estimate(k: int, est: Estimate) -> None:
            if est.particles is not None and est.weights is not None:
                kurt.append(excess_kurtosis(est.particles, est.weights))

        result = run_episode(
            env,
            policy,
            estimator,
            seed=episode.env_seed,
            options=options,
            estimator_rng=episode.rng("estimator"),
            on_estimate=on_estimate,
            deadline=episode.deadline,
        )
        extra: dict[str, Any] = {}
        if kurt:
            extra["kurtosis_excess"] = float(np.nanmean(kurt))
        if is_remote(policy) or is_remote(estimator):
            extra["isolation"] = "process"  # a plug-in ran in its own process
        return score(
            result,
            env.task,
            extra,
            bound=episode.bound,
            consistency=method.estimator != "oracle",
        )
    finally:
        env.close()
