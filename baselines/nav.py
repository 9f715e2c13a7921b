"""The paper's analytic controller: event-driven navigation-function parts moving.

Karagöz, Bozma & Koditschek (2004), as used by the seed (§2): select a part by the next-part
rule ``h(b)`` (over unfinished parts), *engage* it by the saturated descent of ``log φ_i``
while turning the gripper towards it, close the gripper, *move* it in SE(2) by the descent of
``log ψ_i``, release it at its goal, repeat. Every decision is taken on the *estimate* of the
state (the raw observation, or a filter's output): the controller never sees the truth.

Events (the seed leaves them unspecified: these are the project's). The task's tolerances
(``goal_tol``, the grasp rule) live in the :class:`~parts_env.task.Task`; the controller's own
(``grasp_gap``, ``release_fraction``, ``unplace_tol``, ``stall_window``, ``stall_progress``,
the placement probabilities, and the navigation law's exponents and gains, ``law``, a
:class:`~parts_env.law.LawParams`) are its keyword arguments:

* **grasp**: in engage, when the estimated gap ``||r̂ − b̂_i|| − c_ri <= grasp_gap`` and the
  bearing error is within half of ``grasp_half_angle``, close the gripper. If the next
  observation shows nothing held (a failed grasp), reopen and keep approaching; the grasp is
  retried after ``GRASP_COOLDOWN`` steps.
* **grasp offset**: the gripper holds the part rigidly at its relative pose at the grasp
  (the env's grasp rule, :mod:`parts_env.physics`), which need not lie exactly on the
  heading. At the grasp the controller estimates the offset, distance
  ``d̂ = ||b̂_i − r̂||`` clipped to the reachable ``[c_ri, c_ri + grasp_reach]`` and bearing
  ``δ̂ = atan2(b̂_i − r̂) − θ̂``; in move it runs the move law on the gripper-frame pose
  ``(x, y, θ + δ̂)``, so the carried part is predicted at ``q̂ = r̂ + d̂ u(θ̂ + δ̂)``.
* **close in** (ours, as are the straight carry and ``idle="correct"`` below;
  ``close_in=True``, ``close_in_gap = 0.3``; the three are the defaults since package 0.2.0,
  and :data:`CLOSING_OFF` turns them off):
  in engage, once the estimated gap is above ``grasp_gap`` but within one full step of
  ``close_in_gap``, one straight step to that gap (turning as the law does), if it keeps
  :data:`STRAIGHT_CLEARANCE` from the other parts and the walls. The law's clearance cap
  shortens every step near the part, and each of those steps carries the full actuation
  noise: the robot dithers within reach of a push.
* **straight carry** (``straight_reach = 1.8``; 0 turns it off): in move (and on the grasp
  step), a carried part whose goal is within ``straight_reach`` of its estimate is carried
  in straight full-length translation steps, no turn. A translation moves the held part by the
  command plus the actuation noise whatever the heading error; a turn moves it by an amount
  that depends on the grasp offset, which the estimate knows only roughly.
* **release**: in move, when the carried part's estimate ``b̂_i`` (the estimator's, which
  tracks it rigidly with the gripper) is within ``release_fraction · goal_tol`` of the goal.
  Within one full step of the goal the move law hands over to a straight final step onto the
  goal (each control step adds actuation noise, so fewer steps place more precisely).
* **placement** (``placement="belief"``, the default): a part is *placed* when its belief
  puts it within ``goal_tol`` of its goal with probability at least ``place_prob``
  (:func:`estimators.belief.prob_within_disk`; exact for a point-mass belief, i.e. when fed
  the truth). It is *doubted*, and taken (again), when that probability is at most
  ``doubt_prob``, or when the belief is sharp enough to confirm a placement
  (sd ≤ ``resolve_fraction ·`` :func:`~estimators.belief.resolution_sd`) and still does not.
  Otherwise it is *pending*: its readings are still coming in (a static part's belief
  sharpens every step, so pending always resolves). Placements are verified while other parts
  are moved; when only pending parts are left the robot holds still at a distance from the
  parts. A part released ``max_attempts`` times that is doubted again is given up. The
  controller is *done* when every part is placed or given up (``gave_up`` says which).
  ``placement="literal"`` is the seed's rule: placed when the estimate's mean is within
  ``goal_tol``, with the hysteresis ``unplace_tol`` for released parts.
* **idle** (``idle="correct"``, the default): when only pending parts are left the robot
  takes the one the belief finds least likely placed (chosen afresh every step) and corrects
  it; ``idle="wait"`` holds still (above) until their readings decide. The environment ends
  the episode the moment every part truly lies within ``goal_tol``, so waiting only pays when
  something is out, and a marginal placement takes hundreds of readings to confirm
  (docs/DESIGN.md, "Closing the loop under noise").
* **stall**: progress (the gap in engage, ``||q̂ − g_i||`` in move) is averaged over windows
  of ``stall_window`` steps; if a window's mean is not below the previous window's mean by
  ``stall_progress``, the subtask is abandoned (in move the part is released where it is) and
  the part is skipped by the next selection for one window. Averaging over a window that is
  long compared with the estimate noise keeps the rule working under noise.
* **escape** (ours; the seed's potentials have spurious minima behind clusters of placed parts
  and next to walls): every stall on part ``i`` doubles the exponents ``k2, k3`` of part
  ``i``'s subtasks (a boosted copy of the controller's ``LawParams``; the task is never
  copied), up to ``2**MAX_BOOST`` times. By Rimon & Koditschek (1992) a large enough
  exponent removes the spurious minima of ``γ^k/β``; the boost is reset when ``i`` is placed.

* **detour** (ours; on by default, ``detour=False`` turns it off; docs/MODEL.md §3.5): a
  stall of part ``i`` that has stalled before since it was last placed (the escape has not
  got it out: a pocket of placed parts round its goal, or round the robot) plans a path on a
  grid of the free space (:mod:`baselines.detour`: the robot's centre to the part in engage,
  the gripper pose with the carried part to its goal in move) and follows it in straight
  steps, each kept ``DETOUR_FLOOR`` clear; at its end (or when blocked, overdue, or no path
  exists) the law and the escape rule take over again. A first stall, and every step without
  a stall, are the seed's rule unchanged.

The controller holding a part it did not target (a grasp that took a neighbour) simply moves
the part it holds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from baselines.detour import plan_engage, plan_move
from estimators.belief import prob_within_disk_and_sharp, resolution_sd
from parts_env import control
from parts_env.control import Subtask
from parts_env.geometry import goal_distances, heading_vector, wrap_angle, wrap_angle_scalar
from parts_env.law import LAW_FIELDS, LawParams
from parts_env.potentials import next_part
from parts_env.spaces import gripper_state, split_observation
from parts_env.task import Task

__all__ = [
    "CLOSING_OFF",
    "GRASP_COOLDOWN",
    "IDLE_RULES",
    "MAX_BOOST",
    "PLACEMENT_RULES",
    "NavigationController",
]

#: Steps to wait after a failed grasp before closing the gripper again.
GRASP_COOLDOWN = 3
#: Most doublings of the exponents of a part's subtasks by the escape rule.
MAX_BOOST = 4
#: Gap to keep from other parts and walls in the straight steps (final step onto a goal,
#: backing off after a release) that do not follow the potentials' law.
STRAIGHT_CLEARANCE = 0.3
#: Steps of the straight escape after a stall, and the gap within which an obstacle repels.
UNWEDGE_STEPS = 6
UNWEDGE_REACH = 1.0

#: Steps of a detour whose step is refused (too close to an obstacle) before it is dropped.
DETOUR_BLOCKED = 5
#: A detour step may not bring anything closer than this, unless it opens the tightest gap.
DETOUR_FLOOR = 0.05
#: Waypoints ahead of the nearest one that a detour step may aim at.
DETOUR_LOOKAHEAD = 4

Phase = Literal["select", "engage", "move", "wait", "done"]
Placement = Literal["belief", "literal"]
#: Placement rules of :class:`NavigationController`.
PLACEMENT_RULES: tuple[str, ...] = ("belief", "literal")
Idle = Literal["wait", "correct"]
#: What :class:`NavigationController` does when only pending placements are left.
IDLE_RULES: tuple[str, ...] = ("wait", "correct")
#: The keyword arguments that turn the closing options off: the controller as it was before
#: them (the suites up to ``loop-v1``; the law's approach, the law's carry, idle waiting, 30
#: releases per part). ``NavigationController(**CLOSING_OFF)``.
CLOSING_OFF: dict[str, Any] = {
    "close_in": False,
    "straight_reach": 0.0,
    "idle": "wait",
    "max_attempts": 30,
}


@dataclass
class _Detour:
    """A planned path being followed: ``kind`` ``"engage"`` (robot centres, ``(n, 2)``) or
    ``"move"`` (gripper poses, ``(n, 3)``) for part ``part``."""

    kind: Literal["engage", "move"]
    part: int
    path: NDArray[np.float64]
    at: int = 0
    steps: int = 0
    blocked: int = 0


def _check_arguments(
    *,
    placement: str,
    place_prob: float,
    doubt_prob: float,
    keep_prob: float,
    resolve_fraction: float,
    max_attempts: int,
    release_fraction: float,
    stall_window: int,
    nonnegative: dict[str, float],
) -> None:
    """Raise ``ValueError`` naming the argument of :class:`NavigationController` that is out
    of range, its value and the range."""
    if placement not in PLACEMENT_RULES:
        raise ValueError(f"placement must be one of {PLACEMENT_RULES}, got {placement!r}")
    if not (0.0 < doubt_prob <= keep_prob <= place_prob < 1.0):
        raise ValueError(
            "need 0 < doubt_prob <= keep_prob <= place_prob < 1, got "
            f"doubt_prob={doubt_prob!r}, keep_prob={keep_prob!r}, place_prob={place_prob!r}"
        )
    for name, frac in (
        ("resolve_fraction", resolve_fraction),
        ("release_fraction", release_fraction),
    ):
        if not (0.0 < frac <= 1.0):
            raise ValueError(f"{name} must be in (0, 1], got {frac!r}")
    if int(max_attempts) != max_attempts or max_attempts < 1:
        raise ValueError(f"max_attempts must be an int >= 1, got {max_attempts!r}")
    if int(stall_window) != stall_window or stall_window < 2:
        raise ValueError(f"stall_window must be an int >= 2, got {stall_window!r}")
    for name, value in nonnegative.items():
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite float >= 0, got {value!r}")


def _check_closing(
    *, close_in: bool, close_in_gap: float, grasp_gap: float, idle: str, stop: bool = True
) -> None:
    """Raise ``ValueError`` naming the closing or stop option of
    :class:`NavigationController` that is out of range, its value and the range."""
    for name, flag in (("close_in", close_in), ("stop", stop)):
        if not isinstance(flag, bool):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    if close_in_gap is None:
        raise ValueError(
            "close_in_gap must be a float in [0, grasp_gap), got None; to turn the close-in "
            "step off pass close_in=False"
        )
    if not (
        isinstance(close_in_gap, int | float)
        and math.isfinite(close_in_gap)
        and 0.0 <= close_in_gap < grasp_gap
    ):
        raise ValueError(
            f"close_in_gap must be a float in [0, grasp_gap={grasp_gap!r}), got {close_in_gap!r}"
        )
    if idle not in IDLE_RULES:
        raise ValueError(f"idle must be one of {IDLE_RULES}, got {idle!r}")


def _law_argument(law: LawParams | Mapping[str, Any] | None) -> LawParams | None:
    """The ``law`` argument of :class:`NavigationController` as a :class:`LawParams` (a
    mapping, e.g. from a method's JSON ``policy_kwargs``, gives its fields)."""
    if law is None or isinstance(law, LawParams):
        return law
    if not isinstance(law, Mapping):
        raise TypeError(
            f"law must be a parts_env.law.LawParams, a mapping of its fields or None, got "
            f"{type(law).__name__}"
        )
    unknown = sorted(set(law) - set(LAW_FIELDS))
    if unknown:
        raise TypeError(f"unknown LawParams field(s) {unknown} in law; valid: {list(LAW_FIELDS)}")
    return LawParams(**law)


class NavigationController:
    """Event-driven navigation-function controller (implements :class:`baselines.Policy`).

    Parameters
    ----------
    placement : {"belief", "literal"}
        The placement rule (module docstring).
    place_prob, doubt_prob, keep_prob : float
        The belief rule's thresholds on ``P(part within goal_tol)``: placed at or above
        ``place_prob``; taken again at or below ``doubt_prob``, or below ``keep_prob`` once
        the belief is sharp enough to decide (``0 < doubt <= keep <= place < 1``).
    resolve_fraction : float
        "Sharp" is a belief sd at most this fraction of the sd that can confirm a placement.
    max_attempts : int
        Releases of one part before a further doubt gives it up.
    hold_gap : float
        Gap kept from the nearest part while only pending placements are left.
    grasp_gap : float
        ``δ_e``: the estimated gap at which the gripper closes.
    release_fraction : float
        A carried part is released within ``release_fraction · goal_tol`` of its goal.
    unplace_tol : float
        The literal rule's hysteresis (``>= goal_tol``).
    stall_window, stall_progress : int, float
        Progress is averaged over windows of ``stall_window`` steps; a window whose mean is
        not ``stall_progress`` below the previous one's is a stall.
    law : LawParams, mapping or None
        The navigation law's exponents, gains and options (a mapping gives
        :class:`~parts_env.law.LawParams` fields); ``k2``/``k3`` left ``None`` take the
        defaults for the task's number of parts at :meth:`reset`. None: the defaults.
    detour : bool
        After a repeated stall on a part, follow a grid path round the obstacles (module
        docstring, **detour**; the default). False: the escape rule alone, as the seed has it.
    close_in : bool
        In engage, close in on the part with one straight step to ``close_in_gap`` (module
        docstring, **close in**; the default). False: the law's approach all the way.
    close_in_gap : float
        The estimated gap the close-in step ends at (``0 <= close_in_gap < grasp_gap``).
    straight_reach : float
        Carry a part whose goal is within this distance of its estimate in straight
        translation steps (module docstring, **straight carry**; ``>= 0``). 0: the law
        carries it, with one straight final step.
    idle : {"wait", "correct"}
        What the robot does when only pending placements are left (module docstring,
        **idle**; ``"correct"``, the default, corrects one; ``"wait"`` holds still).
    stop : bool
        Report :attr:`done` once every part is placed or given up (the seed's ``t_f``; the
        default). False: never report it, so the episode runs until the environment ends
        it (true success or truncation), as for a trained policy; the controller keeps
        verifying its placements and re-takes a part its belief comes to doubt.

    Attributes
    ----------
    law : LawParams or None
        The law of the episode (resolved for its task at :meth:`reset`; before the first
        reset, the ``law`` argument); the escape rule boosts copies of it, never it.
    phase : {"select", "engage", "move", "wait", "done"}
        Current phase ("wait": only parts whose placement is still being verified are left;
        "done": every part is placed, or given up, by the placement rule).
    place_probs : (p,) ndarray or None
        ``P(part within goal_tol of its goal)`` under the belief at the last decision
        (belief rule only).
    target : int or None
        The part of the current subtask.
    subtask : Subtask or None
        The subtask whose law produced the last action (None when the last action was a
        grip-only step: the closed-loop map is then the identity).
    events : list of (step, name, part)
        Log of the events, for diagnostics.

    Examples
    --------
    >>> import parts_env, gymnasium as gym
    >>> env = gym.make("PartsRearrange-v2", n_parts=2, noise="none")
    >>> obs, info = env.reset(seed=1)
    >>> ctrl = NavigationController()
    >>> ctrl.reset(obs, env.unwrapped.task)
    >>> a = ctrl.act(None, obs)
    >>> a.shape, a.dtype.name, ctrl.phase
    ((4,), 'float32', 'engage')
    """

    def __init__(
        self,
        *,
        placement: Placement = "belief",
        place_prob: float = 0.95,
        doubt_prob: float = 0.05,
        keep_prob: float = 0.5,
        resolve_fraction: float = 1.0,
        max_attempts: int = 100,
        hold_gap: float = 1.5,
        grasp_gap: float = 0.5,
        release_fraction: float = 0.6,
        unplace_tol: float = 1.0,
        stall_window: int = 60,
        stall_progress: float = 0.05,
        law: LawParams | Mapping[str, Any] | None = None,
        detour: bool = True,
        close_in: bool = True,
        close_in_gap: float = 0.3,
        straight_reach: float = 1.8,
        idle: Idle = "correct",
        stop: bool = True,
    ) -> None:
        _check_arguments(
            placement=placement, place_prob=place_prob, doubt_prob=doubt_prob,
            keep_prob=keep_prob, resolve_fraction=resolve_fraction, max_attempts=max_attempts,
            release_fraction=release_fraction, stall_window=stall_window,
            nonnegative={"hold_gap": hold_gap, "grasp_gap": grasp_gap,
                         "unplace_tol": unplace_tol, "stall_progress": stall_progress,
                         "straight_reach": straight_reach},
        )  # fmt: skip
        _check_closing(close_in=close_in, close_in_gap=close_in_gap, grasp_gap=grasp_gap, idle=idle,
                       stop=stop)  # fmt: skip
        self.placement: Placement = placement
        self.place_prob = float(place_prob)
        self.doubt_prob = float(doubt_prob)
        self.keep_prob = float(keep_prob)
        self.resolve_fraction = float(resolve_fraction)
        self.max_attempts = int(max_attempts)
        self.hold_gap = float(hold_gap)
        self.grasp_gap = float(grasp_gap)
        self.release_fraction = float(release_fraction)
        self.unplace_tol = float(unplace_tol)
        self.stall_window, self.stall_progress = int(stall_window), float(stall_progress)
        self._law_arg = _law_argument(law)
        self.law: LawParams | None = self._law_arg
        self.detour = bool(detour)
        self.close_in, self.close_in_gap = close_in, float(close_in_gap)
        self.straight_reach, self.stop = float(straight_reach), stop
        self.idle: Idle = idle
        self._detour: _Detour | None = None
        self._attempts: dict[int, int] = {}
        self._given_up: set[int] = set()
        self._todo: set[int] = set()
        self._pending: set[int] = set()
        self._hold: NDArray[np.float64] | None = None
        self._on_goal = False
        self._unwedge = 0
        self._escapes = 0
        self.place_probs: NDArray[np.float64] | None = None
        self._task: Task | None = None
        self.phase: Phase = "select"
        self.target: int | None = None
        self.subtask: Subtask | None = None
        self.events: list[tuple[int, str, int]] = []
        self._parts: NDArray[np.float64] | None = None
        self._grasp_distance: float | None = None
        self._grasp_offset = 0.0
        self._placed: set[int] = set()
        self._boost: dict[int, int] = {}
        self._laws: dict[int, LawParams] = {}  # the law per boost level (0: self.law)
        self._law_now: LawParams | None = None
        self._cooldown = 0
        self._step = 0
        self._progress: list[float] = []
        self._prev_window_mean: float | None = None
        self._skip: deque[tuple[int, int]] = deque()
        self._limit_key: tuple[float, float, float] | None = None
        self._last_subtask: Subtask | None = None
        self._limit = math.nan

    # ------------------------------------------------------------------ protocol
    def reset(self, obs: dict[str, NDArray[np.float32]], task: Task) -> None:
        """Start an episode on ``task`` (its goals must be set: ``env.unwrapped.task``)."""
        task.goals_array  # noqa: B018  (raises a clear error when the goals are missing)
        if self.unplace_tol < task.goal_tol:
            raise ValueError(
                f"unplace_tol must be >= the task's goal_tol={task.goal_tol}, got "
                f"{self.unplace_tol!r} (NavigationController(unplace_tol=...))"
            )
        arg = self._law_arg
        base = arg.resolved(task.n_parts) if arg is not None else LawParams.for_task(task)
        self._task = task
        self.law = base
        self.phase = "select"
        self.target = None
        self.subtask = None
        self.events = []
        self._parts = None
        self._grasp_distance = None
        self._grasp_offset = 0.0
        self._placed = set()
        self._boost = {}
        self._laws = {0: base}
        self._law_now = base
        self._cooldown = 0
        self._step = 0
        self._skip.clear()
        self._attempts = {}
        self._given_up = set()
        self._todo = set(range(task.n_parts))
        self._pending = set()
        self._hold = None
        self._on_goal = False
        self._unwedge = 0
        self._escapes = 0
        self._detour = None
        self.place_probs = None
        self._start_subtask()

    @property
    def gave_up(self) -> bool:
        """True once the controller has given up on a part (it then stops when the rest are
        placed; the harness records the outcome ``give_up``)."""
        return bool(self._given_up)

    @property
    def given_up(self) -> frozenset[int]:
        """The parts given up on."""
        return frozenset(self._given_up)

    @property
    def done(self) -> bool:
        """True once every part looks placed on the estimate (the seed's ``t_f``).

        The harness ends the episode there: the robot stops when it believes the task is
        finished, and ``kh`` is measured on the true state at that moment. Always False
        with ``stop=False``.
        """
        return self.stop and self.phase == "done"

    @property
    def task(self) -> Task:
        """The episode's task (after :meth:`reset`)."""
        if self._task is None:
            raise RuntimeError("call reset(obs, task) before act()")
        return self._task

    def act(self, estimate: Any, obs: dict[str, NDArray[np.float32]]) -> NDArray[np.float32]:
        """Action for this step from the estimate (``None``: use the raw observation).

        Parameters
        ----------
        estimate : Estimate or None
            Needs ``robot_mean`` ``(3,)`` and ``parts_mean`` ``(p, 2)``.
        obs : dict
            The observation; only the exact gripper flag and held index are read from it
            (and the noisy readings when ``estimate`` is None).

        Returns
        -------
        (4,) float32 ndarray
            ``vx, vy, ω, grip`` in ``[-1, 1]``.
        """
        task = self.task
        if estimate is None:
            o = split_observation(obs["observation"], task.n_parts)
            pose, parts = o.robot, o.parts
            closed, held = o.gripper_closed, o.held
            cov = np.zeros((task.n_parts, 2, 2))
        else:
            # only the exact fields of the observation (split_observation's)
            closed, held = gripper_state(obs["observation"], task.n_parts)
            pose = np.asarray(estimate.robot_mean, dtype=float)
            parts = np.asarray(estimate.parts_mean, dtype=float)
            cov = np.asarray(estimate.parts_cov, dtype=float)
        self._step += 1
        while self._skip and self._skip[0][0] <= self._step:
            self._skip.popleft()
        self._parts = parts.copy()
        if self._unwedge > 0 and (held is not None or not closed):
            return self._act_unwedge(pose, parts, held)
        if self._detour is not None:
            along = self._follow_detour(pose, parts, held)
            if along is not None:
                return along
        if held is not None:
            return self._act_move(pose, parts, held)
        if closed:
            # closed with nothing held: the grasp failed; reopen and re-approach
            self._event("grasp_failed", -1 if self.target is None else self.target)
            self._on_goal = False
            self._cooldown = GRASP_COOLDOWN
            self.subtask = None
            return self._action(np.zeros(3), grip=False)
        if self.phase == "move":
            # the part was released (by us or by a stall): pick the next one
            self.phase = "select"
        self._update_status(parts, cov)
        return self._act_engage(pose, parts)

    # ------------------------------------------------------------------ closed loop
    def closed_loop_map(
        self, poses: NDArray[np.float64], parts: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """The seed's ``f(x) = x + τ u(x)`` for the subtask of the last action.

        Parameters
        ----------
        poses : (M, 3) ndarray
            Robot poses (particles).
        parts : (p, 2) ndarray, optional
            Part positions to evaluate the law with; default the estimate the last action
            was computed from (a filter passes its own parts estimate).

        Returns
        -------
        (M, 3) ndarray
            Poses after one step of the control law evaluated *at each pose* (the identity
            after a grip-only step).
        """
        poses = np.asarray(poses, dtype=float)
        if self.subtask is None or self._parts is None:
            return poses.copy()
        b = self._parts if parts is None else np.asarray(parts, dtype=float)
        shift = self._frame_shift()
        out = control.closed_loop_map(poses + shift, b, self.task, self._law(), self.subtask)
        out[:, 2] = wrap_angle(out[:, 2] - shift[2])
        return out

    def closed_loop_jacobian(
        self, poses: NDArray[np.float64], parts: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """``∂f/∂x`` of :meth:`closed_loop_map`, shape ``(M, 3, 3)`` (eq. 11's ``F̃``)."""
        poses = np.asarray(poses, dtype=float)
        eye = np.broadcast_to(np.eye(3), (len(poses), 3, 3)).copy()
        if self.subtask is None or self._parts is None:
            return eye
        b = self._parts if parts is None else np.asarray(parts, dtype=float)
        shift = self._frame_shift()
        jac = control.nav_displacement_jacobian(
            poses + shift, b, self.task, self._law(), self.subtask
        )
        return eye + jac

    def _frame_shift(self) -> NDArray[np.float64]:
        """Pose offset from the robot frame to the gripper frame of the current subtask."""
        if self.subtask is not None and self.subtask.phase == "move":
            return np.array([0.0, 0.0, self._grasp_offset])
        return np.zeros(3)

    # ------------------------------------------------------------------ phases
    def _act_engage(self, pose: NDArray[np.float64], parts: NDArray[np.float64]) -> Any:
        task = self.task
        if (
            self.phase in ("select", "done", "wait")
            or self.target is None
            or self.target not in self._todo
        ):
            self._select(parts, pose)
        if self.target is None:
            self.subtask = None
            if self._pending:
                return self._act_wait(pose, parts)
            self.phase = "done"
            return self._action(np.zeros(3), grip=False)
        self._hold = None
        i = self.target
        self.phase = "engage"
        self.subtask = self._subtask("engage", i)
        self._law_now = self._boosted(i)
        delta = control.nav_displacement(pose[None, :], parts, task, self._law_now, self.subtask)[0]
        offset = parts[i] - pose[:2]
        gap = float(np.hypot(*offset)) - float(task.robot_part_contact[i])
        # wrap_angle_scalar: wrap_angle's formula and bits on one float
        bearing_err = wrap_angle_scalar(math.atan2(offset[1], offset[0]) - float(pose[2]))
        if self.close_in:
            delta = self._close_in(pose, parts, i, offset, gap, delta)
        if self._stalled(gap):
            along = self._start_detour(pose, parts, i, held=False)
            if along is not None:
                return along
            self._abandon(i, "stall_engage")
            self._unwedge = UNWEDGE_STEPS
            self._escapes += 1
            return self._act_unwedge(pose, parts, None)
        if gap <= self.grasp_gap:
            # in reach: turn only (pressing on towards a part whose gap the estimate
            # overstates pushes it away; a failed grasp is mostly a heading error)
            delta = np.array([0.0, 0.0, delta[2]])
            self.subtask = None
        if self._cooldown > 0:
            self._cooldown -= 1
            return self._action(delta, grip=False)
        if gap <= self.grasp_gap and abs(bearing_err) <= 0.5 * task.grasp_half_angle:
            self._event("grasp", i)
            self._estimate_grasp(pose, parts, i)
            self.subtask = None
            # the gripper closes at the start of the step: a part within one step of its
            # goal is carried onto it in the same step (one step of actuation noise, not two)
            onto = self._onto_goal(pose[:2], parts, i)
            return onto if onto is not None else self._action(np.zeros(3), grip=True)
        return self._action(delta, grip=False)

    def _act_move(self, pose: NDArray[np.float64], parts: NDArray[np.float64], held: int) -> Any:
        task = self.task
        if self.phase != "move" or self.target != held or self._grasp_distance is None:
            if self._grasp_distance is None or self.target != held:
                self._estimate_grasp(pose, parts, held)
            self.target = held
            self.phase = "move"
            self._start_subtask()
            self._event("move", held)
        assert self._grasp_distance is not None
        d = self._grasp_distance
        # the carried part where the estimate puts it; the law runs on the gripper pose
        # consistent with it (the robot's estimate shifted by the discrepancy)
        gripper_pose = self._gripper_pose(pose, parts, held)
        dist = float(goal_distances(parts[held], task.goals_array[held]))
        if dist <= self.release_fraction * task.goal_tol or self._on_goal:
            # released within the margin, or right after a step commanded onto the goal:
            # the belief of a carried part is no sharper than one step's actuation noise, so
            # hovering only adds noise; the static part's readings then verify the placement
            self._on_goal = False
            self._event("release", held)
            self._placed.add(held)
            self._attempts[held] = self._attempts.get(held, 0) + 1
            self._boost.pop(held, None)
            self._release()
            # open and back straight away from the part in the same step: the actuation
            # noise of a robot left at grasp distance would bump the part it just placed
            for frac in (1.0, 0.5, 0.0):
                away = -frac * task.step_length * heading_vector(gripper_pose[2])
                if frac == 0.0 or self._clear(gripper_pose[:2] + away, parts, skip=held):
                    break
            return self._action(np.array([*away, 0.0]), grip=False)
        if self._stalled(dist):
            along = self._start_detour(pose, parts, held, held=True)
            if along is not None:
                return along
            if self._boost.get(held, 0) < MAX_BOOST:
                # escape first, holding on: straight out of the pocket, exponents doubled
                self._event("unwedge", held)
                self._boost[held] = self._boost.get(held, 0) + 1
                self._unwedge = UNWEDGE_STEPS
                self._escapes += 1
                return self._act_unwedge(pose, parts, held)
            self._attempts[held] = self._attempts.get(held, 0) + 1
            self._abandon(held, "stall_move")
            return self._action(np.zeros(3), grip=False)
        onto = self._onto_goal(gripper_pose[:2], parts, held)
        if onto is not None:
            return onto
        self.subtask = self._subtask("move", held, d)
        self._law_now = self._boosted(held)
        delta = control.nav_displacement(
            gripper_pose[None, :], parts, task, self._law_now, self.subtask
        )[0]
        return self._action(delta, grip=True)

    # ------------------------------------------------------------------ detour
    def _gripper_pose(
        self, pose: NDArray[np.float64], parts: NDArray[np.float64], held: int
    ) -> NDArray[np.float64]:
        """The gripper-frame pose ``(x, y, θ̂ + δ̂)`` whose carried part is at its estimate."""
        assert self._grasp_distance is not None
        heading = pose[2] + self._grasp_offset
        return np.array([*(parts[held] - self._grasp_distance * heading_vector(heading)), heading])

    def _start_detour(
        self, pose: NDArray[np.float64], parts: NDArray[np.float64], i: int, *, held: bool
    ) -> NDArray[np.float32] | None:
        """On a stall of part ``i`` that has stalled before (since it was last placed), plan a
        grid path (:mod:`baselines.detour`), start following it and return its first step (a
        step in place, the gripper as it is, when that step already ends it); None when the
        option is off, this is the part's first stall, or there is no path (or one of a single
        cell)."""
        if not self.detour or self._boost.get(i, 0) < 1:
            return None
        if held:
            assert self._grasp_distance is not None
            path = plan_move(
                self._gripper_pose(pose, parts, i), self._grasp_distance, parts, self.task, i
            )
        else:
            path = plan_engage(pose[:2], parts, self.task, i)
        if path is None or len(path) < 2:
            # no path, or one with nothing to follow (the start is already at its end)
            self._event("no_detour", i)
            return None
        self._event("detour", i)
        self._boost[i] = min(self._boost.get(i, 0) + 1, MAX_BOOST)
        self._detour = _Detour("move" if held else "engage", i, path)
        along = self._follow_detour(pose, parts, i if held else None)
        return along if along is not None else self._action(np.zeros(3), grip=held)

    def _follow_detour(
        self, pose: NDArray[np.float64], parts: NDArray[np.float64], held: int | None
    ) -> NDArray[np.float32] | None:
        """The next straight step along the detour; None (and the detour dropped) once it is
        done, blocked, overdue, or no longer matches what the gripper holds."""
        det = self._detour
        assert det is not None
        task = self.task
        moving = det.kind == "move"
        if (held == det.part) != moving or (not moving and held is not None):
            self._end_detour("detour_lost")
            return None
        here = self._gripper_pose(pose, parts, det.part) if moving else pose.copy()
        path = det.path
        window = path[det.at : det.at + DETOUR_LOOKAHEAD + 1, :2]
        det.at += int(np.argmin(np.hypot(*(window - here[:2]).T)))
        if det.at == len(path) - 1 or det.steps > 3 * len(path) + 20:
            self._end_detour("detour_end")
            return None
        delta = self._detour_step(here, path, det.at, moving)
        if not moving:
            to = parts[det.part] - pose[:2]
            turn = wrap_angle(math.atan2(to[1], to[0]) - pose[2])
            delta[2] = float(np.clip(0.5 * turn, -task.max_turn, task.max_turn))
        det.steps += 1
        skip = det.part if moving else -1

        def gap_after(shift: NDArray[np.float64]) -> float:
            if not moving:
                return self._min_gap(pose[:2] + shift[:2], parts, skip=skip)
            assert self._grasp_distance is not None
            q = here[:2] + shift[:2] + self._grasp_distance * heading_vector(here[2] + shift[2])
            return self._min_gap(here[:2] + shift[:2], parts, skip=skip, carried=(q, skip))

        if gap_after(delta) < min(DETOUR_FLOOR, gap_after(np.zeros(3))):
            det.blocked += 1
            if det.blocked > DETOUR_BLOCKED:
                self._end_detour("detour_blocked")
                return None
            delta[:] = 0.0
        self.subtask = None
        return self._action(delta, grip=moving)

    def _detour_step(
        self, here: NDArray[np.float64], path: NDArray[np.float64], at: int, moving: bool
    ) -> NDArray[np.float64]:
        """The displacement towards the farthest waypoint (at most :data:`DETOUR_LOOKAHEAD`
        past ``at``) within one step, or the step towards the next one, cut to the limits."""
        task = self.task
        best = None
        for j in range(at + 1, min(at + DETOUR_LOOKAHEAD, len(path) - 1) + 1):
            delta = np.zeros(3)
            delta[:2] = path[j, :2] - here[:2]
            if moving:
                delta[2] = float(wrap_angle(path[j, 2] - here[2]))
            fits = np.hypot(*delta[:2]) <= task.step_length and abs(delta[2]) <= task.max_turn
            if best is None or fits:
                best = delta
            if not fits:
                break
        assert best is not None
        scale = max(np.hypot(*best[:2]) / task.step_length, abs(best[2]) / task.max_turn, 1.0)
        return best / scale

    def _end_detour(self, why: str) -> None:
        """Drop the detour (the law takes over, with fresh stall windows)."""
        assert self._detour is not None
        self._event(why, self._detour.part)
        self._detour = None
        self._start_subtask()

    # ------------------------------------------------------------------ helpers
    def _close_in(
        self,
        pose: NDArray[np.float64],
        parts: NDArray[np.float64],
        i: int,
        offset: NDArray[np.float64],
        gap: float,
        delta: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """The law's step ``delta`` replaced by one straight step to ``close_in_gap`` (its
        turn kept) when the estimated ``gap`` is above ``grasp_gap`` and within one full
        step of it, and the step keeps :data:`STRAIGHT_CLEARANCE`; else ``delta``."""
        task = self.task
        target = self.close_in_gap
        if not (self.grasp_gap < gap <= task.step_length + target):
            return delta
        dist = math.hypot(float(offset[0]), float(offset[1]))
        step = (gap - target) / dist * offset
        if not self._clear(pose[:2] + step, parts, skip=i):
            return delta
        return np.array([step[0], step[1], delta[2]])

    def _estimate_grasp(
        self, pose: NDArray[np.float64], parts: NDArray[np.float64], i: int
    ) -> None:
        """Estimate the rigid grasp offset (distance and bearing) of part ``i``."""
        task = self.task
        offset = parts[i] - pose[:2]
        c = float(task.robot_part_contact[i])
        self._grasp_distance = float(np.clip(np.hypot(*offset), c, c + task.grasp_reach))
        bearing = float(wrap_angle(math.atan2(offset[1], offset[0]) - pose[2]))
        half = task.grasp_half_angle
        self._grasp_offset = float(np.clip(bearing, -half, half))

    def _onto_goal(
        self, robot: NDArray[np.float64], parts: NDArray[np.float64], i: int
    ) -> NDArray[np.float32] | None:
        """The straight step that carries part ``i`` onto its goal (a pure translation of
        robot and part), if the goal is within one full step and the step keeps
        :data:`STRAIGHT_CLEARANCE`; a full straight step towards it if the goal is within
        ``straight_reach`` (the straight carry); else None. Used on the grasp step (the
        gripper closes at the start of the step, so the part moves with it) and in move."""
        task = self.task
        goal = task.goals_array[i]
        to_goal = goal - parts[i]
        dist = float(np.hypot(*to_goal))  # np.hypot, as before: the same comparison bits
        if dist > task.step_length:
            # the straight carry: a full step towards the goal, no turn
            if dist > self.straight_reach:
                return None
            step = to_goal * (task.step_length / dist)
            if not self._clear(robot + step, parts, skip=i, carried=(parts[i] + step, i)):
                return None
            self.subtask = None
            return self._action(np.array([*step, 0.0]), grip=True)
        if not self._clear(robot + to_goal, parts, skip=i, carried=(goal, i)):
            return None
        self.subtask = None
        self._on_goal = True
        return self._action(np.array([*to_goal, 0.0]), grip=True)

    def _act_unwedge(
        self, pose: NDArray[np.float64], parts: NDArray[np.float64], held: int | None
    ) -> Any:
        """One straight step away from the obstacles near the robot (and the carried part):
        the escape from a pocket where the clearance cap leaves the law no room to move."""
        task = self.task
        self._unwedge = max(self._unwedge - 1, 0)
        self.subtask = None
        push = np.zeros(2)
        centres = [(pose[:2], task.robot_radius)]
        if held is not None:
            centres.append((parts[held], float(task.radii[held])))
        lo, hi = np.array(task.workspace[:2]), np.array(task.workspace[2:])
        for centre, radius in centres:
            for j in range(task.n_parts):
                if j == held:
                    continue
                off = centre - parts[j]
                dist = float(np.hypot(*off))
                gap = dist - radius - float(task.radii[j])
                if gap < UNWEDGE_REACH and dist > 1e-9:
                    push += off / dist / (max(gap, 0.0) + 0.1)
            for axis in range(2):
                if centre[axis] - lo[axis] - radius < UNWEDGE_REACH:
                    push[axis] += 1.0 / (max(centre[axis] - lo[axis] - radius, 0.0) + 0.1)
                if hi[axis] - centre[axis] - radius < UNWEDGE_REACH:
                    push[axis] -= 1.0 / (max(hi[axis] - centre[axis] - radius, 0.0) + 0.1)
        # and sideways to the target, alternating sides with each stall (a pocket the
        # potentials hold the robot in is left round its edge)
        i = held if held is not None else self.target
        if i is not None:
            here = parts[held] if held is not None else pose[:2]
            there = task.goals_array[i] if held is not None else parts[i]
            to = there - here
            dist = float(np.hypot(*to))
            if dist > 1e-9:
                side = 1.0 if self._escapes % 2 == 0 else -1.0
                push += 0.5 * side * np.array([-to[1], to[0]]) / dist + 0.5 * to / dist
        n = float(np.hypot(*push))
        step = np.zeros(3)
        if n > 1e-12:
            step[:2] = 0.5 * task.step_length * push / n
            skip = -1 if held is None else held

            def gap_after(shift: NDArray[np.float64]) -> float:
                carried = None if held is None else (parts[held] + shift, held)
                return self._min_gap(pose[:2] + shift, parts, skip=skip, carried=carried)

            # never closer than 0.05 to anything, unless the step opens the tightest gap
            if gap_after(step[:2]) < min(0.05, gap_after(np.zeros(2))):
                step[:2] = 0.0
        return self._action(step, grip=held is not None)

    def _min_gap(
        self,
        robot: NDArray[np.float64],
        parts: NDArray[np.float64],
        *,
        skip: int,
        carried: tuple[NDArray[np.float64], int] | None = None,
    ) -> float:
        """Smallest gap from a robot at ``robot`` (and the carried part ``carried =
        (position, index)``) to every other part and to the walls, on the estimate."""
        task = self.task
        others = np.array([j for j in range(task.n_parts) if j != skip], dtype=int)
        lo, hi = np.array(task.workspace[:2]), np.array(task.workspace[2:])
        disks = [(robot, task.robot_radius)]
        if carried is not None:
            disks.append((carried[0], float(task.radii[carried[1]])))
        out = math.inf
        for centre, radius in disks:
            if others.size:
                gap = np.hypot(*(parts[others] - centre).T) - (radius + task.radii[others])
                out = min(out, float(np.min(gap)))
            out = min(out, float(np.min(centre - lo)) - radius, float(np.min(hi - centre)) - radius)
        return out

    def _clear(
        self,
        robot: NDArray[np.float64],
        parts: NDArray[np.float64],
        *,
        skip: int,
        carried: tuple[NDArray[np.float64], int] | None = None,
    ) -> bool:
        """Whether the straight steps that bypass the potentials' law (the final step onto a
        goal, backing off after a release) keep :data:`STRAIGHT_CLEARANCE` from the other
        parts and the walls."""
        return self._min_gap(robot, parts, skip=skip, carried=carried) >= STRAIGHT_CLEARANCE

    def _is_placed(self, parts: NDArray[np.float64], i: int) -> bool:
        """Placed judgement on the estimate, with hysteresis for parts we released."""
        dist = float(goal_distances(parts[i], self.task.goals_array[i]))
        if i in self._placed:
            if dist <= self.unplace_tol:
                return True
            self._placed.discard(i)
        return dist <= self.task.goal_tol

    def _update_status(self, parts: NDArray[np.float64], cov: NDArray[np.float64]) -> None:
        """Sort the parts into placed / to do / pending by the placement rule."""
        task = self.task
        p = task.n_parts
        doubted: list[int] = []
        pending: list[int] = []
        if self.placement == "literal":
            for i in range(p):
                if not self._is_placed(parts, i):
                    doubted.append(i)
        else:
            # sd = sqrt(λ_max) at most the resolution, decided on eigh's eigenvalues (exactly
            # as eigvalsh would decide it: sd_at_most), with the probabilities
            prob, sharp = prob_within_disk_and_sharp(
                parts, cov, task.goals_array, task.goal_tol, self._sharp_limit()
            )
            self.place_probs = prob
            place, doubt, keep = self.place_prob, self.doubt_prob, self.keep_prob
            # placed: q >= place; doubted: not placed and (q <= doubt or (sharp and q < keep));
            # pending: the rest (Python's float comparisons are numpy's, NaN included)
            for i, (q, s) in enumerate(zip(prob.tolist(), sharp.tolist(), strict=True)):
                if q >= place:
                    continue
                if q <= doubt or (s and q < keep):
                    doubted.append(i)
                else:
                    pending.append(i)
        for i in doubted:
            if self._attempts.get(i, 0) >= self.max_attempts and i not in self._given_up:
                self._given_up.add(i)
                self._event("give_up", i)
        self._todo = set(doubted) - self._given_up
        self._pending = set(pending) - self._given_up
        if self.idle == "correct" and not self._todo and self._pending:
            # nothing doubted: take the pending part least likely placed (decided afresh
            # every step, as the doubts are)
            probs = self.place_probs  # set: only the belief rule has pending parts
            assert probs is not None
            j = min(self._pending, key=lambda k: (probs[k], k))
            self._todo = {j}
            self._pending.discard(j)

    def _sharp_limit(self) -> float:
        """``resolve_fraction · resolution_sd(goal_tol, place_prob)``, the sd at most which a
        belief is sharp, computed once per value of its three inputs.

        Returns
        -------
        float
        """
        key = (self.task.goal_tol, self.place_prob, self.resolve_fraction)
        if key != self._limit_key:
            self._limit = self.resolve_fraction * resolution_sd(key[0], key[1])
            self._limit_key = key
        return self._limit

    def _act_wait(self, pose: NDArray[np.float64], parts: NDArray[np.float64]) -> Any:
        """Hold still, ``hold_gap`` clear of the nearest part, while placements verify."""
        task = self.task
        if self.phase != "wait" or self._hold is None:
            self._event("wait", -1)
            hold = pose[:2].copy()
            off = pose[:2] - parts
            dist = np.hypot(off[:, 0], off[:, 1])
            j = int(np.argmin(dist - task.robot_part_contact))
            want = float(task.robot_part_contact[j]) + self.hold_gap
            if dist[j] < want:
                unit = off[j] / dist[j] if dist[j] > 1e-9 else np.array([1.0, 0.0])
                hold = parts[j] + want * unit
            lo = np.array(task.workspace[:2]) + task.robot_radius
            hi = np.array(task.workspace[2:]) - task.robot_radius
            self._hold = np.clip(hold, lo, hi)
        self.phase = "wait"
        step = self._hold - pose[:2]
        n = float(np.hypot(*step))
        cap = 0.5 * task.step_length
        if n > cap:
            step = step * (cap / n)
        return self._action(np.array([*step, 0.0]), grip=False)

    def _select(self, parts: NDArray[np.float64], pose: NDArray[np.float64] | None = None) -> None:
        todo = sorted(self._todo)
        skipped = {i for _, i in self._skip}
        # corrections (parts released before) go to the nearest; first moves follow h(b)
        again = [j for j in todo if self._attempts.get(j, 0) > 0 and j not in skipped]
        if again and pose is not None:
            dist = [float(np.hypot(*(parts[j] - pose[:2]))) for j in again]
            i: int | None = again[int(np.argmin(dist))]
        elif any(j not in skipped for j in todo):
            i = next_part(parts, self.task, self._law_at(0), exclude=skipped, candidates=todo)
        else:
            i = None  # no candidate (e.g. waiting on pending parts): next_part's answer
        if i is None and self._skip and todo:
            self._skip.clear()
            i = next_part(parts, self.task, self._law_at(0), candidates=todo)
        if i != self.target:
            self._start_subtask()
        self.target = i
        if i is not None:
            self._event("select", i)

    def _subtask(
        self, phase: Literal["engage", "move"], part: int, grasp_distance: float | None = None
    ) -> Subtask:
        """``Subtask(phase, part, grasp_distance)``: the previous step's object while its
        fields are the same (a frozen value; the control law then finds its packed constants
        by identity, :func:`parts_env.control._packed`).

        Parameters
        ----------
        phase : {"engage", "move"}
        part : int
        grasp_distance : float or None
            Move only.

        Returns
        -------
        Subtask
        """
        last = self._last_subtask
        if (
            last is None
            or last.phase != phase
            or last.part != part
            or last.grasp_distance != grasp_distance
        ):
            last = Subtask(phase, part, grasp_distance)
            self._last_subtask = last
        return last

    def _release(self) -> None:
        self.phase = "select"
        self.subtask = None
        self._grasp_distance = None
        self._start_subtask()

    def _law(self) -> LawParams:
        """The law (with boosted exponents) that produced the last action."""
        return self._law_now if self._law_now is not None else self._law_at(0)

    def _boosted(self, i: int) -> LawParams:
        """The law whose exponents the escape rule uses for part ``i``."""
        return self._law_at(self._boost.get(i, 0))

    def _law_at(self, n: int) -> LawParams:
        """The episode's law with ``k2, k3`` doubled ``n`` times (made once per level)."""
        law = self._laws.get(n)
        if law is None:
            base = self._laws.get(0)
            if base is None:
                raise RuntimeError("call reset(obs, task) before act()")
            assert base.k2 is not None and base.k3 is not None
            law = base.replace(k2=base.k2 * 2**n, k3=base.k3 * 2**n)
            self._laws[n] = law
        return law

    def _abandon(self, i: int, why: str) -> None:
        self._event(why, i)
        self._boost[i] = min(self._boost.get(i, 0) + 1, MAX_BOOST)
        self._skip.append((self._step + self.stall_window, i))
        self._release()

    def _start_subtask(self) -> None:
        self._progress = []
        self._prev_window_mean = None

    def _stalled(self, metric: float) -> bool:
        """Window-mean progress test (robust to estimate noise)."""
        self._progress.append(metric)
        w = self.stall_window
        if len(self._progress) < w:
            return False
        mean = float(np.mean(self._progress))
        self._progress = []
        prev, self._prev_window_mean = self._prev_window_mean, mean
        return prev is not None and prev - mean < self.stall_progress

    def _event(self, name: str, part: int) -> None:
        self.events.append((self._step, name, part))

    def _action(self, delta: NDArray[np.float64], *, grip: bool) -> NDArray[np.float32]:
        return control.displacement_to_action(delta, self.task, grip)
