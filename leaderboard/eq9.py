"""The seed's CRLB study (suite ``crlb-v3``): truth by eq. 9 and both Cramér-Rao bounds.

Truth (the seed's CRLB study, docs/MODEL.md §4.7): ``r_{k+1} = f(r_k) + η_k`` with
``f(x) = x + τ·u(x)``, the control law of the analytic controller evaluated at the *true*
state with the *true* parts; no physics, parts move only when carried (rigidly, at their
grasp pose). The truth's controller is the harness's: it moves the truth and gives the
bound its Jacobians, and nothing it computes reaches the estimator.

The estimator is handed only the readings ``z_k = r_k + ν_k`` (and noisy part readings), and
never the command (``action=None``: the command is the law at the true state). A second
controller, the *belief's*, is run as the environment harness runs the policy
(:func:`leaderboard.episode.run_episode`): it acts on the estimator's estimate of the
previous step and the latest reading (its action is discarded: the truth's controller moves
the truth), and a ``closed-loop`` estimator is bound to its map, so the subtask the filter's
motion model evaluates at each particle (target part, engage or move, grasp distance) is
planned on the filter's own estimate. It follows the truth's grasps through the reading's
exact gripper flag and held index. The bound's ``F̃_k = I + τ ∂u/∂x`` is the analytic
Jacobian of the law at the true state (eq. 11), and both bounds run along the true
trajectory:

* full (Tichavský et al. 1998): ``J_{k+1} = (Σ_η + F̃ J_k⁻¹ F̃ᵀ)⁻¹ + Σ_ν⁻¹``;
* the seed's eq. 10 (no process noise): ``J_{k+1} = F̃⁻ᵀ J_k F̃⁻¹ + Σ_ν⁻¹``, flagged invalid
  where ``F̃`` is singular (pseudo-inverse there).

Each episode returns per-step lists (``sq_err``, ``bound_full_sq``, ``bound_seed_sq``,
``seed_valid``, ``phase``) so that the Monte-Carlo RMSE and the bounds combine across runs in
the squared domain (docs/MODEL.md §6.4); a suite with ``per_step = false`` drops them
(:data:`PER_STEP_KEYS`).

Each episode also returns its ``outcome`` (:mod:`leaderboard.outcome`) by the rule of
:func:`leaderboard.episode.run_episode`: the loop has no policy stop (the controllers only
plan here), so a run is ``success`` when every part reached its goal and ``truncated`` when
it used up its ``max_steps``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.nav import NavigationController
from estimators.base import Estimate
from estimators.model import closed_loop_fd, command_displacement
from leaderboard import crlb
from leaderboard.consistency import excess_kurtosis, nees_metrics
from leaderboard.methods import build_estimator, build_policy
from leaderboard.outcome import episode_outcome
from leaderboard.records import MethodSpec
from leaderboard.suites import EpisodeSpec
from parts_env.control import Subtask
from parts_env.env import PartsRearrangeEnv, env_streams
from parts_env.geometry import grasp_candidate, wrap_angle
from parts_env.metrics import success as all_placed
from parts_env.spaces import observation_size
from parts_env.task import Task

__all__ = ["evaluate_eq9", "simulate_eq9"]

FloatArray = NDArray[np.float64]
#: A valid eq. 10 position bound below this (units) has decayed to nothing.
DECAYED_BOUND = 3e-6
#: The per-step series of a record (Figs 4-6) and what the ensemble bound needs (the
#: Jacobians, the noise covariances): dropped by suites with ``per_step = false``.
PER_STEP_KEYS = (
    "sq_err",
    "bound_full_sq",
    "bound_seed_sq",
    "seed_valid",
    "phase",
    "jacobian",
    "proc_cov",
    "meas_cov",
)


def _rot(theta: float) -> FloatArray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _obs(
    task: Task,
    pose: FloatArray,
    parts: FloatArray,
    closed: bool,
    held: int | None,
    rng: np.random.Generator | None,
) -> dict[str, NDArray[np.float32]]:
    """An observation in the env's layout; noisy (Gaussian, docs/MODEL.md §4.4) given ``rng``."""
    p = task.n_parts
    z_pose = pose.copy()
    z_parts = parts.copy()
    if rng is not None:
        z_pose = z_pose + rng.standard_normal(3) * np.sqrt(np.diag(task.meas_cov))
        z_parts = z_parts + rng.standard_normal((p, 2)) * np.sqrt(task.meas_var)
    z_pose[2] = float(wrap_angle(z_pose[2]))
    lo, hi = task.sensor_low, task.sensor_high
    z_pose[:2] = np.clip(z_pose[:2], lo, hi)
    z_parts = np.clip(z_parts, lo, hi)
    flat = np.empty(observation_size(p))
    flat[0:3] = z_pose
    flat[3] = 1.0 if closed else 0.0
    flat[4 : 4 + p] = 0.0
    if held is not None:
        flat[4 + held] = 1.0
    flat[4 + p :] = z_parts.reshape(-1)
    return {
        "observation": flat.astype(np.float32),
        "achieved_goal": z_parts.reshape(-1).astype(np.float32),
        "desired_goal": task.goals_array.reshape(-1).astype(np.float32),
    }


def _plan(subtask: Subtask | None) -> tuple[str, int] | None:
    """The subtask a controller's last action followed, as (phase, part); None after a
    grip-only step (the closed-loop map is then the identity)."""
    return None if subtask is None else (subtask.phase, subtask.part)


class _Truth:
    """The true state as an estimate, for the truth's controller (never the estimator's)."""

    def __init__(self, pose: FloatArray, parts: FloatArray) -> None:
        self.robot_mean = pose
        self.parts_mean = parts
        # a point-mass belief: the placement rule is exact on the truth
        self.parts_cov = np.zeros((len(parts), 2, 2))


def _position_bound(j: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``sqrt(J⁻¹[x,x] + J⁻¹[y,y])`` per step, tolerating the seed form's singular or
    overflowing information (pseudo-inverse there; such steps are flagged False)."""
    out = np.empty(len(j))
    ok = np.ones(len(j), dtype=bool)
    for k, jk in enumerate(j):
        if not np.all(np.isfinite(jk)):
            out[k], ok[k] = 0.0, False
            continue
        try:
            cov = np.linalg.inv(jk)
        except np.linalg.LinAlgError:
            cov, ok[k] = np.linalg.pinv(jk), False
        out[k] = float(np.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))
    return out, ok


def _fd(ctrl: NavigationController, x: FloatArray, h: float = 1e-6) -> FloatArray:
    """Central-difference Jacobian of the controller's closed-loop map at ``x`` (3, 3)."""
    return closed_loop_fd(ctrl.closed_loop_map, x, h)[1]


def simulate_eq9(
    task: Task,
    robot: FloatArray,
    parts: FloatArray,
    estimator: Any,
    *,
    meas_rng: np.random.Generator,
    act_rng: np.random.Generator,
    estimator_rng: np.random.Generator,
    max_steps: int | None = None,
    jacobian: str = "analytic",
    command: str = "withheld",
    controller: Callable[[], NavigationController] = NavigationController,
) -> dict[str, Any]:
    """Run one eq.-9 episode and return per-step errors, bounds and phases.

    Parameters
    ----------
    task : Task
        With goals set; Gaussian noise only (the bounds are Gaussian).
    robot : (3,) ndarray
        Initial true pose.
    parts : (p, 2) ndarray
        Initial true part centres.
    estimator : Estimator
        The filter. It is handed the noisy readings and ``action=None`` only; a
        ``closed-loop`` one is bound to the map of the belief's controller, which plans on
        the filter's own estimate (the module docstring).
    meas_rng, act_rng, estimator_rng : numpy.random.Generator
        Measurement, process-noise and estimator streams.
    max_steps : int, optional
        Step limit (default ``task.max_episode_steps``).
    jacobian : {"analytic", "fd"}
        ``F̃`` from the law's analytic Jacobian, or by central differences of the
        closed-loop map (``h = 1e-6``; a check of the former, docs/MODEL.md §6.4).
    command : {"withheld"}
        What ``estimator.step`` is handed as the action: always ``None``. ``"given"`` (the
        truth's command) is refused: it is the control law evaluated at the true state, so
        it would hand the estimator a function of the truth.
    controller : callable, optional
        ``controller() -> NavigationController``, called twice: the truth's controller and
        the belief's, built alike (:func:`evaluate_eq9` passes the method's policy with the
        suite's ``[policy_defaults]``, as the environment harness builds its policy).

    Returns
    -------
    dict
        JSON metrics: per-phase summaries, ``crlb_gap``, NEES, ``outcome`` and the per-step
        series of :data:`PER_STEP_KEYS` (each of length ``steps + 1``; ``jacobian`` has
        ``steps`` rows of 9 values).
    """
    if command != "withheld":
        raise ValueError(
            f"command must be 'withheld', got {command!r}: in the eq. 9 truth the command is "
            "the control law at the true state, so no estimator may be handed it"
        )
    if jacobian not in ("analytic", "fd"):
        raise ValueError(f"jacobian must be 'analytic' or 'fd', got {jacobian!r}")
    if task.noise_model != "gaussian":
        raise ValueError(
            f"the eq. 9 study has Gaussian bounds only; noise_model={task.noise_model!r}"
        )
    steps_max = int(max_steps or task.max_episode_steps)
    x = np.asarray(robot, dtype=float).copy()
    b = np.asarray(parts, dtype=float).copy()
    closed, held = False, None
    offset = np.zeros(2)
    # the truth's controller: moves the truth, gives the bound its Jacobians
    ctrl = controller()
    ctrl.reset(_obs(task, x, b, closed, held, None), task)
    obs = _obs(task, x, b, closed, held, meas_rng)
    est: Estimate = estimator.reset(obs, task, rng=estimator_rng)
    # the belief's controller, run as run_episode runs the policy: it sees only what the
    # estimator has (its estimate, the noisy reading) and its action is discarded
    belief_ctrl = controller()
    if getattr(estimator, "motion", None) == "closed-loop":
        estimator.bind_closed_loop(belief_ctrl.closed_loop_map)
    belief_ctrl.reset(obs, task)
    q_sd = np.sqrt(np.diag(task.proc_cov))
    sq_err = [float(np.sum((np.asarray(est.robot_mean)[:2] - x[:2]) ** 2))]
    nees_in: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = []

    def keep(est: Estimate) -> None:
        e = np.asarray(est.robot_mean, dtype=float) - x
        e[2] = float(wrap_angle(e[2]))
        pe = np.asarray(est.parts_mean, dtype=float) - b
        nees_in.append((e, np.asarray(est.robot_cov), pe, np.asarray(est.parts_cov)))

    keep(est)
    phase = ["engage"]
    plan_differs = 0
    jac: list[FloatArray] = []
    kurt: list[float] = []
    success = False
    for _ in range(steps_max):
        # the policy acts on the previous step's estimate before the world steps; the filter's
        # closed-loop map evaluates the subtask it chose, with the parts it acted on
        belief_ctrl.act(est, obs)
        obs_true = _obs(task, x, b, closed, held, None)
        action = ctrl.act(_Truth(x.copy(), b.copy()), obs_true)
        plan_differs += _plan(belief_ctrl.subtask) != _plan(ctrl.subtask)
        jac.append(
            ctrl.closed_loop_jacobian(x[None])[0] if jacobian == "analytic" else _fd(ctrl, x)
        )
        grip = bool(action[3] > 0)
        if grip and not closed:
            closed = True
            held = grasp_candidate(x, b, task)
            if held is not None:
                offset = _rot(-x[2]) @ (b[held] - x[:2])
        elif not grip and closed:
            closed, held = False, None
        x = x + command_displacement(action, task) + act_rng.standard_normal(3) * q_sd
        x[2] = float(wrap_angle(x[2]))
        if held is not None:
            b[held] = x[:2] + _rot(x[2]) @ offset
        obs = _obs(task, x, b, closed, held, meas_rng)
        est = estimator.step(None, obs)
        if est.particles is not None and est.weights is not None:
            kurt.append(excess_kurtosis(est.particles, est.weights))
        sq_err.append(float(np.sum((np.asarray(est.robot_mean)[:2] - x[:2]) ** 2)))
        keep(est)
        phase.append("move" if held is not None else "engage")
        if all_placed(b, task):
            success = True
            break
    f = np.array(jac)
    r = np.maximum(task.meas_cov, task.variance_floor * np.eye(3))
    full = crlb.posterior_crlb(f, task.proc_cov, r)
    seed = crlb.seed_crlb(f, r)
    bound_full = crlb.crlb_position(full)
    bound_seed, seed_ok = _position_bound(seed.J)
    seed_valid = np.asarray(seed.valid, dtype=bool) & seed_ok
    singular = ~np.asarray(seed.valid, dtype=bool)
    err = np.sqrt(np.asarray(sq_err))
    outcome = episode_outcome(terminated=success, truncated=not success, policy_done=False)
    robot_nees = nees_metrics(np.array([t[0] for t in nees_in]), np.array([t[1] for t in nees_in]))
    parts_nees = nees_metrics(np.array([t[2] for t in nees_in]), np.array([t[3] for t in nees_in]))
    ph = np.array(phase)

    def rms(values: FloatArray, mask: NDArray[np.bool_]) -> float | None:
        return float(np.sqrt(np.mean(values[mask]))) if mask.any() else None

    sq = np.asarray(sq_err)
    full_sq = np.asarray(bound_full, dtype=float) ** 2
    return {
        "rmse_engage": rms(sq, ph == "engage"),
        "rmse_move": rms(sq, ph == "move"),
        "bound_full_engage": rms(full_sq, ph == "engage"),
        "bound_full_move": rms(full_sq, ph == "move"),
        "bound_seed_valid": rms(np.asarray(bound_seed, dtype=float) ** 2, seed_valid),
        # eq. 10's invalid steps by cause: F̃ singular or ill-conditioned (a pseudo-inverse),
        # or the information overflowing / not invertible once the bound has decayed; and the
        # valid steps whose bound has decayed below DECAYED_BOUND
        "seed_singular_steps": int(singular.sum()),
        "seed_overflow_steps": int((~singular & ~seed_ok).sum()),
        "seed_decayed_steps": int((seed_valid & (np.asarray(bound_seed) < DECAYED_BOUND)).sum()),
        "seed_valid_steps": int(seed_valid.sum()),
        "nees_robot": robot_nees["nees"],
        "nees_robot_inside": robot_nees["inside"],
        "nees_parts": parts_nees["nees"],
        "nees_parts_inside": parts_nees["inside"],
        "steps": len(phase) - 1,
        # steps on which the belief's controller planned another subtask (target part or
        # phase, or the law against a grip-only step) than the truth's: the closed-loop
        # motion model is then not the truth's
        "plan_differs": plan_differs / max(len(phase) - 1, 1),
        "success": success,
        "outcome": outcome,
        "rmse_robot": float(np.sqrt(np.mean(sq_err))),
        "crlb_gap": crlb.crlb_gap(err, bound_full),
        "kurtosis_excess": float(np.nanmean(kurt)) if kurt else None,
        "sq_err": [round(v, 9) for v in sq_err],
        "bound_full_sq": [round(float(v) ** 2, 9) for v in bound_full],
        "bound_seed_sq": [round(float(v) ** 2, 12) for v in bound_seed],
        "seed_valid": [bool(v) for v in seed_valid],
        "phase": phase,
        # F̃ per step (row-major, 6 significant digits) and the noise covariances: the
        # ensemble (expectation-form) bound over the runs of a suite (crlb.ensemble_crlb)
        "jacobian": [[float(f"{v:.6g}") for v in fk.ravel()] for fk in f],
        "proc_cov": np.asarray(task.proc_cov, dtype=float).tolist(),
        "meas_cov": r.tolist(),
    }


def evaluate_eq9(method: MethodSpec, episode: EpisodeSpec) -> dict[str, Any]:
    """The runner's episode function for suites with ``truth = "eq9"``.

    Builds the episode's task and true start from its cell and ``arrangement_seed``, the
    method's estimator (with the suite's ``[estimator_defaults]``) and, for both controllers
    of :func:`simulate_eq9`, the method's ``nav`` policy with the suite's
    ``[policy_defaults]``; the noise streams are children of ``SeedSequence(env_seed)`` and
    the estimator's stream is ``episode.rng("estimator")``, as in the environment harness.
    With ``episode.per_step`` false the series of :data:`PER_STEP_KEYS` are dropped.
    """
    if method.policy != "nav":
        raise ValueError(
            f"the eq. 9 truth is the analytic controller's own law; policy must be 'nav', got "
            f"{method.policy!r}"
        )
    if method.estimator == "oracle":
        raise ValueError("the oracle reference runs on the environment's truth, not eq. 9")
    cell = dict(episode.cell)
    env = PartsRearrangeEnv(
        n_parts=int(cell.get("n_parts", 3)),
        difficulty=cell.get("difficulty", "hard"),
        noise=cell.get("noise", "medium"),
        noise_model=cell.get("noise_model", "gaussian"),
    )
    try:
        env.reset(seed=episode.arrangement_seed)
        st = env.true_state()
        task = env.task
    finally:
        env.close()
    estimator = build_estimator(
        method.estimator,
        dict(method.estimator_kwargs),
        env,
        defaults=episode.estimator_defaults,
    )
    _, meas, act = env_streams(episode.env_seed)
    out = simulate_eq9(
        task,
        st.robot,
        st.parts,
        estimator,
        meas_rng=np.random.default_rng(meas),
        act_rng=np.random.default_rng(act),
        estimator_rng=episode.rng("estimator"),
        command=episode.command,
        controller=lambda: build_policy(
            "nav", dict(method.policy_kwargs), defaults=episode.policy_defaults
        ),
    )
    if not episode.per_step:
        # the per-phase summaries are enough there (withheld-v2); the per-step series
        # (Figs 4-6) stay crlb-v3's, which keeps these records ~1 KB
        for key in PER_STEP_KEYS:
            out.pop(key, None)
    return out
