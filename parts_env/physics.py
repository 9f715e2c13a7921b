"""The pymunk 7 world of one episode: walls, parts, the driven robot, the gripper, contacts.

The world is rebuilt on every ``reset`` (no solver warm-start state leaks between episodes).
Everything is top-down: zero gravity, and the floor is modelled by force-limited joints.

Bodies
------
* **Walls**: four static segments whose inner faces are the sides of ``task.workspace``.
* **Parts**: dynamic disks (mass ``ρ_i²``, i.e. density ``1/π``). Floor friction per part is a
  ``PivotJoint`` to the static body with ``max_bias = 0`` and ``max_force = μ m g`` (Coulomb
  friction on the velocity: a pushed part decelerates at ``μ g`` once released) plus a
  ``GearJoint`` to the static body with a small torque limit (spin friction).
* **Robot**: a dynamic disk (``body.angle`` is the gripper heading ``θ``) dragged by a
  kinematic *control* body through a ``PivotJoint`` (``max_bias = 0``: velocity only, never
  position) with force limit ``drive_force`` and a ``GearJoint`` with torque limit
  ``drive_torque``. The control body moves at the commanded velocity, so the robot follows the
  command in free space, pushes parts with bounded force and stops at walls.
* **Gripper** (docs/MODEL.md §3.1): closing takes the nearest part whose gap
  ``||r − b_j|| − c_rj`` is at most ``task.grasp_reach`` and whose bearing is within
  ``±task.grasp_half_angle`` of the heading, and pins its centre to the robot at the current
  relative pose (a ``PivotJoint`` at the part centre in robot coordinates). Robot and held
  part share a ``ShapeFilter`` group (they never collide) and the held part's floor joints are
  removed while it is held, so the carried compound moves exactly as commanded in free space.
  Opening releases the part where it is.

Actuation and free-space exactness
----------------------------------
A control step of ``τ`` seconds runs :attr:`PhysicsParams.substeps` equal substeps. The command
``(v, ω)`` plus the actuation noise ``η ~ N(0, Σ_η)`` (drawn per control step by the caller) is
applied as the velocity ``v + η_xy/τ``, ``ω + η_θ/τ`` of the control body. When neither the robot
nor its held part touches anything at the start of the step, the robot's velocity is also *set*
to that value (and the held part's to the consistent rigid velocity ``v + ω × (b − r)``), so no
joint force is needed and the realised displacement is ``τ u + η`` to solver precision
(docs/MODEL.md §4.3). Otherwise the drive joint accelerates the robot towards the command with
bounded force while contacts resolve.

How the realised noise differs from the nominal one
--------------------------------------------------
In free space the realised pose increment is exactly ``τ u + η`` with ``η ~ N(0, Σ_η)``. When
the robot pushes or is blocked, the same perturbed velocity is only *requested*: a wall removes
the component of ``τ u + η`` into the wall (the realised noise is truncated, smaller than
nominal along the normal), a pushed part slows the robot (its inertia and floor friction absorb
part of the increment) and tangential contact friction couples the axes; the heading noise is
unaffected unless the held part is jammed. A filter that assumes ``x + τ u + η`` is exact between
contacts and optimistic (too confident) during them.

Contacts
--------
Collision types :data:`ROBOT`, :data:`PART`, :data:`WALL`; ``space.on_collision`` (pymunk 7)
``begin``/``separate`` callbacks keep the set of touching body pairs (all wall segments are one
body). After the substeps of a control step, an *onset* is a pair that began during this step
and was not touching at the end of the previous step (this debounces substep chatter).
Kinds: ``robot_part`` (robot vs a non-held part), ``held_part`` (held part vs another part),
``part_part``, ``wall`` (anything vs a wall). A robot–part contact with part ``j`` that is
still touching when ``j`` is grasped is reported as ``grasp_touch`` (docs/MODEL.md §7.2: not
a collision; :func:`parts_env.metrics.episode_collisions` subtracts it). A part released while
it touches the robot continues that contact (no new onset).

Substeps and interpenetration
-----------------------------
``collision_slop = 0.005`` (0.5 % of a unit radius). pymunk has no continuous collision
detection, so the overlap at a contact onset is up to the closing speed times the substep;
the worst case is a carried part swung at the full turn rate while the robot drives at full
speed. The substep count is chosen so that the worst end-of-substep overlap stays under 2 % of
a radius over the ``python benchmarks/bench_env.py --overlap`` scenarios (pushing a row of
parts into a wall, hitting walls, swinging a carried part into parts and walls, random
actions); the fuzz test (``tests/test_physics.py``) checks the bound at the end of every
control step over random configurations and action sequences. The measured overlaps per
substep count, and why the default is **100 substeps per 0.1 s control step**, are in
docs/MODEL.md §4.3. With ``PhysicsParams(free_flight=False)`` every substep runs in pymunk:
the dynamics of ``PartsRearrange-v1``.

Free flight (``PartsRearrange-v2``)
-----------------------------------
At the start of a step every body's speed over the step is bounded: the robot's by its
command plus noise (and its current speed; in contact it only slows), the held part's by that
plus ``|ω|`` times its arm, a free part's by its current speed (the floor only slows it; no
elasticity, so a pushed part is no faster than its pusher). The step's substep count is the
smallest that keeps the largest closing motion per substep at :data:`SUBSTEP_TRAVEL` (at least
:data:`MIN_SUBSTEPS`, at most ``substeps``). When nothing touches the robot or its held part
and every free part is at rest, a mover cannot touch anything before its gap (less
:data:`FREE_FLIGHT_MARGIN`) over its speed bound has passed: those leading substeps are *free
flight*, advanced in closed form (``r ← r + (τu + η)·t/τ``, the held part turned rigidly about
the robot, written to pymunk in one batched call, :mod:`pymunk.batch`); the rest run in
pymunk. Free space is then exact (``τu + η``, and a carried part's arm constant). The
measured precision, interpenetration and cost are in docs/MODEL.md §4.3.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pymunk
import pymunk.batch
from numpy.typing import ArrayLike, NDArray

from parts_env.geometry import grasp_candidate
from parts_env.task import Task

try:  # chipmunk's step without pymunk's per-call wrapper (same function pymunk calls)
    from pymunk._chipmunk import lib as _cp_lib

    _cp_step: Callable[[Any, float], None] | None = _cp_lib.cpSpaceStep
except (ImportError, AttributeError):  # pragma: no cover - other pymunk builds
    _cp_step = None

try:  # the C calls of pymunk.batch.get/set_space_bodies, without its per-call set-up
    from pymunk._chipmunk import ffi as _cp_ffi
    from pymunk._chipmunk import lib as _cp_batch_lib

    _cp_each_body: Any = _cp_batch_lib.cpSpaceEachBody
    _cp_get_func: Any = _cp_ffi.addressof(_cp_batch_lib, "pmSpaceBodyGetIteratorFuncBatched")
    _cp_set_func: Any = _cp_ffi.addressof(_cp_batch_lib, "pmSpaceBodySetIteratorFuncBatched")
    _cp_get_position: Any = _cp_batch_lib.cpBodyGetPosition
    _cp_set_position: Any = _cp_batch_lib.cpBodySetPosition
    _cp_set_velocity: Any = _cp_batch_lib.cpBodySetVelocity
    _cp_set_angular_velocity: Any = _cp_batch_lib.cpBodySetAngularVelocity
except (ImportError, AttributeError):  # pragma: no cover - other pymunk builds
    _cp_each_body = None

__all__ = [
    "CONTACT_KINDS",
    "PART",
    "ROBOT",
    "WALL",
    "PhysicsParams",
    "StepEvents",
    "World",
    "max_interpenetration",
]

FloatArray = NDArray[np.float64]

#: Collision types.
ROBOT, PART, WALL = 1, 2, 3
#: Gap (workspace units) kept between a mover and everything else at the end of the free
#: flight: the pymunk substeps take over before any contact can begin.
FREE_FLIGHT_MARGIN = 0.02
#: A free part slower than this (units/s, rad/s) counts as at rest for the free flight.
REST_SPEED = 1e-9
#: Largest closing motion per substep (workspace units) when the count is chosen per step:
#: the worst case of the fixed 100 substeps (a carried part swung at the full turn rate,
#: ~17 units/s; 1.74 % of a radius measured) is 0.017 units per substep.
SUBSTEP_TRAVEL = 0.008
#: Fewest substeps of a control step that is not all free flight.
MIN_SUBSTEPS = 10
#: Contact kinds reported per step, in ``info["contacts"]`` order.
CONTACT_KINDS: tuple[str, ...] = ("robot_part", "held_part", "part_part", "wall")
_GRIP_GROUP = 1


@dataclass(frozen=True)
class PhysicsParams:
    """Simulator constants that are not part of the task (the robot does not know them).

    Attributes
    ----------
    substeps : int
        pymunk steps per control step (see the module docstring for the measurement).
    collision_slop : float
        Allowed overlap before contacts push apart (workspace units).
    iterations : int
        Solver iterations per substep.
    floor_deceleration : float
        ``μ g`` of the floor (units/s²): a released part sliding at the full speed 6 units/s
        stops within ``v²/(2 μ g) = 0.3`` units.
    spin_friction : float
        Spin friction torque as a fraction of ``μ m g ρ``.
    drive_force : float
        Force limit of the drive joint per unit robot mass (units/s²).
    drive_torque : float
        Torque limit of the heading joint per unit robot moment (rad/s²).
    contact_friction : float
        Coulomb friction coefficient between bodies (robot, parts, walls).
    wall_thickness : float
        Radius of the wall segments (outside the workspace).
    release_at_rest : bool
        Opening the gripper sets the part down where it is (its velocity zeroed; the grasp
        rule of docs/MODEL.md §3.1: "opening releases the part where it is"). ``False`` is
        the round-one dynamics of ``PartsRearrange-v0``, where a released part kept the
        carry's velocity and slid up to ``v²/(2 μ g)`` = 0.3 units after a full-speed step.
    free_flight : bool
        Advance the leading substeps of a control step in closed form while no contact can
        begin in them (module docstring, "Free flight"); the rest run in pymunk. ``False``
        runs every substep in pymunk (``PartsRearrange-v1`` and ``-v0``).
    """

    substeps: int = 100
    collision_slop: float = 0.005
    iterations: int = 10
    floor_deceleration: float = 60.0
    spin_friction: float = 0.5
    drive_force: float = 2000.0
    drive_torque: float = 2000.0
    contact_friction: float = 0.2
    wall_thickness: float = 2.0
    release_at_rest: bool = True
    free_flight: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an int >= 1, got {self.substeps!r}")
        for name in ("floor_deceleration", "drive_force", "drive_torque", "wall_thickness"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite float > 0, got {v!r}")
        for name in ("collision_slop", "spin_friction", "contact_friction"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite float >= 0, got {v!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be an int >= 1, got {self.iterations!r}")


class StepEvents(NamedTuple):
    """What happened during one control step (no positions: safe to put in ``info``)."""

    contacts: dict[str, int]  #: onsets this step by kind (CONTACT_KINDS)
    touched: list[int]  #: sorted part indices in those onsets
    grasped: int | None  #: the part taken this step
    grasp_failed: bool  #: the gripper closed this step with no part in reach
    grasp_touch: int  #: robot-part contacts that ended in grasping that part (0 or 1)


def _batched_data(fields: Any, buffer: Any) -> Any:
    """The ``pmBatchedData`` that :mod:`pymunk.batch`'s get/set functions build on each call
    (``fields`` of the bodies, ``buffer``'s arrays), built once; None where this pymunk build
    lays it out otherwise (the public calls are used then)."""
    try:
        data = _cp_ffi.new("pmBatchedData *")
        data.fields = fields.value
        data.floatArray = buffer._float_arr
        data.intArray = buffer._int_arr
    except (AttributeError, TypeError):  # pragma: no cover - other pymunk builds
        return None
    return data


#: What :meth:`World._init_batch` sets up: the :mod:`pymunk.batch` buffers and their cffi
#: bindings (not picklable) and the state cache built on them; a pickled world drops them
#: and rebuilds them cold.
_BATCH_ATTRIBUTES = (
    "_batch", "_batch_fields", "_set_fields", "_ids_bytes", "_order", "_robot_row",
    "_control_row", "_row_getter", "_set_rows", "_set_buf", "_set_fresh", "_body_ids",
    "_radii_list", "_workspace", "_state", "_rows", "_native_flat", "_get_data", "_set_data",
)  # fmt: skip


class World:
    """The pymunk world of one episode.

    Parameters
    ----------
    task : Task
        Radii, workspace, ``τ``, grasp rule.
    robot : (3,) array_like
        Initial robot pose ``[x, y, θ]``.
    parts : (p, 2) array_like
        Initial part centres.
    params : PhysicsParams
        Simulator constants.
    """

    def __init__(
        self,
        task: Task,
        robot: ArrayLike,
        parts: ArrayLike,
        params: PhysicsParams | None = None,
    ) -> None:
        self.task = task
        self.params = params = params if params is not None else PhysicsParams()
        p = task.n_parts
        r0 = np.asarray(robot, dtype=float)
        b0 = np.asarray(parts, dtype=float)
        if r0.shape != (3,) or b0.shape != (p, 2):
            raise ValueError(
                f"robot must have shape (3,) and parts ({p}, 2), got {r0.shape} and {b0.shape}"
            )
        self.dt = task.tau / params.substeps
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = params.collision_slop
        space.iterations = params.iterations
        self.space = space
        walls = self._add_walls()
        rshape = self._add_robot(r0)
        self._add_parts(b0, rshape, walls)
        self._init_batch()

        # gripper state
        self.gripper_closed = False
        self.held: int | None = None
        self._grip: pymunk.PivotJoint | None = None

        # contact bookkeeping (body-index pairs (a, b), a < b)
        self._touching: dict[tuple[int, int], int] = {}
        self._began: set[tuple[int, int]] = set()
        self._prev_touching: set[tuple[int, int]] = set()
        self._counted: set[tuple[int, int]] = set()
        for a, b in ((ROBOT, PART), (PART, PART), (ROBOT, WALL), (PART, WALL)):
            space.on_collision(a, b, begin=self._on_begin, separate=self._on_separate)

    def _add_walls(self) -> list[pymunk.Segment]:
        """Four thick static segments whose inner faces are the workspace sides."""
        task, params, space = self.task, self.params, self.space
        static = space.static_body
        xmin, ymin, xmax, ymax = task.workspace
        w = params.wall_thickness
        walls = [
            pymunk.Segment(static, (xmin - 2 * w, ymin - w), (xmax + 2 * w, ymin - w), w),
            pymunk.Segment(static, (xmin - 2 * w, ymax + w), (xmax + 2 * w, ymax + w), w),
            pymunk.Segment(static, (xmin - w, ymin - 2 * w), (xmin - w, ymax + 2 * w), w),
            pymunk.Segment(static, (xmax + w, ymin - 2 * w), (xmax + w, ymax + 2 * w), w),
        ]
        for seg in walls:
            seg.collision_type = WALL
            seg.friction = params.contact_friction
            seg.elasticity = 0.0
        space.add(*walls)
        return walls

    def _add_robot(self, r0: FloatArray) -> pymunk.Circle:
        """The robot disk, dragged by its kinematic control body (force-limited joints)."""
        task, params, space = self.task, self.params, self.space
        rr = task.robot_radius
        robot_mass = rr * rr
        self.control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.control.position = (float(r0[0]), float(r0[1]))
        self.robot = pymunk.Body()
        self.robot.position = (float(r0[0]), float(r0[1]))
        self.robot.angle = float(r0[2])
        rshape = pymunk.Circle(self.robot, rr)
        rshape.mass = robot_mass
        rshape.friction = params.contact_friction
        rshape.elasticity = 0.0
        rshape.collision_type = ROBOT
        rshape.filter = pymunk.ShapeFilter(group=_GRIP_GROUP)
        self.robot_shape = rshape
        drive = pymunk.PivotJoint(self.control, self.robot, (0.0, 0.0), (0.0, 0.0))
        drive.max_bias = 0.0
        drive.max_force = params.drive_force * robot_mass
        turn = pymunk.GearJoint(self.control, self.robot, 0.0, 1.0)
        turn.max_bias = 0.0
        turn.max_force = params.drive_torque * self.robot.moment
        space.add(self.control, self.robot, rshape, drive, turn)
        return rshape

    def _add_parts(
        self, b0: FloatArray, rshape: pymunk.Circle, walls: list[pymunk.Segment]
    ) -> None:
        """The part disks, each held by floor friction (force-limited joints to the static
        body), and the shape -> body-index map of the contact bookkeeping."""
        task, params, space = self.task, self.params, self.space
        static = space.static_body
        p = task.n_parts
        self.part_bodies: list[pymunk.Body] = []
        self.part_shapes: list[pymunk.Circle] = []
        self._floor: list[tuple[pymunk.PivotJoint, pymunk.GearJoint]] = []
        index: dict[Any, int] = {rshape: 0}
        for seg in walls:
            index[seg] = p + 1
        for j in range(p):
            rj = float(task.radii[j])
            m = rj * rj
            body = pymunk.Body()
            body.position = (float(b0[j, 0]), float(b0[j, 1]))
            shape = pymunk.Circle(body, rj)
            shape.mass = m
            shape.friction = params.contact_friction
            shape.elasticity = 0.0
            shape.collision_type = PART
            pivot = pymunk.PivotJoint(static, body, (0.0, 0.0), (0.0, 0.0))
            pivot.max_bias = 0.0
            pivot.max_force = m * params.floor_deceleration
            gear = pymunk.GearJoint(static, body, 0.0, 1.0)
            gear.max_bias = 0.0
            gear.max_force = params.spin_friction * m * params.floor_deceleration * rj
            space.add(body, shape, pivot, gear)
            self.part_bodies.append(body)
            self.part_shapes.append(shape)
            self._floor.append((pivot, gear))
            index[shape] = j + 1
        self._index = index
        self._wall_index = p + 1

    def _init_batch(self) -> None:
        """Buffers of the batched body reads and writes (:mod:`pymunk.batch`)."""
        task = self.task
        # one batched read of every body's state per control step (pymunk.batch): a Python
        # attribute read of a body costs as much as a substep
        self._batch = pymunk.batch.Buffer()
        self._batch_fields = (
            pymunk.batch.BodyFields.BODY_ID
            | pymunk.batch.BodyFields.ANGLE
            | pymunk.batch.BodyFields.POSITION
            | pymunk.batch.BodyFields.VELOCITY
            | pymunk.batch.BodyFields.ANGULAR_VELOCITY
        )
        self._set_fields = (
            pymunk.batch.BodyFields.ANGLE
            | pymunk.batch.BodyFields.POSITION
            | pymunk.batch.BodyFields.VELOCITY
            | pymunk.batch.BodyFields.ANGULAR_VELOCITY
        )
        self._ids_bytes = b""
        self._order = np.zeros(0, dtype=int)
        self._robot_row = 0  # native row of the robot
        self._control_row = 0  # native row of the control body
        self._row_getter: Any = None
        self._set_rows = np.zeros((0, 6))
        self._set_buf = pymunk.batch.Buffer()
        # the set buffer holds the native state (as the last write left it, or as read)
        self._set_fresh = False
        self._body_ids = np.array([self.robot.id] + [b.id for b in self.part_bodies])
        self._radii_list = [float(task.robot_radius)] + [float(r) for r in task.radii]
        self._workspace = task.workspace
        self._state: FloatArray | None = None
        self._rows: list[list[float]] | None = None
        self._native_flat: list[float] = []
        # pymunk.batch's get/set functions set up a pmBatchedData per call: set up once here
        self._set_data: Any = None
        self._get_data: Any = (
            None if _cp_each_body is None else _batched_data(self._batch_fields, self._batch)
        )

    def _bind_set_buffer(self, n_bodies: int) -> None:
        """A fresh ``(n_bodies, 6)`` set buffer (native order) and its pymunk binding."""
        self._set_rows = np.zeros((n_bodies, 6))
        self._set_buf = pymunk.batch.Buffer()
        self._set_buf.set_float_buf(self._set_rows)
        self._set_fresh = False
        self._set_data = (
            None if self._get_data is None else _batched_data(self._set_fields, self._set_buf)
        )

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        """The world without its :mod:`pymunk.batch` buffers (cffi memory, not picklable).

        The pymunk space pickles itself (bodies, shapes, joints and the collision handlers,
        which are this world's bound methods). A world pickled right after a reset steps
        exactly as the original would; one pickled while bodies touch does not (pymunk 7
        does not pickle all of the solver's warm-start state: up to 0.16 units of drift in
        a step at p = 2), so the training checkpoints pickle an env only at its reset and
        replay the actions since (:class:`baselines.rl.checkpoint.ReplayableEnv`).
        """
        state = dict(self.__dict__)
        for name in _BATCH_ATTRIBUTES:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled world; the batch buffers and the state cache are rebuilt cold
        by :meth:`_init_batch` (a copied body gets a new ``id``, so the native order is read
        again on the next read of the state)."""
        self.__dict__.update(state)
        self._init_batch()

    # ------------------------------------------------------------------ callbacks
    def _key(self, arbiter: pymunk.Arbiter) -> tuple[int, int]:
        sa, sb = arbiter.shapes
        ia, ib = self._index[sa], self._index[sb]
        return (ia, ib) if ia < ib else (ib, ia)

    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        key = self._key(arbiter)
        self._touching[key] = self._touching.get(key, 0) + 1
        self._began.add(key)

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        key = self._key(arbiter)
        n = self._touching.get(key, 0) - 1
        if n > 0:
            self._touching[key] = n
        else:
            self._touching.pop(key, None)

    # ------------------------------------------------------------------ state
    def robot_pose(self) -> FloatArray:
        """``(3,)`` true robot pose ``[x, y, θ]`` (θ unwrapped, as integrated)."""
        robot = self._state_rows()[0]
        return np.array([robot[1], robot[2], robot[0]])

    def part_positions(self) -> FloatArray:
        """``(p, 2)`` true part centres."""
        if self._state is None:  # straight from the native rows (a fresh C-ordered array)
            self._state_rows()
            return self._native_view()[self._order[1:], 1:3]
        return self._state[1:, 1:3].copy()

    def body_state(self) -> FloatArray:
        """``(1 + p, 6)`` state of the robot (row 0) and the parts: angle, x, y, vx, vy, ω.

        Read from pymunk in one batched call and cached until the world next changes;
        the returned array is the cache (read-only to callers).
        """
        if self._state is None:
            self._state_rows()  # a fresh read if the world changed
            self._state = self._native_view()[self._order]
        return self._state

    def _native_view(self) -> FloatArray:
        """``(bodies, 6)`` every body's state in native order, as the cache has it: a view
        of the set buffer (last written, or refreshed) or of the last read's buffer."""
        if self._set_fresh:
            return self._set_rows
        if self._get_data is None:
            return np.frombuffer(self._batch.float_buf(), dtype=np.float64).reshape(-1, 6)
        floats = self._batch._float_arr  # unchanged until the next read
        buffer = _cp_ffi.buffer(floats.arr, floats.num * 8)
        return np.frombuffer(buffer, dtype=np.float64).reshape(-1, 6)

    def _state_rows(self) -> list[list[float]]:
        """:meth:`body_state` as Python floats, ``1 + p`` rows of 6 (the cache: read-only).

        Returns
        -------
        list of (6,) list of float
            Row 0 the robot, row ``j + 1`` part ``j``: angle, x, y, vx, vy, ω.
        """
        rows = self._rows
        if rows is None:
            self._read_native()
            rows = self._rows
            assert rows is not None
        return rows

    def _invalidate(self) -> None:
        """The world changed: drop the cached state (the next read goes to pymunk)."""
        self._state = None
        self._rows = None

    def _read_native(self) -> None:
        """Read every body's state (native order) and map it to robot-then-parts rows."""
        buf = self._batch
        data = self._get_data
        if data is None:
            buf.clear()
            pymunk.batch.get_space_bodies(self.space, self._batch_fields, buf)
            ids = bytes(buf.int_buf())
        else:  # pymunk.batch.get_space_bodies' one C call
            ints, floats = buf._int_arr, buf._float_arr
            ints.num = 0
            floats.num = 0
            _cp_each_body(self.space._space, _cp_get_func, data)
            ids = _cp_ffi.buffer(ints.arr, ints.num * _cp_ffi.sizeof("uintptr_t"))[:]
        if ids != self._ids_bytes:
            native = np.frombuffer(ids, dtype=np.uintp)
            where = {int(b): k for k, b in enumerate(native)}
            self._order = np.array([where[int(b)] for b in self._body_ids])
            self._robot_row = int(self._order[0])
            self._control_row = where[int(self.control.id)]
            # each state row's slice of the flat native record (1 + p >= 2 rows: a tuple)
            self._row_getter = operator.itemgetter(
                *[slice(6 * int(k), 6 * int(k) + 6) for k in self._order]
            )
            self._ids_bytes = ids
            self._bind_set_buffer(len(native))
        if data is None:
            flat = np.frombuffer(buf.float_buf(), dtype=np.float64).tolist()
        else:
            flat = _cp_ffi.unpack(buf._float_arr.arr, buf._float_arr.num)
        self._native_flat = flat
        self._rows = list(self._row_getter(flat))
        self._state = None
        self._set_fresh = False

    def _refresh_set_buffer(self) -> None:
        """Copy the last read into the set buffer (native order), unless it holds it already."""
        if self._set_fresh:
            return
        if self._get_data is None:
            self._set_rows.reshape(-1)[:] = self._native_flat
        else:
            floats = self._batch._float_arr
            _cp_ffi.memmove(self._set_rows, floats.arr, floats.num * 8)
        self._set_fresh = True

    def _write_native(self) -> None:
        """Write the set buffer to every body (pymunk.batch.set_space_bodies)."""
        data = self._set_data
        if data is None:
            pymunk.batch.set_space_bodies(self.space, self._set_fields, self._set_buf)
            return
        floats = self._set_buf._float_arr
        num = floats.num
        floats.num = 0
        _cp_each_body(self.space._space, _cp_set_func, data)
        floats.num = num

    def _fly(self, vx: float, vy: float, w: float, t: float) -> None:
        """Free flight for ``t`` seconds, written to pymunk in one batched call: the robot
        (and the control body) moves by ``(vx, vy) t`` and turns by ``w t``; the held part
        turns rigidly with it; nothing else moves. Requires a fresh :meth:`body_state`."""
        rows = self._state_rows()
        self._refresh_set_buffer()
        buf = self._set_rows  # every body's native row, as pymunk has it now
        ic = self._control_row
        a0, x0, y0 = rows[0][0], rows[0][1], rows[0][2]
        x1, y1 = x0 + vx * t, y0 + vy * t
        robot = [a0 + w * t, x1, y1, vx, vy, w]
        buf[self._robot_row] = robot
        buf[ic] = (float(buf[ic, 0]) + w * t, x1, y1, vx, vy, w)
        new_rows = rows.copy()
        new_rows[0] = robot
        if self.held is not None:
            q = rows[self.held + 1]
            ox, oy = q[1] - x0, q[2] - y0
            c, s = math.cos(w * t), math.sin(w * t)
            rx, ry = c * ox - s * oy, s * ox + c * oy
            part = [q[0] + w * t, x1 + rx, y1 + ry, vx - w * ry, vy + w * rx, w]
            buf[int(self._order[self.held + 1])] = part
            new_rows[self.held + 1] = part
        self._write_native()
        # the cache is what was written (as before: the values, not a read back)
        self._rows = new_rows
        self._state = None

    def _in_contact(self) -> bool:
        """Does the robot or its held part touch anything now?"""
        held = -1 if self.held is None else self.held + 1
        for a, b in self._touching:
            if a == 0:
                if b != held:
                    return True
            elif a == held or b == held:
                return True
        return False

    # ------------------------------------------------------------------ gripper
    def grasp_candidate(self) -> int | None:
        """The part the gripper would take now (docs/MODEL.md §3.1 grasp rule), or None."""
        return grasp_candidate(self.robot_pose(), self.part_positions(), self.task)

    def _grasp(self, j: int) -> None:
        self._invalidate()
        body = self.part_bodies[j]
        anchor = self.robot.world_to_local(body.position)
        grip = pymunk.PivotJoint(self.robot, body, anchor, (0.0, 0.0))
        pivot, gear = self._floor[j]
        self.space.remove(pivot, gear)
        self.part_shapes[j].filter = pymunk.ShapeFilter(group=_GRIP_GROUP)
        self.space.add(grip)
        self._grip = grip
        self.held = j

    def _release(self) -> None:
        self._invalidate()
        j = self.held
        if j is None or self._grip is None:
            return
        self.space.remove(self._grip)
        self._grip = None
        self.part_shapes[j].filter = pymunk.ShapeFilter()
        pivot, gear = self._floor[j]
        self.space.add(pivot, gear)
        if self.params.release_at_rest:
            body = self.part_bodies[j]
            body.velocity = (0.0, 0.0)
            body.angular_velocity = 0.0
        self.held = None
        # a part released while touching the robot continues the grasped contact
        dist = (self.part_bodies[j].position - self.robot.position).length
        if dist <= float(self.task.robot_part_contact[j]) + self.params.collision_slop:
            self._prev_touching.add((0, j + 1))

    # ------------------------------------------------------------------ step
    def step(
        self,
        velocity: ArrayLike,
        omega: float,
        eta: ArrayLike,
        grip: bool,
        on_substep: Callable[[], None] | None = None,
    ) -> StepEvents:
        """Advance one control step.

        Parameters
        ----------
        velocity : (2,) array_like
            Commanded planar velocity ``u`` (units/s), already limited.
        omega : float
            Commanded heading rate (rad/s).
        eta : (3,) array_like
            Actuation noise of this step ``[η_x, η_y, η_θ]`` (a displacement).
        grip : bool
            Gripper command (True: closed).
        on_substep : callable, optional
            Called after every substep (measurements, e.g. of interpenetration).

        Returns
        -------
        StepEvents
        """
        grasped, grasp_failed, grasp_touch = self._apply_grip(grip)
        tau = self.task.tau
        v0, v1 = (float(x) for x in np.asarray(velocity, dtype=float).tolist())
        e0, e1, e2 = (float(x) for x in np.asarray(eta, dtype=float).tolist())
        return self._advance(
            v0 + e0 / tau,
            v1 + e1 / tau,
            float(omega) + e2 / tau,
            (grasped, grasp_failed, grasp_touch),
            on_substep,
        )

    def _advance(
        self,
        vx: float,
        vy: float,
        w: float,
        grip_events: tuple[int | None, bool, int],
        on_substep: Callable[[], None] | None = None,
    ) -> StepEvents:
        """:meth:`step` after the gripper and the input conversion: trusted Python floats.

        Parameters
        ----------
        vx, vy : float
            The perturbed planar velocity ``u + η_xy / τ`` (units/s).
        w : float
            The perturbed heading rate ``ω + η_θ / τ`` (rad/s).
        grip_events : tuple
            :meth:`_apply_grip`'s result of this step: ``(grasped, grasp_failed,
            grasp_touch)``.
        on_substep : callable, optional
            As in :meth:`step`.

        Returns
        -------
        StepEvents
        """
        dt = self.dt
        n = self.params.substeps
        k = 0
        if self.params.free_flight:
            k, n = self._free_substeps(vx, vy, w)
            dt = self.task.tau / n
            if k == n:
                self._fly(vx, vy, w, self.task.tau)
                self._began = set()
                if on_substep is not None:
                    on_substep()
                return self._collect(*grip_events)
        self._drive(vx, vy, w)
        self._invalidate()
        self._began = set()
        if k > 0:
            self._state_rows()
            self._fly(vx, vy, w, k * dt)
            n -= k
            if on_substep is not None:
                on_substep()
        self._run_substeps(n, dt, on_substep)
        self._invalidate()
        return self._collect(*grip_events)

    def _drive(self, vx: float, vy: float, w: float) -> None:
        """Command the control body (at the robot's position) with ``(vx, vy), w``; when the
        robot and its held part touch nothing, set their velocities to it too (rigidly)."""
        robot = self.robot
        control = self.control
        if _cp_each_body is None:  # pragma: no cover - other pymunk builds
            control.position = robot.position
            control.velocity = (vx, vy)
            control.angular_velocity = w
            if not self._in_contact():
                robot.velocity = (vx, vy)
                robot.angular_velocity = w
                if self.held is not None:
                    body = self.part_bodies[self.held]
                    rel = body.position - robot.position
                    body.velocity = (vx - w * rel.y, vy + w * rel.x)
                    body.angular_velocity = w
            return
        # the same chipmunk calls as the Body properties, without their Python wrappers
        rb, cb = robot._body, control._body
        _cp_set_position(cb, _cp_get_position(rb))
        _cp_set_velocity(cb, (vx, vy))
        _cp_set_angular_velocity(cb, w)
        if not self._in_contact():
            _cp_set_velocity(rb, (vx, vy))
            _cp_set_angular_velocity(rb, w)
            if self.held is not None:
                hb = self.part_bodies[self.held]._body
                b, r = _cp_get_position(hb), _cp_get_position(rb)
                rel_x, rel_y = b.x - r.x, b.y - r.y
                _cp_set_velocity(hb, (vx - w * rel_y, vy + w * rel_x))
                _cp_set_angular_velocity(hb, w)

    def _apply_grip(self, grip: bool) -> tuple[int | None, bool, int]:
        """Close (grasp the candidate, if any) or open the gripper at the start of a step.

        Returns the part taken (or None), whether a closing found nothing in reach, and
        whether the part taken was touching the robot (``grasp_touch``, 0 or 1).
        """
        grasped: int | None = None
        grasp_failed = False
        grasp_touch = 0
        if grip and not self.gripper_closed:
            self.gripper_closed = True
            j = self.grasp_candidate()
            if j is None:
                grasp_failed = True
            else:
                key = (0, j + 1)
                if key in self._counted and key in self._touching:
                    grasp_touch = 1
                    self._counted.discard(key)
                self._grasp(j)
                grasped = j
        elif not grip and self.gripper_closed:
            self.gripper_closed = False
            self._release()
        return grasped, grasp_failed, grasp_touch

    def _run_substeps(self, n: int, dt: float, on_substep: Callable[[], None] | None) -> None:
        """``n`` pymunk substeps of ``dt`` (``on_substep`` after each, if given)."""
        space = self.space
        if on_substep is not None:
            for _ in range(n):
                space.step(dt)
                self._invalidate()
                on_substep()
        elif _cp_step is None:
            for _ in range(n):
                space.step(dt)
        else:
            # pymunk's wrapper (body checks, deferred adds and removals, post-step callbacks)
            # only when it has something to do: the first substep of the world; the rest call
            # chipmunk directly: pymunk's per-call Python bookkeeping costs as much as the C
            # step at this size. Our callbacks never add or remove objects.
            if not _space_idle(space):
                space.step(dt)
                n -= 1
            cp_space = space._space
            space._locked = True
            try:
                for _ in range(n):
                    _cp_step(cp_space, dt)
            finally:
                space._locked = False

    def _free_substeps(self, vx: float, vy: float, w: float) -> tuple[int, int]:
        """The substeps of this control step, and how many of them lead in free flight.

        Every body's speed over the step is bounded at its start: the robot's is
        ``sqrt(vx² + vy²)`` while it touches nothing (the drive holds the commanded velocity;
        in contact it only slows), the held part's that plus ``|w|·|o|`` (``o`` its offset
        from the robot), a free part's its current speed (the floor only slows it). The
        substep count keeps the largest closing motion per substep (a mover's speed plus the
        fastest free part's) at :data:`SUBSTEP_TRAVEL` or less, between
        :data:`MIN_SUBSTEPS` and ``params.substeps``, in contact too. When nothing touches
        and every free part is at rest, each mover's gap to every
        other part and to the walls, less :data:`FREE_FLIGHT_MARGIN`, over its speed bound
        is a time in which no contact can begin: the substeps inside it are free flight.
        """
        full = self.params.substeps
        tau = self.task.tau
        held = self.held
        rows = self._state_rows()
        radii = self._radii_list
        hypot, robot = math.hypot, rows[0]
        rx, ry = robot[1], robot[2]
        # in contact the robot's velocity is the last substep's, not the command (below,
        # ``b if b > a else a`` is ``max(a, b)``, ``b if b < a else a`` is ``min(a, b)``)
        speed = hypot(vx, vy)
        s2 = hypot(robot[3], robot[4])
        speed = s2 if s2 > speed else speed
        fastest = speed
        held_row = -1
        if held is not None:
            held_row = held + 1
            q = rows[held_row]
            turn = abs(w)
            t2 = abs(robot[5])
            turn = t2 if t2 > turn else turn
            arm = hypot(q[1] - rx, q[2] - ry)
            held_speed = speed + turn * arm
            fastest = held_speed if held_speed > fastest else fastest
        moving = 0.0  # the fastest free part (closing speeds add)
        resting = True
        free = not self._touching  # the gaps matter only then (and with every part at rest)
        if free:  # each mover's gap: the walls first, then every other part in order
            xmin, ymin, xmax, ymax = self._workspace
            rad0 = radii[0]
            gap0 = min(rx - xmin, xmax - rx, ry - ymin, ymax - ry) - rad0
            if held is not None:
                qx, qy, radh = q[1], q[2], radii[held_row]
                gaph = min(qx - xmin, xmax - qx, qy - ymin, ymax - qy) - radh
        for j in range(1, len(rows)):
            if j == held_row:
                continue
            row = rows[j]
            vj = abs(row[3]) + abs(row[4])
            spin = abs(row[5])
            if vj > REST_SPEED or spin > REST_SPEED:
                resting = False
                m = vj + spin * radii[j]
                moving = m if m > moving else moving
            if free:
                ox, oy, orad = row[1], row[2], radii[j]
                g = hypot(ox - rx, oy - ry) - orad - rad0
                gap0 = g if g < gap0 else gap0
                if held is not None:
                    g = hypot(ox - qx, oy - qy) - orad - radh
                    gaph = g if g < gaph else gaph
        closing = fastest + moving
        n = min(full, max(MIN_SUBSTEPS, math.ceil(closing * tau / SUBSTEP_TRAVEL)))
        if not free or not resting:
            return 0, n
        t_free = math.inf
        if not speed <= 0.0:  # a mover that does not move is skipped
            t = (gap0 - FREE_FLIGHT_MARGIN) / speed
            t_free = t if t < t_free else t_free
        if held is not None and not held_speed <= 0.0:
            t = (gaph - FREE_FLIGHT_MARGIN) / held_speed
            t_free = t if t < t_free else t_free
        if t_free == math.inf:
            return n, n
        if t_free <= 0.0:
            return 0, n
        return min(n, int(t_free * n / tau)), n

    def _collect(self, grasped: int | None, grasp_failed: bool, grasp_touch: int) -> StepEvents:
        counts = dict.fromkeys(CONTACT_KINDS, 0)
        if not (self._began or self._touching or self._prev_touching or self._counted):
            return StepEvents(counts, [], grasped, grasp_failed, grasp_touch)  # nothing touches
        touched: set[int] = set()
        wall = self._wall_index
        held = -1 if self.held is None else self.held + 1
        prev = self._prev_touching
        for key in self._began:
            if key in prev:
                continue
            a, b = key
            if b == wall:
                counts["wall"] += 1
                if a > 0:
                    touched.add(a - 1)
                continue
            if a == 0:
                counts["robot_part"] += 1
                touched.add(b - 1)
                self._counted.add(key)
            else:
                counts["held_part" if held in key else "part_part"] += 1
                touched.add(a - 1)
                touched.add(b - 1)
        now = set(self._touching)
        self._counted &= now
        self._prev_touching = now
        return StepEvents(counts, sorted(touched), grasped, grasp_failed, grasp_touch)


def _space_idle(space: pymunk.Space) -> bool:
    """Would :meth:`pymunk.Space.step` do nothing but chipmunk's step? (No body to check,
    nothing deferred, no post-step callback, not threaded; False when unsure.)"""
    try:
        return not (
            space.threaded
            or space._bodies_to_check
            or space._add_later
            or space._remove_later
            or space._post_step_callbacks
            or space._removed_shapes
        )
    except AttributeError:  # pragma: no cover - other pymunk builds
        return False


def max_interpenetration(world: World) -> float:
    """Largest overlap (workspace units) among all colliding pairs, walls included.

    The robot and its held part never collide (they share a filter group) and are skipped.
    """
    task = world.task
    r = world.robot_pose()[:2]
    b = world.part_positions()
    rad = task.radii
    xmin, ymin, xmax, ymax = task.workspace
    centres = np.vstack([r[None, :], b])
    radii = np.concatenate([[task.robot_radius], rad])
    wall = np.max(
        np.stack(
            [
                radii - (centres[:, 0] - xmin),
                radii - (xmax - centres[:, 0]),
                radii - (centres[:, 1] - ymin),
                radii - (ymax - centres[:, 1]),
            ]
        )
    )
    diff = centres[:, None, :] - centres[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    over = radii[:, None] + radii[None, :] - dist
    np.fill_diagonal(over, -np.inf)
    if world.held is not None:
        h = world.held + 1
        over[0, h] = over[h, 0] = -np.inf
    return float(max(wall, over.max(initial=-np.inf), 0.0))
