"""The task model: everything the robot knows a priori and the simulator needs.

One frozen :class:`Task` describes an episode's constants (docs/MODEL.md §1-4, §11):
geometry, radii, goals, control period, speed limits, noise covariances and tolerances.
The environment, the analytic controller, the estimators and the Cramér-Rao bounds all read
the same object; nothing re-derives a constant. What is not known a priori but chosen lives
with its owner: the navigation law's exponents and gains in
:class:`parts_env.law.LawParams` (the controller's), the filters' variance floor in
:data:`estimators.model.VARIANCE_FLOOR`.

A task built by :func:`make_task` has ``goals=None``; the environment fills in the goals of
each episode at ``reset`` (``env.unwrapped.task``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DIFFICULTY_LEVELS",
    "MOVED_FIELDS",
    "NOISE_LEVELS",
    "NOISE_MODELS",
    "PROCESS_VARIANCE",
    "Task",
    "make_task",
    "parse_difficulty",
    "parse_noise",
    "resolve_difficulty",
    "resolve_noise",
    "unknown_fields_error",
]

#: Measurement position variance per named noise level (seed §5; "değişinti" = variance).
NOISE_LEVELS: dict[str, float] = {"none": 0.0, "low": 0.2, "medium": 1.0, "high": 5.0}
#: Process (actuation) variance per axis per control step for every level but ``none``.
PROCESS_VARIANCE: float = 0.06
#: Task difficulty (seed §5 formula) per named level.
DIFFICULTY_LEVELS: dict[str, float] = {"easy": 23.0, "medium": 26.0, "hard": 30.0}
#: Measurement noise distributions (docs/MODEL.md §4.4; ``robust-v3``).
NOISE_MODELS: tuple[str, ...] = ("gaussian", "student_t", "outliers")

FloatArray = NDArray[np.float64]

_LAW_NAMES: tuple[str, ...] = (
    "k1", "k2", "k3", "move_gamma_offset", "h_skip_finished", "workspace_boundary",
    "gain", "clearance_fraction", "goal_fraction", "heading_gain",
)  # fmt: skip
#: Former :class:`Task` fields and how to set them now (for the errors that name the move).
MOVED_FIELDS: dict[str, str] = {
    **{
        name: (
            f"a navigation-law parameter, now parts_env.law.LawParams.{name}: pass "
            f"NavigationController(law=LawParams({name}=...)) (a method's policy_kwargs: "
            f'{{"law": {{"{name}": ...}}}}), or the law argument of parts_env.control and '
            f"parts_env.potentials"
        )
        for name in _LAW_NAMES
    },
    "variance_floor": (
        "an estimator constant, now estimators.model.VARIANCE_FLOOR "
        "(PartsTracker(variance_floor=...) for another floor)"
    ),
}


def unknown_fields_error(unknown: list[str], valid: list[str]) -> TypeError:
    """The ``TypeError`` for keyword arguments that are not :class:`Task` fields, saying for
    each one that used to be where it lives now (:data:`MOVED_FIELDS`)."""
    moved = [name for name in unknown if name in MOVED_FIELDS]
    if not moved:
        return TypeError(f"unknown Task field(s) {unknown}; valid fields: {valid}")
    where = "; ".join(f"{name} is {MOVED_FIELDS[name]}" for name in moved)
    others = [name for name in unknown if name not in MOVED_FIELDS]
    also = f"; unknown Task field(s) {others}" if others else ""
    return TypeError(
        f"{moved} are no longer Task fields: {where}{also}. Valid Task fields: {valid}"
    )


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ValueError(message)


def parse_difficulty(text: str) -> str | float | None:
    """A difficulty as given on a command line: a level name, a number, or ``none``/``null``
    (the default for the number of parts); checked later by :func:`resolve_difficulty`."""
    if text.lower() in ("none", "null"):
        return None
    try:
        return float(text)
    except ValueError:
        return text


def parse_noise(text: str) -> str | float:
    """A noise level as given on a command line: a level name or a variance (checked later by
    :func:`resolve_noise`)."""
    try:
        return float(text)
    except ValueError:
        return text


def resolve_noise(noise: str | float) -> float:
    """Map a noise level name (or a variance) to the measurement position variance.

    Parameters
    ----------
    noise : str or float
        ``"none" | "low" | "medium" | "high"`` or a non-negative variance.

    Returns
    -------
    float
        The position variance ``σ²``.
    """
    if isinstance(noise, str):
        if noise not in NOISE_LEVELS:
            raise ValueError(
                f"noise must be one of {sorted(NOISE_LEVELS)} or a variance >= 0, got {noise!r}"
            )
        return NOISE_LEVELS[noise]
    value = float(noise)
    _check(
        math.isfinite(value) and value >= 0.0,
        f"noise variance must be finite and >= 0, got {noise!r}",
    )
    return value


def resolve_difficulty(difficulty: str | float | None, n_parts: int) -> float | None:
    """Map a difficulty name (or value) to the target of the seed's §5 formula.

    ``None`` means ``medium`` for ``n_parts >= 2`` and free goals for ``n_parts == 1``
    (docs/MODEL.md §1.2); an explicit difficulty with one part is an error (it is undefined).
    """
    if difficulty is None:
        return None if n_parts == 1 else DIFFICULTY_LEVELS["medium"]
    if n_parts == 1:
        raise ValueError(
            f"difficulty is undefined for n_parts=1 (it is a mean over part pairs), got "
            f"{difficulty!r}; pass difficulty=None"
        )
    if isinstance(difficulty, str):
        if difficulty not in DIFFICULTY_LEVELS:
            raise ValueError(
                f"difficulty must be one of {sorted(DIFFICULTY_LEVELS)}, a float > 0 or None, "
                f"got {difficulty!r}"
            )
        return DIFFICULTY_LEVELS[difficulty]
    value = float(difficulty)
    _check(
        math.isfinite(value) and value > 0.0,
        f"difficulty must be a finite float > 0, got {difficulty!r}",
    )
    return value


def _frozen(values: Any) -> FloatArray:
    """``values`` as a read-only float array (a derived constant of a :class:`Task`)."""
    arr = np.asarray(values, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Task:
    """Constants of one rearrangement task (docs/MODEL.md §1-4). Units: workspace units, seconds.

    Parameters
    ----------
    n_parts : int
        Number of parts ``p`` (>= 1).
    robot_radius : float
        ``ρ_r``.
    part_radii : tuple of float
        ``ρ_i``, one per part (a single float is broadcast).
    workspace : tuple of float
        ``(xmin, ymin, xmax, ymax)`` of the walled rectangle.
    goals : tuple of (x, y) or None
        Goal centres ``g_i``; ``None`` until an episode draws them.
    difficulty : float or None
        Target of the seed's difficulty formula for the goal generator (None: free goals).
    tau : float
        Control period ``τ`` in seconds.
    max_speed : float
        Planar speed limit (units/s); a full-speed step is ``tau * max_speed``.
    max_turn_rate : float
        Heading rate limit (rad/s).
    meas_var, meas_var_heading : float
        Measurement variance of each position axis and of the heading. The heading default
        is ``meas_var / d̄²`` with ``d̄ = robot_radius + mean(part_radii)`` (docs/MODEL.md §4.4).
    proc_var, proc_var_heading : float
        Actuation (process) variance per axis per control step, and of the heading.
    noise_model : {"gaussian", "student_t", "outliers"}
        Measurement noise distribution; all have the variances above except the outliers,
        which replace a reading with probability ``outlier_prob`` by a uniform draw over the
        sensor range.
    student_t_dof : float
        Degrees of freedom of the Student-t option (> 2 so the variance exists).
    outlier_prob : float
        Outlier probability of the ``outliers`` option.
    sensor_margin : float
        The sensor reads positions in the workspace grown by this margin; beyond it a reading
        saturates (counted in ``info["saturated"]``).
    goal_tol : float
        ``ε_g``: a part is placed when within this distance of its goal.
    grasp_reach : float
        ``δ_g``: the gripper takes a part whose gap is at most this.
    grasp_half_angle : float
        ``α`` in radians: the part's bearing must be within ``±α`` of the heading.

    Notes
    -----
    The navigation law's exponents and gains (``k1``, ``k2``, ``k3``, ``gain`` ...) are
    :class:`parts_env.law.LawParams`, the controller's; the filters' variance floor is
    :data:`estimators.model.VARIANCE_FLOOR` (:data:`MOVED_FIELDS`).
    """

    n_parts: int = 6
    robot_radius: float = 1.0
    part_radii: tuple[float, ...] | float = 1.0
    workspace: tuple[float, float, float, float] = (0.0, 0.0, 30.0, 30.0)
    goals: tuple[tuple[float, float], ...] | None = None
    difficulty: float | None = None
    tau: float = 0.1
    max_speed: float = 6.0
    max_turn_rate: float = 3.0
    meas_var: float = 1.0
    meas_var_heading: float | None = None
    proc_var: float = PROCESS_VARIANCE
    proc_var_heading: float | None = None
    noise_model: Literal["gaussian", "student_t", "outliers"] = "gaussian"
    student_t_dof: float = 3.0
    outlier_prob: float = 0.05
    sensor_margin: float = 25.0
    goal_tol: float = 0.25
    grasp_reach: float = 0.5
    grasp_half_angle: float = math.radians(30.0)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        _check(
            isinstance(self.n_parts, (int, np.integer)) and not isinstance(self.n_parts, bool),
            f"n_parts must be an int >= 1, got {self.n_parts!r}",
        )
        _check(self.n_parts >= 1, f"n_parts must be an int >= 1, got {self.n_parts!r}")
        set_(self, "n_parts", int(self.n_parts))
        self._check_geometry()
        self._check_noise()
        self._check_goals()

    def _check_geometry(self) -> None:
        """Sizes, speeds and the workspace (normalised in place: tuples of floats)."""
        set_ = object.__setattr__
        p = self.n_parts
        _pos = ("robot_radius", "tau", "max_speed", "max_turn_rate", "goal_tol", "grasp_reach")
        for name in _pos:
            v = getattr(self, name)
            _check(
                math.isfinite(float(v)) and float(v) > 0,
                f"{name} must be a finite float > 0, got {v!r}",
            )
        radii = self.part_radii
        if isinstance(radii, (int, float, np.floating, np.integer)):
            radii = (float(radii),) * p
        radii = tuple(float(r) for r in radii)
        _check(len(radii) == p, f"part_radii must have n_parts={p} entries, got {len(radii)}")
        for r in radii:
            _check(math.isfinite(r) and r > 0, f"part_radii must be finite and > 0, got {r!r}")
        set_(self, "part_radii", radii)
        ws = tuple(float(v) for v in self.workspace)
        _check(
            len(ws) == 4 and ws[2] > ws[0] and ws[3] > ws[1],
            f"workspace must be (xmin, ymin, xmax, ymax) with xmax > xmin and ymax > ymin, "
            f"got {self.workspace!r}",
        )
        min_side = min(ws[2] - ws[0], ws[3] - ws[1])
        _check(
            min_side > 2 * (self.robot_radius + max(radii)),
            f"workspace side {min_side} must exceed 2*(robot_radius + max part radius) = "
            f"{2 * (self.robot_radius + max(radii))}",
        )
        set_(self, "workspace", ws)
        _check(
            0 < self.grasp_half_angle <= math.pi,
            f"grasp_half_angle must be in (0, pi] radians, got {self.grasp_half_angle!r}",
        )

    def _check_noise(self) -> None:
        """The noise variances (the heading's default from the position's) and model."""
        set_ = object.__setattr__
        for name in ("meas_var", "proc_var", "meas_var_heading", "proc_var_heading"):
            v = getattr(self, name)
            if v is None:
                continue
            _check(
                math.isfinite(float(v)) and float(v) >= 0,
                f"{name} must be a finite variance >= 0, got {v!r}",
            )
        dbar2 = self.contact_distance**2
        if self.meas_var_heading is None:
            set_(self, "meas_var_heading", self.meas_var / dbar2)
        if self.proc_var_heading is None:
            set_(self, "proc_var_heading", self.proc_var / dbar2)
        _check(
            self.noise_model in NOISE_MODELS,
            f"noise_model must be one of {NOISE_MODELS}, got {self.noise_model!r}",
        )
        _check(
            math.isfinite(float(self.student_t_dof)) and self.student_t_dof > 2,
            f"student_t_dof must be a finite float > 2 (finite variance), got "
            f"{self.student_t_dof!r}; for the infinite-dof limit use noise_model='gaussian'",
        )
        _check(
            0.0 <= self.outlier_prob <= 1.0,
            f"outlier_prob must be in [0, 1], got {self.outlier_prob!r}",
        )
        _check(
            math.isfinite(float(self.sensor_margin)) and self.sensor_margin >= 0,
            f"sensor_margin must be a finite float >= 0 (the sensor's range is bounded: "
            f"outliers are drawn uniformly over it), got {self.sensor_margin!r}",
        )

    def _check_goals(self) -> None:
        """The difficulty and the goals (inside the workspace, not overlapping)."""
        set_ = object.__setattr__
        p = self.n_parts
        ws = self.workspace
        radii = self.radii.tolist()  # part_radii, normalised by _check_geometry
        if self.difficulty is not None:
            set_(self, "difficulty", resolve_difficulty(self.difficulty, p))
        if self.goals is not None:
            g = np.asarray(self.goals, dtype=float)
            _check(
                g.shape == (p, 2),
                f"goals must have shape (n_parts, 2) = ({p}, 2), got {g.shape}",
            )
            _check(bool(np.all(np.isfinite(g))), "goals must be finite")
            lo = np.array(ws[:2]) + np.array(radii)[:, None]
            hi = np.array(ws[2:]) - np.array(radii)[:, None]
            inside = np.all((g >= lo) & (g <= hi), axis=1)
            if not np.all(inside):
                i = int(np.flatnonzero(~inside)[0])
                raise ValueError(
                    f"goal {i} at {tuple(g[i])} puts its part outside the workspace {ws}; "
                    f"valid centres are in [{lo[i][0]}, {hi[i][0]}] x [{lo[i][1]}, {hi[i][1]}]"
                )
            for i in range(p):
                for j in range(i + 1, p):
                    dist = float(np.hypot(*(g[i] - g[j])))
                    _check(
                        dist >= radii[i] + radii[j],
                        f"goals {i} and {j} overlap: centre distance {dist:.4g} < "
                        f"{radii[i] + radii[j]:.4g} (sum of radii)",
                    )
            set_(self, "goals", tuple((float(x), float(y)) for x, y in g))

    # ----------------------------------------------------------------- derived constants
    @cached_property
    def radii(self) -> FloatArray:
        """``(p,)`` part radii as an array (read-only)."""
        return _frozen(self.part_radii)

    @property
    def contact_distance(self) -> float:
        """``d̄ = ρ_r + mean ρ_i``: the robot-part contact distance used for heading noise."""
        return float(self.robot_radius + np.mean(self.part_radii))

    @cached_property
    def robot_part_contact(self) -> FloatArray:
        """``(p,)`` contact distances ``c_rj = ρ_r + ρ_j``."""
        return _frozen(self.robot_radius + self.radii)

    @cached_property
    def part_part_contact(self) -> FloatArray:
        """``(p, p)`` contact distances ``c_ij = ρ_i + ρ_j``."""
        return _frozen(self.radii[:, None] + self.radii[None, :])

    @cached_property
    def goals_array(self) -> FloatArray:
        """``(p, 2)`` goals as an array (read-only); raises if the goals are not set."""
        if self.goals is None:
            raise ValueError(
                "this task has no goals yet; they are drawn at env.reset() "
                "(use env.unwrapped.task after reset, or Task(..., goals=...))"
            )
        return _frozen(self.goals)

    @property
    def step_length(self) -> float:
        """Length of a full-speed control step, ``τ · max_speed``."""
        return self.tau * self.max_speed

    @property
    def max_turn(self) -> float:
        """The most the heading turns in one control step (radians), ``τ · max_turn_rate``."""
        return self.tau * self.max_turn_rate

    @cached_property
    def meas_cov(self) -> FloatArray:
        """``(3, 3)`` robot pose measurement covariance ``Σ_ν`` (x, y, θ)."""
        h = float(self.meas_var_heading or 0.0)
        return _frozen(np.diag(np.array([self.meas_var, self.meas_var, h])))

    @cached_property
    def proc_cov(self) -> FloatArray:
        """``(3, 3)`` robot pose process covariance ``Σ_η`` per control step."""
        h = float(self.proc_var_heading or 0.0)
        return _frozen(np.diag(np.array([self.proc_var, self.proc_var, h])))

    @cached_property
    def part_meas_cov(self) -> FloatArray:
        """``(2, 2)`` part position measurement covariance."""
        return _frozen(self.meas_var * np.eye(2))

    @cached_property
    def part_proc_cov(self) -> FloatArray:
        """``(2, 2)`` part process covariance of the filters' static model (seed §3.2)."""
        return _frozen(self.proc_var * np.eye(2))

    @cached_property
    def sensor_low(self) -> FloatArray:
        """``(2,)`` lower corner of the sensor range."""
        return _frozen(np.array(self.workspace[:2]) - self.sensor_margin)

    @cached_property
    def sensor_high(self) -> FloatArray:
        """``(2,)`` upper corner of the sensor range."""
        return _frozen(np.array(self.workspace[2:]) + self.sensor_margin)

    @property
    def noise_free(self) -> bool:
        """True when there is neither measurement nor process noise."""
        return self.meas_var == 0 and self.proc_var == 0

    @cached_property
    def max_episode_steps(self) -> int:
        """The environment's own step limit: ``800 + 500 · p`` control steps."""
        return 800 + 500 * self.n_parts

    # ----------------------------------------------------------------- conversion
    def replace(self, **changes: Any) -> Task:
        """A copy with some fields changed (validated like the constructor)."""
        names = {f.name for f in dataclasses.fields(self) if f.init}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise unknown_fields_error(unknown, sorted(names))
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the init fields (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if not f.init:
                continue
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = [list(x) if isinstance(x, tuple) else x for x in v]
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Task:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(data) - names)
        if unknown:
            raise unknown_fields_error(unknown, sorted(names))
        for key in ("part_radii", "workspace"):
            if isinstance(data.get(key), list):
                data[key] = tuple(data[key])
        if data.get("goals") is not None:
            data["goals"] = tuple(tuple(g) for g in data["goals"])
        return cls(**data)


def make_task(
    n_parts: int = 6,
    *,
    noise: str | float = "medium",
    difficulty: str | float | None = None,
    **overrides: Any,
) -> Task:
    """Build a :class:`Task` from the paper's named levels (docs/MODEL.md §4.4, §1.2).

    Parameters
    ----------
    n_parts : int
        Number of parts.
    noise : str or float
        ``"none"`` (no measurement and no process noise), ``"low"`` (σ² = 0.2),
        ``"medium"`` (1.0), ``"high"`` (5.0), or a measurement variance; every level but
        ``none`` has process variance 0.06 per axis per step.
    difficulty : str, float or None
        ``"easy"`` (23), ``"medium"`` (26), ``"hard"`` (30), a float, or ``None``
        (medium for ``n_parts >= 2``, free goals for one part).
    **overrides
        Any other :class:`Task` field.

    Examples
    --------
    >>> task = make_task(3, noise="high", difficulty="hard")
    >>> task.meas_var, task.proc_var, task.difficulty, task.goal_tol
    (5.0, 0.06, 30.0, 0.25)
    """
    meas_var = resolve_noise(noise)
    if isinstance(noise, str) and noise == "none":
        overrides.setdefault("proc_var", 0.0)
    for key in ("meas_var", "difficulty", "n_parts"):
        if key in overrides:
            raise TypeError(f"pass {key} as make_task's own argument, not as an override")
    names = {f.name for f in dataclasses.fields(Task) if f.init}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise unknown_fields_error(unknown, sorted(names))
    return Task(
        n_parts=n_parts,
        meas_var=meas_var,
        difficulty=resolve_difficulty(difficulty, n_parts),
        **overrides,
    )
