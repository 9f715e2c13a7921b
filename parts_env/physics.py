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
* **Gripper** (SPEC.md §2): closing takes the nearest part whose gap ``||r − b_j|| − c_rj`` is at
  most ``task.grasp_reach`` and whose bearing is within ``±task.grasp_half_angle`` of the
  heading, and pins its centre to the robot at the current relative pose (a ``PivotJoint`` at
  the part centre in robot coordinates). Robot and held part share a ``ShapeFilter`` group (they
  never collide) and the held part's floor joints are removed while it is held, so the carried
  compound moves exactly as commanded in free space. Opening releases the part where it is.

Actuation and free-space exactness
----------------------------------
A control step of ``τ`` seconds runs :attr:`PhysicsParams.substeps` equal substeps. The command
``(v, ω)`` plus the actuation noise ``η ~ N(0, Σ_η)`` (drawn per control step by the caller) is
applied as the velocity ``v + η_xy/τ``, ``ω + η_θ/τ`` of the control body. When neither the robot
nor its held part touches anything at the start of the step, the robot's velocity is also *set*
to that value (and the held part's to the consistent rigid velocity ``v + ω × (b − r)``), so no
joint force is needed and the realised displacement is ``τ u + η`` to solver precision (measured
1e-13 units without a held part, 4e-4 units while turning with one at the full rate, against a
full step of 0.6 units). Otherwise the drive joint accelerates the robot towards the command with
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
and was not touching at the end of the previous step (ECOSYSTEM_NOTES §5: it debounces substep
chatter). Kinds: ``robot_part`` (robot vs a non-held part), ``held_part`` (held part vs another
part), ``part_part``, ``wall`` (anything vs a wall). A robot–part contact with part ``j`` that is
still touching when ``j`` is grasped is reported as ``grasp_touch`` (SPEC.md §5: not a
collision; :func:`parts_env.metrics.episode_collisions` subtracts it). A part released while it
touches the robot continues that contact (no new onset).

Substeps and interpenetration
-----------------------------
``collision_slop = 0.005`` (0.5 % of a unit radius). pymunk has no continuous collision
detection, so the overlap at a contact onset is up to the closing speed times the substep;
the worst case is a carried part swung at the full turn rate while the robot drives at full
speed (closing speeds up to ~17 units/s with the actuation noise). Measured worst
end-of-substep overlap with ``python benchmarks/bench_env.py --overlap`` (robot at full speed
plus medium actuation noise pushing a row of parts into a wall, hitting walls, swinging a
carried part into parts and walls, and random actions; 400-1200 control steps per scenario
and seed), in % of a unit radius:

========  =====  =====  =====  =====  =====  =====  =====  =====
substeps  10     20     40     50     60     80     90     100
worst     15.6   8.2    4.2    3.2    2.2    1.93   1.90   1.74
========  =====  =====  =====  =====  =====  =====  =====  =====

(10-40: 1 noise seed; 50-60: 3 seeds; 80-100: 5 seeds; 120 gives 1.25. Without a carried
part the pushing and wall scenarios peak at 1.99 % with 60 substeps.) 80 is the smallest
count under 2 %, but only by 3 % of the bound, which the scenario noise exceeds from seed to
seed (60 and 70 fail, 80 and 90 are within 0.03 of each other), so the default is
**100 substeps per 0.1 s control step (1 ms)**, worst 1.74 %. The fuzz test
(``tests/test_physics.py``) checks the 2 % bound at the end of every control step
over 1000 random configurations and action sequences. A substep costs about 3 µs here
(chipmunk is called directly after the first substep of a step, see :meth:`World.step`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from parts_env.geometry import grasp_candidate
from parts_env.task import Task

try:  # chipmunk's step without pymunk's per-call wrapper (same function pymunk calls)
    from pymunk._chipmunk import lib as _cp_lib

    _cp_step: Callable[[Any, float], None] | None = _cp_lib.cpSpaceStep
except (ImportError, AttributeError):  # pragma: no cover - other pymunk builds
    _cp_step = None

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
        Opening the gripper sets the part down where it is (its velocity zeroed; SPEC of
        the grasp: "opening releases the part where it is"). ``False`` is the round-one
        dynamics of ``PartsRearrange-v0``, where a released part kept the carry's velocity
        and slid up to ``v²/(2 μ g)`` = 0.3 units after a full-speed step.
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
        static = space.static_body

        # walls: thick segments whose inner faces are the workspace sides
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

        # robot and its kinematic control body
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

        # parts with floor friction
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
        pos = self.robot.position
        return np.array([pos.x, pos.y, self.robot.angle])

    def part_positions(self) -> FloatArray:
        """``(p, 2)`` true part centres."""
        return np.array([(b.position.x, b.position.y) for b in self.part_bodies], dtype=float)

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
        """The part the gripper would take now (SPEC.md §2 grasp rule), or None."""
        return grasp_candidate(self.robot_pose(), self.part_positions(), self.task)

    def _grasp(self, j: int) -> None:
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

        tau = self.task.tau
        v = np.asarray(velocity, dtype=float)
        e = np.asarray(eta, dtype=float)
        vx = float(v[0] + e[0] / tau)
        vy = float(v[1] + e[1] / tau)
        w = float(omega + e[2] / tau)
        robot = self.robot
        control = self.control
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

        self._began = set()
        space = self.space
        dt = self.dt
        n = self.params.substeps
        if on_substep is not None:
            for _ in range(n):
                space.step(dt)
                on_substep()
        elif _cp_step is None:
            for _ in range(n):
                space.step(dt)
        else:
            # The first substep goes through pymunk's wrapper (body checks, deferred adds);
            # the rest call chipmunk directly: pymunk's per-call Python bookkeeping costs as
            # much as the C step at this size. Our callbacks never add or remove objects.
            space.step(dt)
            cp_space = space._space
            space._locked = True
            try:
                for _ in range(n - 1):
                    _cp_step(cp_space, dt)
            finally:
                space._locked = False
        return self._collect(grasped, grasp_failed, grasp_touch)

    def _collect(self, grasped: int | None, grasp_failed: bool, grasp_touch: int) -> StepEvents:
        counts = dict.fromkeys(CONTACT_KINDS, 0)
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
