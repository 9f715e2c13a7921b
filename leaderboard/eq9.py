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
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from baselines.nav import NavigationController
from estimators.base import Estimate
from estimators.model import VARIANCE_FLOOR, closed_loop_fd, command_displacement, floored_cov
from leaderboard import crlb
from leaderboard.consistency import excess_kurtosis, nees_metrics
from leaderboard.episode import check_estimate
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


def _check_eq9_args(task: Task, *, jacobian: str, command: str) -> None:
    """Refuse a ``command`` other than ``withheld``, an unknown ``jacobian`` and non-Gaussian
    noise (:func:`simulate_eq9`'s arguments)."""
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


@dataclass
class _World:
    """The eq. 9 truth: robot pose ``x`` (3,), part centres ``b`` (p, 2) and the gripper."""

    x: FloatArray
    b: FloatArray
    closed: bool = False
    held: int | None = None
    offset: FloatArray = field(default_factory=lambda: np.zeros(2))  # held part in the robot frame

    def obs(self, task: Task, rng: np.random.Generator | None) -> dict[str, NDArray[np.float32]]:
        """The observation of the current state (noisy given ``rng``; :func:`_obs`)."""
        return _obs(task, self.x, self.b, self.closed, self.held, rng)

    def move(
        self,
        action: NDArray[np.floating[Any]],
        task: Task,
        act_rng: np.random.Generator,
        q_sd: FloatArray,
    ) -> None:
        """Apply the gripper command, move the robot by the command plus process noise (sd
        ``q_sd``, (3,)) and carry the held part along."""
        grip = bool(action[3] > 0)
        if grip and not self.closed:
            self.closed = True
            self.held = grasp_candidate(self.x, self.b, task)
            if self.held is not None:
                self.offset = _rot(-self.x[2]) @ (self.b[self.held] - self.x[:2])
        elif not grip and self.closed:
            self.closed, self.held = False, None
        x = self.x + command_displacement(action, task) + act_rng.standard_normal(3) * q_sd
        x[2] = float(wrap_angle(x[2]))
        self.x = x
        if self.held is not None:
            self.b[self.held] = x[:2] + _rot(x[2]) @ self.offset

    def done(self, task: Task) -> bool:
        """Whether every part is within ``goal_tol`` of its goal."""
        return all_placed(self.b, task)


@dataclass
class _Eq9Trace:
    """What :func:`simulate_eq9` records per step (K steps: K + 1 estimates)."""

    sq_err: list[float] = field(default_factory=list)  # squared robot position error, (K+1)
    #: (robot error (3,), robot cov (3, 3), parts error (p, 2), parts cov (p, 2, 2)), (K+1)
    nees_in: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = field(
        default_factory=list
    )
    phase: list[str] = field(default_factory=lambda: ["engage"])  # (K+1)
    jac: list[FloatArray] = field(default_factory=list)  # F̃ per step, (K) of (3, 3)
    kurt: list[float] = field(default_factory=list)  # the particle cloud's excess kurtosis
    #: steps on which the belief's controller planned another subtask than the truth's
    plan_differs: int = 0

    def keep(self, est: Estimate, world: _World) -> None:
        """Append the estimate's squared position error and its NEES inputs."""
        self.sq_err.append(float(np.sum((np.asarray(est.robot_mean)[:2] - world.x[:2]) ** 2)))
        e = np.asarray(est.robot_mean, dtype=float) - world.x
        e[2] = float(wrap_angle(e[2]))
        pe = np.asarray(est.parts_mean, dtype=float) - world.b
        self.nees_in.append((e, np.asarray(est.robot_cov), pe, np.asarray(est.parts_cov)))


@dataclass
class _Eq9Run:
    """One eq. 9 run in progress: the truth, both controllers, the filter and its trace."""

    task: Task
    world: _World
    #: the truth's controller: moves the truth, gives the bound its Jacobians
    ctrl: NavigationController
    #: the belief's controller, run as run_episode runs the policy: it sees only what the
    #: estimator has (its estimate, the noisy reading) and its action is discarded
    belief_ctrl: NavigationController
    estimator: Any
    est: Estimate
    obs: dict[str, NDArray[np.float32]]
    meas_rng: np.random.Generator
    act_rng: np.random.Generator
    jacobian: str
    q_sd: FloatArray  # (3,) process-noise standard deviations
    trace: _Eq9Trace

    def step(self) -> None:
        """One step: both controllers plan, the truth moves, the filter updates on the new
        noisy reading; the estimate, its errors, F̃ and the phase are recorded."""
        task, world, trace = self.task, self.world, self.trace
        # the policy acts on the previous step's estimate before the world steps; the filter's
        # closed-loop map evaluates the subtask it chose, with the parts it acted on
        self.belief_ctrl.act(self.est, self.obs)
        obs_true = world.obs(task, None)
        action = self.ctrl.act(_Truth(world.x.copy(), world.b.copy()), obs_true)
        trace.plan_differs += _plan(self.belief_ctrl.subtask) != _plan(self.ctrl.subtask)
        trace.jac.append(
            self.ctrl.closed_loop_jacobian(world.x[None])[0]
            if self.jacobian == "analytic"
            else _fd(self.ctrl, world.x)
        )
        world.move(action, task, self.act_rng, self.q_sd)
        self.obs = world.obs(task, self.meas_rng)
        est = self.est = self.estimator.step(None, self.obs)
        check_estimate(est, task.n_parts, len(trace.phase))  # phase holds steps 0..k-1
        if est.particles is not None and est.weights is not None:
            trace.kurt.append(excess_kurtosis(est.particles, est.weights))
        trace.keep(est, world)
        trace.phase.append("move" if world.held is not None else "engage")

    def run(self, steps_max: int) -> bool:
        """Step until every part is at its goal (True) or ``steps_max`` steps (False)."""
        for _ in range(steps_max):
            self.step()
            if self.world.done(self.task):
                return True
        return False


def _start_eq9(
    task: Task,
    robot: FloatArray,
    parts: FloatArray,
    estimator: Any,
    controller: Callable[[], NavigationController],
    *,
    meas_rng: np.random.Generator,
    act_rng: np.random.Generator,
    estimator_rng: np.random.Generator,
    jacobian: str,
) -> _Eq9Run:
    """Reset the truth's controller, the filter (on the first noisy reading) and the
    belief's controller, binding a closed-loop filter to the latter's map.

    Returns
    -------
    _Eq9Run
        At step 0, the first estimate recorded.
    """
    world = _World(np.asarray(robot, dtype=float).copy(), np.asarray(parts, dtype=float).copy())
    ctrl = controller()
    ctrl.reset(world.obs(task, None), task)
    obs = world.obs(task, meas_rng)
    est: Estimate = estimator.reset(obs, task, rng=estimator_rng)
    check_estimate(est, task.n_parts, 0)
    belief_ctrl = controller()
    if getattr(estimator, "motion", None) == "closed-loop":
        estimator.bind_closed_loop(belief_ctrl.closed_loop_map)
    belief_ctrl.reset(obs, task)
    run = _Eq9Run(
        task=task,
        world=world,
        ctrl=ctrl,
        belief_ctrl=belief_ctrl,
        estimator=estimator,
        est=est,
        obs=obs,
        meas_rng=meas_rng,
        act_rng=act_rng,
        jacobian=jacobian,
        q_sd=np.sqrt(np.diag(task.proc_cov)),
        trace=_Eq9Trace(),
    )
    run.trace.keep(est, world)
    return run


class _Bounds(NamedTuple):
    """The position bounds along a run's true trajectory (K + 1 steps)."""

    meas_cov: FloatArray  # (3, 3) the measurement covariance with the variance floor
    full: FloatArray  # (K+1,) the full posterior bound
    seed: FloatArray  # (K+1,) the seed's eq. 10
    seed_ok: NDArray[np.bool_]  # (K+1,) eq. 10's information finite and invertible
    seed_valid: NDArray[np.bool_]  # (K+1,) eq. 10 valid (F̃ regular) and seed_ok
    singular: NDArray[np.bool_]  # (K+1,) F̃ singular or ill-conditioned


def _eq9_bounds(task: Task, f: FloatArray) -> _Bounds:
    """Both bounds from the Jacobians ``f`` (K, 3, 3) and the task's noise covariances."""
    r = floored_cov(task.meas_cov, VARIANCE_FLOOR)
    full = crlb.posterior_crlb(f, task.proc_cov, r)
    seed = crlb.seed_crlb(f, r)
    bound_seed, seed_ok = _position_bound(seed.J)
    return _Bounds(
        meas_cov=r,
        full=crlb.crlb_position(full),
        seed=bound_seed,
        seed_ok=seed_ok,
        seed_valid=np.asarray(seed.valid, dtype=bool) & seed_ok,
        singular=~np.asarray(seed.valid, dtype=bool),
    )


def _eq9_summary(trace: _Eq9Trace, bd: _Bounds, success: bool) -> dict[str, Any]:
    """The run's per-phase and whole-run metrics (JSON scalars)."""
    err = np.sqrt(np.asarray(trace.sq_err))
    outcome = episode_outcome(terminated=success, truncated=not success, policy_done=False)
    nees = trace.nees_in
    robot_nees = nees_metrics(np.array([t[0] for t in nees]), np.array([t[1] for t in nees]))
    parts_nees = nees_metrics(np.array([t[2] for t in nees]), np.array([t[3] for t in nees]))
    ph = np.array(trace.phase)

    def rms(values: FloatArray, mask: NDArray[np.bool_]) -> float | None:
        return float(np.sqrt(np.mean(values[mask]))) if mask.any() else None

    sq = np.asarray(trace.sq_err)
    full_sq = np.asarray(bd.full, dtype=float) ** 2
    return {
        "rmse_engage": rms(sq, ph == "engage"),
        "rmse_move": rms(sq, ph == "move"),
        "bound_full_engage": rms(full_sq, ph == "engage"),
        "bound_full_move": rms(full_sq, ph == "move"),
        "bound_seed_valid": rms(np.asarray(bd.seed, dtype=float) ** 2, bd.seed_valid),
        # eq. 10's invalid steps by cause: F̃ singular or ill-conditioned (a pseudo-inverse),
        # or the information overflowing / not invertible once the bound has decayed; and the
        # valid steps whose bound has decayed below DECAYED_BOUND
        "seed_singular_steps": int(bd.singular.sum()),
        "seed_overflow_steps": int((~bd.singular & ~bd.seed_ok).sum()),
        "seed_decayed_steps": int((bd.seed_valid & (np.asarray(bd.seed) < DECAYED_BOUND)).sum()),
        "seed_valid_steps": int(bd.seed_valid.sum()),
        "nees_robot": robot_nees["nees"],
        "nees_robot_inside": robot_nees["inside"],
        "nees_parts": parts_nees["nees"],
        "nees_parts_inside": parts_nees["inside"],
        "steps": len(trace.phase) - 1,
        # steps on which the belief's controller planned another subtask (target part or
        # phase, or the law against a grip-only step) than the truth's: the closed-loop
        # motion model is then not the truth's
        "plan_differs": trace.plan_differs / max(len(trace.phase) - 1, 1),
        "success": success,
        "outcome": outcome,
        "rmse_robot": float(np.sqrt(np.mean(trace.sq_err))),
        "crlb_gap": crlb.crlb_gap(err, bd.full),
        "kurtosis_excess": float(np.nanmean(trace.kurt)) if trace.kurt else None,
    }


def _eq9_series(task: Task, trace: _Eq9Trace, bd: _Bounds, f: FloatArray) -> dict[str, Any]:
    """The run's per-step series (:data:`PER_STEP_KEYS`), rounded for the records."""
    return {
        "sq_err": [round(v, 9) for v in trace.sq_err],
        "bound_full_sq": [round(float(v) ** 2, 9) for v in bd.full],
        "bound_seed_sq": [round(float(v) ** 2, 12) for v in bd.seed],
        "seed_valid": [bool(v) for v in bd.seed_valid],
        "phase": trace.phase,
        # F̃ per step (row-major, 6 significant digits) and the noise covariances: the
        # ensemble (expectation-form) bound over the runs of a suite (crlb.ensemble_crlb)
        "jacobian": [[float(f"{v:.6g}") for v in fk.ravel()] for fk in f],
        "proc_cov": np.asarray(task.proc_cov, dtype=float).tolist(),
        "meas_cov": bd.meas_cov.tolist(),
    }


def _eq9_metrics(task: Task, trace: _Eq9Trace, success: bool) -> dict[str, Any]:
    """The run's JSON metrics: :func:`_eq9_summary`, then :func:`_eq9_series`."""
    f = np.array(trace.jac)
    bd = _eq9_bounds(task, f)
    return {**_eq9_summary(trace, bd, success), **_eq9_series(task, trace, bd, f)}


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
    _check_eq9_args(task, jacobian=jacobian, command=command)
    run = _start_eq9(
        task,
        robot,
        parts,
        estimator,
        controller,
        meas_rng=meas_rng,
        act_rng=act_rng,
        estimator_rng=estimator_rng,
        jacobian=jacobian,
    )
    success = run.run(int(max_steps or task.max_episode_steps))
    return _eq9_metrics(task, run.trace, success)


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
