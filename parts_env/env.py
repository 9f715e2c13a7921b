"""``PartsRearrangeEnv``: the Gymnasium environment (docs/MODEL.md §1-4, §9)."""

from __future__ import annotations

import dataclasses
import math
import operator
import struct
from collections.abc import Mapping
from typing import Any, NamedTuple, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from parts_env.arrangement import Layout, sample_goals, sample_layout, validate_layout
from parts_env.geometry import goal_distances, wrap_angle_scalar
from parts_env.metrics import success
from parts_env.physics import CONTACT_KINDS, PhysicsParams, StepEvents, World
from parts_env.spaces import action_space, make_observation_space, velocity_scalar
from parts_env.task import MOVED_FIELDS, Task, make_task, unknown_fields_error

__all__ = [
    "ENV_STREAMS",
    "REWARD_TYPES",
    "PartsRearrangeEnv",
    "TrueState",
    "env_streams",
    "side_stream",
]

FloatArray = NDArray[np.float64]
ObsDict = dict[str, NDArray[np.float32]]

#: The env's random streams, in spawn order: ``reset(seed=s)`` uses the children of
#: ``SeedSequence(s)`` (:func:`env_streams`).
ENV_STREAMS: tuple[str, ...] = ("layout", "sensor", "actuation")


def env_streams(seed: int | np.random.SeedSequence) -> list[np.random.SeedSequence]:
    """The layout, sensor and actuation streams of ``reset(seed=seed)`` (:data:`ENV_STREAMS`).

    The eq. 9 truth draws its readings and actuation noise from the same children, so the two
    truths share noise for one seed.
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return ss.spawn(len(ENV_STREAMS))


def side_stream(seed: int) -> np.random.SeedSequence:
    """A stream independent of the env's own for ``seed``: the next child of
    ``SeedSequence(seed)`` after :func:`env_streams`' (an estimator run beside the env, as in
    ``parts-bench episode --seed``)."""
    return np.random.SeedSequence(seed, spawn_key=(len(ENV_STREAMS),))


_F32 = struct.Struct("f")  # a float32 rounding (PartsRearrangeEnv._reward)

#: Steps of standard draws a stream prefetches (``PartsRearrangeEnv._draw``).
_DRAW_BLOCK = 64

#: Reward options of :class:`PartsRearrangeEnv`.
REWARD_TYPES: tuple[str, ...] = ("dense", "sparse")
_ENV_ARGS = (
    "n_parts",
    "difficulty",
    "noise",
    "noise_model",
    "reward_type",
    "render_mode",
    "task",
    "physics",
)


class TrueState(NamedTuple):
    """The simulator's true state (for the harness and metrics only; copies)."""

    robot: FloatArray  #: (3,) robot pose [x, y, θ], θ wrapped to (-π, π]
    parts: FloatArray  #: (p, 2) part centres
    held: int | None  #: index of the held part
    gripper_closed: bool  #: gripper state


def _psd_sqrt(cov: ArrayLike) -> FloatArray:
    """A matrix ``L`` with ``L Lᵀ = cov`` for a symmetric PSD ``cov`` (zeros allowed).

    Diagonal: ``diag(sqrt(cov_ii))`` (so noise axis ``i`` is draw ``i``); otherwise the
    Cholesky factor, or an eigen square root when ``cov`` is singular.
    """
    c = np.asarray(cov, dtype=float)
    if np.count_nonzero(c - np.diag(np.diag(c))) == 0:
        return np.diag(np.sqrt(np.clip(np.diag(c), 0.0, None)))
    try:
        return np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(c)
        return np.asarray(vecs * np.sqrt(np.clip(vals, 0.0, None)))


class PartsRearrangeEnv(gym.Env[dict[str, Any], Any]):
    """A disk robot with a gripper rearranges disk parts under noisy sensing.

    ## Description

    The task of Bayram, Ertüzün and Bozma (particle filter performance analysis of
    parts-moving robots under sensing uncertainty; controller of Karagöz, Bozma and
    Koditschek, IEEE T-RO 2004). A disk robot (radius ``ρ_r``, gripper heading ``θ``) shares a
    walled rectangle with ``p`` disk parts; each part has a goal. The robot pushes parts by
    contact or grasps one (gripper, docs/MODEL.md §3.1) and carries it rigidly. Physics is pymunk 7
    (``parts_env.physics``): top-down floor friction, force-limited drive, walls. The robot's
    pose and the part positions are observed through a noisy sensor; the true state is never
    in an observation or ``info`` (``true_state()`` gives it to the harness).

    ## Action Space

    ``Box(-1, 1, (4,), float32)``; any float dtype is accepted, a wrong shape, NaN or a value
    outside ``[-1, 1]`` raises ``ValueError`` (clipping is the user's choice, e.g.
    ``gymnasium.wrappers.ClipAction``).

    | Num | Action | Meaning |
    |-----|--------|---------|
    | 0   | vx     | planar velocity x, in units of ``task.max_speed`` |
    | 1   | vy     | planar velocity y (``(vx, vy)`` is scaled into the unit disk) |
    | 2   | ω      | heading rate, in units of ``task.max_turn_rate`` |
    | 3   | grip   | ``> 0`` closed, ``<= 0`` open; closing grasps per docs/MODEL.md §3.1 |

    Actuation noise ``η ~ N(0, task.proc_cov)`` per control step perturbs the commanded pose
    increment ``τ u``; in free space the realised increment is exactly ``τ u + η``. The planar
    command is scaled into the unit disk, so ``(1, 1)`` moves at the speed limit, not √2 times it.

    ## Observation Space

    A ``Dict`` of flat float32 Boxes in workspace units (docs/MODEL.md §4.5). Position bounds
    are the sensor range (``task.sensor_low`` .. ``task.sensor_high``: the workspace grown by
    ``task.sensor_margin``); a reading beyond it saturates to the bound and is counted in
    ``info["saturated"]``.

    | Key | Index | Observation | Noisy |
    |-----|-------|-------------|-------|
    | ``observation`` | 0, 1 | robot x, y | yes (``task.meas_cov``) |
    | | 2 | robot heading θ, wrapped to (-π, π] | yes |
    | | 3 | gripper closed (0/1) | no |
    | | 4 .. 3+p | one-hot of the held part (zeros if none) | no |
    | | 4+p .. 3+3p | part positions x1, y1, ..., xp, yp (held part too) | yes (``part_meas_cov``) |
    | ``achieved_goal`` | 0 .. 2p-1 | the perceived part positions (as above) | yes |
    | ``desired_goal`` | 0 .. 2p-1 | the goals, same order | no |

    ``noise_model`` ``"gaussian"`` adds Gaussian noise, ``"student_t"`` Student-t noise with
    ``task.student_t_dof`` degrees of freedom scaled to the same variance, ``"outliers"``
    Gaussian noise where each reading (the robot pose, or one part) is replaced with
    probability ``task.outlier_prob`` by a uniform draw over the sensor range. Noise level
    ``"none"`` gives exact readings (rounded to float32).

    ## Rewards

    ``compute_reward(achieved_goal, desired_goal, info)`` (vectorised over leading axes,
    HER-ready) on the *perceived* positions: ``"dense"`` (default) ``-mean_i ||ag_i - dg_i||``;
    ``"sparse"`` ``-1`` unless every part is within ``task.goal_tol`` of its goal, else ``0``.
    Collisions are not in the reward: ``info["cost"]`` counts them (Safety-Gymnasium style).

    ## Starting State

    ``parts_env.arrangement.sample_layout`` draws goals that hit the task's difficulty (seed
    §5 formula), part centres and a robot pose with no overlaps, from the layout stream.
    ``reset(options={"layout": Layout | {"robot", "parts", "goals"}})`` runs a fixed
    arrangement (validated: no overlap, inside the workspace).

    ## Episode End

    1. Termination: every part is within ``task.goal_tol`` of its goal on the true state
       (``info["is_success"]``).
    2. Truncation: the env's own limit ``task.max_episode_steps`` (``800 + 500 p`` control
       steps); it is registered with ``max_episode_steps=None``, so a ``max_episode_steps``
       given to ``gym.make`` adds a ``TimeLimit`` on top.

    ## Info

    ``is_success`` (bool), ``contacts`` (dict ``robot_part``/``held_part``/``part_part``/``wall``
    → contact onsets this step, debounced across substeps), ``touched`` (sorted part indices in
    those onsets), ``grasped`` (the part taken this step or None), ``grasp_failed`` (closed with
    nothing in reach), ``grasp_touch`` (1 when the part just grasped was touching the robot: that
    contact is not a collision, docs/MODEL.md §7.2), ``saturated`` (readings clipped to the
    sensor range this step), ``cost`` (float: contact onsets this step, walls apart). Episode
    collisions are ``sum(cost) - sum(grasp_touch)`` (``parts_env.metrics.episode_collisions``).

    ## Arguments

    ``gym.make("PartsRearrange-v2", n_parts=6, difficulty=None, noise="medium",
    noise_model="gaussian", reward_type="dense", render_mode=None, task=None, physics=None,
    **task_overrides)``

    * ``n_parts``: ``p`` (sizes the spaces).
    * ``difficulty``: ``"easy" | "medium" | "hard"``, a float, or None (medium for p >= 2, free
      goals for p = 1).
    * ``noise``: ``"none" | "low" | "medium" | "high"`` or a measurement variance.
    * ``noise_model``: ``"gaussian" | "student_t" | "outliers"``.
    * ``reward_type``: ``"dense" | "sparse"``.
    * ``render_mode``: None, ``"rgb_array"`` or ``"human"`` (pygame window).
    * ``task``: a complete :class:`~parts_env.task.Task`; it replaces the four task arguments
      above (which are then ignored) and cannot be combined with ``task_overrides``.
    * ``physics``: :class:`~parts_env.physics.PhysicsParams` (simulator constants).
    * ``task_overrides``: any other :class:`~parts_env.task.Task` field (e.g. ``tau=0.05``).

    After ``reset``, ``env.unwrapped.task`` is the episode's task (goals set): the constants
    the robot knows a priori. Seeds: ``reset(seed=s)`` spawns the layout, measurement and
    actuation streams from ``SeedSequence(s)``; an unseeded reset draws their entropy from
    ``self.np_random`` (reproducible after a seeded one).

    ## Version History

    * v2: free flight (``PhysicsParams.free_flight``): the leading substeps of a control step
      in which no contact can begin are advanced in closed form, the others run at a count
      set by the largest closing speed (at most 0.008 units per substep, at most 100); the
      same trajectories as v1 to rounding between contacts, contacts in distribution.
    * v1: opening the gripper sets the part down at rest (``PhysicsParams.release_at_rest``);
      in v0 a released part kept the carry's velocity and slid up to 0.3 units.
    * v0: initial version (pymunk 7 physics, 100 substeps per 0.1 s control step).
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        n_parts: int = 6,
        difficulty: str | float | None = None,
        noise: str | float = "medium",
        noise_model: str = "gaussian",
        reward_type: str = "dense",
        render_mode: str | None = None,
        task: Task | None = None,
        physics: PhysicsParams | None = None,
        **task_overrides: Any,
    ) -> None:
        if task is None:
            fields = {f.name for f in dataclasses.fields(Task) if f.init}
            unknown = sorted(set(task_overrides) - fields)
            if set(unknown) & set(MOVED_FIELDS):
                raise unknown_fields_error(unknown, sorted(fields))
            if unknown:
                raise TypeError(
                    f"PartsRearrangeEnv got unknown keyword argument(s) {unknown}; valid are "
                    f"{list(_ENV_ARGS)} and the Task fields {sorted(fields)}"
                )
            task = make_task(
                n_parts,
                noise=noise,
                difficulty=difficulty,
                noise_model=noise_model,
                **task_overrides,
            )
        elif task_overrides:
            raise TypeError(
                f"pass either task= or Task field overrides, not both; got task and "
                f"{sorted(task_overrides)}"
            )
        elif not isinstance(task, Task):
            raise TypeError(f"task must be a parts_env.Task, got {type(task).__name__}")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if physics is not None and not isinstance(physics, PhysicsParams):
            raise TypeError(f"physics must be a PhysicsParams, got {type(physics).__name__}")
        if task.difficulty is not None and task.goals is None:
            # fail at construction, not at the first reset, for an unreachable difficulty
            sample_goals(task, np.random.default_rng(0))
        self.base_task: Task = task
        self.task: Task = task
        self.reward_type = reward_type
        self.render_mode = render_mode
        self.physics_params = physics if physics is not None else PhysicsParams()
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / task.tau))}
        self.n_parts = task.n_parts
        self.observation_space = make_observation_space(task)
        self.action_space = action_space()
        self._meas_L = _psd_sqrt(task.meas_cov)
        self._part_L = _psd_sqrt(task.part_meas_cov)
        self._proc_L = _psd_sqrt(task.proc_cov)
        self._proc_L_rows = [tuple(row) for row in self._proc_L.tolist()]  # 3 floats each
        self._exact = task.meas_var == 0 and task.meas_var_heading == 0
        # one matrix maps the reading's standard draws to its noise (block diagonal)
        p = task.n_parts
        self._noise_L = np.zeros((3 + 2 * p, 3 + 2 * p))
        self._noise_L[:3, :3] = self._meas_L
        for j in range(p):
            self._noise_L[3 + 2 * j : 5 + 2 * j, 3 + 2 * j : 5 + 2 * j] = self._part_L
        self._lo = np.asarray(task.sensor_low, dtype=float)
        self._hi = np.asarray(task.sensor_high, dtype=float)
        self._init_step_constants(task)
        self._world: World | None = None
        self._goals_flat = np.zeros(2 * task.n_parts, dtype=np.float32)
        self._elapsed = 0
        self._layout_rng: np.random.Generator | None = None
        self._meas_rng = np.random.default_rng(0)
        self._act_rng = np.random.default_rng(0)
        self._overlay: Any = None
        self._caption: str | None = None
        self._renderer: Any = None

    def _init_step_constants(self, task: Task) -> None:
        """The step's constants of the task (the same for every episode of this env)."""
        p = task.n_parts
        # (state row, state column, noise index) of each reading x, y, x1, y1, ...
        self._xy_map: list[tuple[int, int, int]] = [
            (r, c, 2 * r + c - 1 + (r > 0)) for r in range(1 + p) for c in (1, 2)
        ]
        # a diagonal noise matrix's product, as Python floats (see _observe)
        diagonal = np.count_nonzero(self._noise_L - np.diag(np.diag(self._noise_L))) == 0
        self._noise_diag: list[float] | None = np.diag(self._noise_L).tolist() if diagonal else None
        lox, loy = (float(v) for v in self._lo)
        hix, hiy = (float(v) for v in self._hi)
        self._lo_xy, self._hi_xy = (lox, loy), (hix, hiy)
        # the readings are clipped in Python floats when that is numpy's clip to the bit: a
        # tie with a bound keeps the reading, which is the bound's bits unless the bound is 0
        self._clip_py = lox < hix and loy < hiy and 0.0 not in (lox, loy, hix, hiy)
        # the observation's gripper flag and held one-hot, by held part (None last)
        self._onehots: list[list[float]] = [
            [1.0 if i == j else 0.0 for i in range(p)] for j in range(p + 1)
        ]
        # step's reward is compute_reward's, computed without its input checks unless a
        # subclass overrides compute_reward
        self._own_reward = type(self).compute_reward is PartsRearrangeEnv.compute_reward
        self._goals64 = np.zeros(2 * p)
        self._drawn: dict[str, list[list[float]]] = {}  # _draw's prefetched rows, by stream

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsDict, dict[str, Any]]:
        """Start an episode (see the class docstring: Starting State, seeds)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"layout"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid options: ['layout']")
        if seed is not None:
            ss = np.random.SeedSequence(seed)
        else:
            ss = np.random.SeedSequence(self.np_random.integers(0, 2**63, size=4).tolist())
        layout_ss, meas_ss, act_ss = env_streams(ss)
        self._layout_rng = np.random.default_rng(layout_ss)
        self._meas_rng = np.random.default_rng(meas_ss)
        self._act_rng = np.random.default_rng(act_ss)
        self._drawn = {}
        base = self.base_task
        layout_opt = options.get("layout")
        if layout_opt is not None:
            if not isinstance(layout_opt, (Layout, Mapping)):
                raise ValueError(
                    f"options['layout'] must be a Layout or a mapping, got "
                    f"{type(layout_opt).__name__}"
                )
            layout = validate_layout(base, layout_opt)
        else:
            goals = base.goals_array if base.goals is not None else None
            layout = sample_layout(base, self._layout_rng, goals=goals)
        self.task = base.replace(goals=tuple((float(x), float(y)) for x, y in layout.goals))
        self._goals_flat = np.asarray(layout.goals, dtype=np.float32).reshape(-1)
        self._goals64 = self._goals_flat.astype(np.float64)
        self._world = World(self.task, layout.robot, layout.parts, self.physics_params)
        self._elapsed = 0
        parts = self._world.part_positions()
        obs, saturated = self._observe()
        events = StepEvents(dict.fromkeys(CONTACT_KINDS, 0), [], None, False, 0)
        info = self._info(events, success(parts, self.task), saturated)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action: ArrayLike) -> tuple[ObsDict, SupportsFloat, bool, bool, dict[str, Any]]:
        """Advance one control step of ``task.tau`` seconds."""
        world = self._world
        if world is None:
            raise RuntimeError("call reset() before step()")
        ax, ay, aw, grip = self._check_action(action)
        task = self.task
        vx, vy, omega = velocity_scalar(ax, ay, aw, task.max_speed, task.max_turn_rate)
        z0, z1, z2 = self._draw("actuation")
        # eta = proc_L @ z, each row summed by the builtin sum (its float summation, as before)
        e0, e1, e2 = [sum((l0 * z0, l1 * z1, l2 * z2)) for l0, l1, l2 in self._proc_L_rows]
        # World.step's conversions are done: the world takes the perturbed velocity directly
        tau = world.task.tau
        grip_events = world._apply_grip(grip > 0.0)
        events = world._advance(vx + e0 / tau, vy + e1 / tau, omega + e2 / tau, grip_events)
        self._elapsed += 1
        terminated = self._success()
        truncated = (not terminated) and self._elapsed >= task.max_episode_steps
        obs, saturated = self._observe()
        info = self._info(events, terminated, saturated)
        if self._own_reward:
            reward = self._reward(obs["observation"])
        else:
            reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal: ArrayLike, desired_goal: ArrayLike, info: Any) -> Any:
        """Reward of perceived part positions against goals, vectorised.

        Parameters
        ----------
        achieved_goal, desired_goal : (..., 2p) array_like
            Perceived part positions and goals (``obs["achieved_goal"]``,
            ``obs["desired_goal"]``), any leading axes.
        info : Any
            Unused (the reward is pure in the goals, so HER relabelling is exact).

        Returns
        -------
        float or (...) float32 ndarray
            A Python float for a single ``(2p,)`` pair, else a float32 array of the leading
            shape. Dense: ``-mean_i ||ag_i - dg_i||``; sparse: ``-1.0`` unless all parts are
            within ``task.goal_tol``, then ``0.0``.
        """
        ag = np.asarray(achieved_goal, dtype=np.float64)
        dg = np.asarray(desired_goal, dtype=np.float64)
        p = self.n_parts
        if ag.shape[-1:] != (2 * p,) or dg.shape[-1:] != (2 * p,):
            raise ValueError(
                f"achieved_goal and desired_goal must end in an axis of length 2p = {2 * p}, "
                f"got shapes {ag.shape} and {dg.shape}"
            )
        dist = goal_distances(
            ag.reshape((*ag.shape[:-1], p, 2)), dg.reshape((*dg.shape[:-1], p, 2))
        )
        if self.reward_type == "dense":
            r = -np.mean(dist, axis=-1)
        else:
            r = -(~np.all(dist <= self.task.goal_tol, axis=-1)).astype(np.float64)
        out = np.asarray(r, dtype=np.float32)
        if out.ndim == 0:
            return float(out)
        return out

    def true_state(self) -> TrueState:
        """The true state (copies): robot pose, part centres, held part, gripper flag."""
        world = self._require_world()
        pose = world.robot_pose()
        pose[2] = wrap_angle_scalar(float(pose[2]))  # wrap_angle's bits, without numpy
        return TrueState(pose, world.part_positions(), world.held, world.gripper_closed)

    def set_overlay(self, estimate: Any | None, caption: str | None = None) -> None:
        """Draw an estimate over the rendered scene, and a caption below it.

        Parameters
        ----------
        estimate : Estimate-like or None
            Duck-typed: ``robot_mean`` (3,), ``robot_cov`` (3, 3), ``parts_mean`` (p, 2),
            optional ``parts_cov`` (p, 2, 2) and ``particles`` (N, ≥ 2). None removes it.
        caption : str, optional
            A line under the scene (``run_episode`` writes the step and the controller's
            phase).
        """
        self._overlay = estimate
        self._caption = caption

    def render(self) -> NDArray[np.uint8] | None:
        """Render per ``render_mode``: ``rgb_array`` → ``(H, W, 3)`` uint8; ``human`` → None."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to gym.make / PartsRearrangeEnv"
            )
            return None
        from parts_env.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.base_task, fps=self.metadata["render_fps"])
        frame = self._renderer.draw(self.task, self.true_state(), self._overlay, self._caption)
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return self._renderer.to_array(frame)

    def close(self) -> None:
        """Release the window and the world (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    # ------------------------------------------------------------------ internals
    def _require_world(self) -> World:
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world

    def _check_action(self, action: ArrayLike) -> list[float]:
        """The action as four Python floats ``[vx, vy, ω, grip]``, or a ``ValueError``."""
        if type(action) is np.ndarray and action.shape == (4,) and action.dtype.char in "fd":
            vals: list[float] = action.tolist()  # Python floats already (float32 exactly)
        else:
            a = np.asarray(action)
            if a.dtype.kind not in "fiu":
                raise ValueError(
                    f"action must be a real float array of shape (4,), got dtype {a.dtype}"
                )
            if a.shape != (4,):
                raise ValueError(
                    f"action must have shape (4,) (vx, vy, omega, grip), got shape {a.shape}"
                )
            vals = [float(x) for x in a.tolist()]
        a0, a1, a2, a3 = vals
        # NaN fails every comparison: -1 <= x <= 1 is False for it, as for values outside
        if -1.0 <= a0 <= 1.0 and -1.0 <= a1 <= 1.0 and -1.0 <= a2 <= 1.0 and -1.0 <= a3 <= 1.0:
            return vals
        if any(math.isnan(x) for x in vals):
            raise ValueError(f"action must be finite, got {vals}")
        raise ValueError(
            f"action must lie in [-1, 1] (the action space), got {vals}; "
            "wrap the env in gymnasium.wrappers.ClipAction to clip"
        )

    def _draw(self, stream: str) -> list[float]:
        """This step's standard draws of a stream, as the per-step call would give them.

        ``"actuation"``: ``_act_rng.standard_normal(3)``; ``"sensor"``:
        ``_meas_rng.standard_normal(3 + 2p)``, or for ``noise_model="student_t"``
        ``_meas_rng.standard_t(dof, 3 + 2p) * sqrt((dof - 2) / dof)``. They are drawn
        :data:`_DRAW_BLOCK` steps at a time: numpy's generators fill an array element by
        element from the bit stream, so row ``k`` of one ``(K, n)`` draw is the ``k``-th of
        ``K`` draws of ``n`` (the generator's own state runs up to a block ahead; the stream
        is the episode's alone, and ``reset`` starts new ones).

        Returns
        -------
        list of float
            ``3`` (actuation) or ``3 + 2p`` (sensor) draws.
        """
        rows = self._drawn.get(stream)
        if not rows:
            if stream == "actuation":
                block = self._act_rng.standard_normal((_DRAW_BLOCK, 3))
            else:
                n = 3 + 2 * self.n_parts
                task = self.task
                if task.noise_model == "student_t":
                    dof = task.student_t_dof
                    block = self._meas_rng.standard_t(dof, size=(_DRAW_BLOCK, n)) * math.sqrt(
                        (dof - 2.0) / dof
                    )
                else:
                    block = self._meas_rng.standard_normal((_DRAW_BLOCK, n))
            rows = block.tolist()
            rows.reverse()  # popped from the end
            self._drawn[stream] = rows
        return rows.pop()

    def _success(self) -> bool:
        """:func:`parts_env.metrics.success` of the true state, decided in Python floats.

        A part is at its goal when ``np.hypot(ex, ey) <= goal_tol`` (``e`` its offset, the
        same float64 differences). ``np.hypot`` is accurate to about an ulp, far below the
        relative 1e-9 used here, so ``ex² + ey²`` (rounded: three roundings) above
        ``goal_tol² (1 + 1e-9)`` means not at the goal and below ``goal_tol² (1 - 1e-9)``
        at the goal; in the band between (or for a NaN, or a goal_tol under 1e-100, where
        the squares could underflow) the test is ``success`` itself.
        """
        world = self._require_world()
        task = self.task
        tol = task.goal_tol
        if not tol >= 1e-100:
            return success(world.part_positions(), task)
        tol2 = tol * tol
        inside, outside = tol2 * (1.0 - 1e-9), tol2 * (1.0 + 1e-9)
        rows = world._state_rows()
        sure = True
        for j, (gx, gy) in enumerate(task.goals or ()):
            row = rows[j + 1]
            ex, ey = row[1] - gx, row[2] - gy
            d2 = ex * ex + ey * ey
            if d2 > outside:
                return False
            if not d2 < inside:
                sure = False
        return True if sure else success(world.part_positions(), task)

    def _reward(self, vec: NDArray[np.float32]) -> float:
        """``compute_reward`` of this step's observation, without its input handling.

        Parameters
        ----------
        vec : (4 + 3p,) float32 ndarray
            ``obs["observation"]``; its perceived part positions are ``achieved_goal``, the
            goals of the episode (``_goals_flat``) ``desired_goal``.

        Returns
        -------
        float
            As ``float(compute_reward(achieved_goal, desired_goal, info))``: the same numpy
            calls on the same layouts (``np.hypot`` on stride-2 views, ``np.mean``'s sum
            ``np.add.reduce``), so the same bits.
        """
        p = self.n_parts
        e = vec[4 + p :].astype(np.float64)
        e -= self._goals64
        dist = np.hypot(e[0::2], e[1::2])
        if self.reward_type == "dense":
            # np.mean(dist, axis=-1): np.add.reduce with mean's arguments, over the count
            total = np.add.reduce(dist, axis=-1, dtype=None, out=None, keepdims=False, where=True)
            r = float(-(total / p))
            if abs(r) < 3e38:  # to float32 and back: struct's C cast (float)r is numpy's
                return float(_F32.unpack(_F32.pack(r))[0])
            return float(np.float32(r))  # (struct refuses an overflow, numpy gives inf)
        return -0.0 if bool((dist <= self.task.goal_tol).all()) else -1.0

    def _observe(self) -> tuple[ObsDict, int]:
        world = self._require_world()
        task = self.task
        p = task.n_parts
        rows = world._state_rows()
        theta = rows[0][0]
        if self._exact:
            xy = [v for row in rows for v in (row[1], row[2])]  # robot, then the parts
        else:
            rng = self._meas_rng
            if task.noise_model == "outliers":  # its other draws interleave: drawn per step
                z_list: list[float] = rng.standard_normal(3 + 2 * p).tolist()
            else:
                z_list = self._draw("sensor")
            # noise = L @ z: [robot x, y, θ, part 0 x, y, ...]. For a diagonal L every
            # product off the diagonal is a zero, and any sum of one nonzero value and zeros
            # is that value: BLAS's dot product of row i is L_ii z_i, Python's product. A
            # zero product's sign would be the BLAS's: then L @ z itself.
            diag = self._noise_diag
            if diag is not None:
                noise = list(map(operator.mul, diag, z_list))  # the same length, 3 + 2p
                if 0.0 in noise:
                    noise = (self._noise_L @ np.array(z_list)).tolist()
            else:
                noise = (self._noise_L @ np.array(z_list)).tolist()
            xy = [rows[r][c] + noise[i] for r, c, i in self._xy_map]
            theta += noise[2]
            if task.noise_model == "outliers":
                hit = rng.random(1 + p) < task.outlier_prob
                uni = rng.uniform(self._lo, self._hi, size=(1 + p, 2))
                uth = rng.uniform(-math.pi, math.pi)
                if hit[0]:
                    theta = float(uth)
                hits = hit.tolist()
                u = uni.ravel().tolist()
                xy = [u[i] if hits[i >> 1] else v for i, v in enumerate(xy)]
        theta = wrap_angle_scalar(theta)
        fast = self._clip(xy) if self._clip_py else None
        if fast is None:  # numpy's clip, on the (1 + p, 2) readings
            arr = np.array(xy).reshape(1 + p, 2)
            out = np.minimum(np.maximum(arr, self._lo), self._hi)
            saturated = int(np.count_nonzero(out != arr))
            clipped: list[float] = out.reshape(-1).tolist()
        else:
            clipped, saturated = fast
        held = world.held
        vec = np.array(
            [
                clipped[0],
                clipped[1],
                theta,
                1.0 if world.gripper_closed else 0.0,
                *self._onehots[p if held is None else held],
                *clipped[2:],
            ],
            dtype=np.float32,
        )
        obs = {
            "observation": vec,
            "achieved_goal": vec[4 + p :].copy(),
            "desired_goal": self._goals_flat.copy(),
        }
        return obs, saturated

    def _clip(self, xy: list[float]) -> tuple[list[float], int] | None:
        """``np.minimum(np.maximum(xy, lo), hi)`` of the flat readings, in Python floats.

        Parameters
        ----------
        xy : (2 + 2p,) list of float
            The readings ``[x, y, x1, y1, ...]``.

        Returns
        -------
        tuple or None
            The clipped readings, a ``(2 + 2p,)`` list of float, and how many of them the
            clip changed; None for a NaN reading (numpy's clip handles it).
        """
        lox, loy = self._lo_xy
        hix, hiy = self._hi_xy
        out = xy.copy()
        saturated = 0
        for i in range(0, len(xy), 2):
            x, y = xy[i], xy[i + 1]
            if not (lox <= x <= hix):
                if x < lox:
                    out[i] = lox
                elif x > hix:
                    out[i] = hix
                else:
                    return None
                saturated += 1
            if not (loy <= y <= hiy):
                if y < loy:
                    out[i + 1] = loy
                elif y > hiy:
                    out[i + 1] = hiy
                else:
                    return None
                saturated += 1
        return out, saturated

    def _info(self, events: StepEvents, success: bool, saturated: int) -> dict[str, Any]:
        """The ``info`` of a step or a reset: the events' own containers, which the world
        builds anew for every step (and ``reset`` for its own), so they are not copied."""
        c = events.contacts
        return {
            "is_success": bool(success),
            "contacts": c,
            "touched": events.touched,
            "grasped": events.grasped,
            "grasp_failed": bool(events.grasp_failed),
            "grasp_touch": int(events.grasp_touch),
            "saturated": saturated,
            "cost": float(c["robot_part"] + c["held_part"] + c["part_part"]),
        }
