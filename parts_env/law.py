"""The navigation law's parameters: potential exponents, the potentials' options and the gains.

:class:`LawParams` is the controller's own (docs/MODEL.md §2.5-2.6): the robot knows the
:class:`~parts_env.task.Task` a priori, while these are choices of the analytic controller,
which may change them during an episode (the escape rule of ``baselines.nav`` doubles
``k2, k3`` of a part after a stall). :mod:`parts_env.potentials` and
:mod:`parts_env.control` take one beside the task.

``k2`` and ``k3`` default to ``p + 1`` and ``2(p - 1) + 1`` for ``p`` parts; ``None`` means
"the default for ``p``" until :meth:`LawParams.resolved` (or :meth:`LawParams.for_task`)
fills them in and checks them against ``p``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from parts_env.task import Task, _check

__all__ = ["LAW_FIELDS", "LawParams"]


@dataclass(frozen=True)
class LawParams:
    """Parameters of the navigation law (docs/MODEL.md §2.5-2.6, §11).

    Parameters
    ----------
    k1, k2, k3 : float
        Exponents of the global, engage and move potentials (defaults: ``2``, ``p + 1``,
        ``2(p - 1) + 1``; ``None`` for ``k2``/``k3`` means the default for ``p``, filled in by
        :meth:`resolved`). Each must exceed its number of obstacle factors: ``k1 > 0``,
        ``k2 > p``, ``k3 > 2(p - 1)``.
    move_gamma_offset : bool
        Use the literal move ``γ = ||q - g_i||² + C_i`` (True) or the decoupled ``C_i = 0``.
    h_skip_finished : bool
        Take the next-part argmax over unfinished parts only (docs/MODEL.md §2.3).
    workspace_boundary : bool
        Add the four wall gaps of the robot (and of the carried part) as factors of the
        engage and move potentials' ``β`` (Rimon-Koditschek's boundary term for a rectangle;
        not in the seed, which has no walls in its model). Without it the move law can swing
        the robot into a wall and stall there (docs/MODEL.md §2.4; README, "The controller").
    gain : float
        ``κ`` of the control law ``u = sat(-κ ∇ log Φ)`` (units² per step).
    clearance_fraction : float
        The step is at most this fraction of the current clearance, in ``(0, 1]``.
    goal_fraction : float
        In move, the step is at most this fraction of the carried part's distance to its
        goal (the proportional zone that stops the law chattering at the goal), in ``(0, 1]``.
    heading_gain : float
        Proportional gain of the engage heading law (per step).

    Examples
    --------
    >>> from parts_env.task import make_task
    >>> law = LawParams.for_task(make_task(3))
    >>> law.k1, law.k2, law.k3, law.gain
    (2.0, 4.0, 5.0, 5.0)
    >>> LawParams(workspace_boundary=False, gain=0.5).resolved(3).k2  # the seed's law
    4.0
    """

    k1: float = 2.0
    k2: float | None = None
    k3: float | None = None
    move_gamma_offset: bool = False
    h_skip_finished: bool = True
    workspace_boundary: bool = True
    gain: float = 5.0
    clearance_fraction: float = 0.3
    goal_fraction: float = 0.5
    heading_gain: float = 0.5

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("k1", "k2", "k3"):
            v = getattr(self, name)
            if v is None and name != "k1":
                continue
            _check(
                _is_real(v) and math.isfinite(float(v)) and float(v) > 0,
                f"LawParams.{name} must be a finite float > 0 (or None for the default of "
                f"p parts), got {v!r}",
            )
            set_(self, name, float(v))
        for name in ("move_gamma_offset", "h_skip_finished", "workspace_boundary"):
            v = getattr(self, name)
            _check(isinstance(v, (bool, np.bool_)), f"LawParams.{name} must be a bool, got {v!r}")
            set_(self, name, bool(v))
        for name in ("gain", "heading_gain"):
            v = getattr(self, name)
            _check(
                _is_real(v) and v > 0 and math.isfinite(v),
                f"LawParams.{name} must be a finite float > 0, got {v!r}",
            )
            set_(self, name, float(v))
        for name in ("clearance_fraction", "goal_fraction"):
            v = getattr(self, name)
            _check(_is_real(v) and 0 < v <= 1, f"LawParams.{name} must be in (0, 1], got {v!r}")
            set_(self, name, float(v))

    def resolved(self, n_parts: int) -> LawParams:
        """These parameters for ``n_parts`` parts: ``k2``/``k3`` defaults filled in, and every
        exponent checked to exceed its number of obstacle factors (``self`` if nothing changes).

        Raises
        ------
        ValueError
            If ``k2 <= p`` or ``k3 <= 2(p - 1)``.
        """
        p = int(n_parts)
        k2 = float(p + 1) if self.k2 is None else self.k2
        k3 = float(2 * (p - 1) + 1) if self.k3 is None else self.k3
        bounds = (("k1", self.k1, 0.0), ("k2", k2, float(p)), ("k3", k3, float(2 * (p - 1))))
        for name, v, lo in bounds:
            _check(
                math.isfinite(v) and v > lo,
                f"LawParams.{name} must be > {lo:g} for n_parts={p} (more than the number of "
                f"obstacle factors, docs/MODEL.md §2.5), got {v!r}",
            )
        if k2 == self.k2 and k3 == self.k3:
            return self
        return dataclasses.replace(self, k2=k2, k3=k3)

    @classmethod
    def for_task(cls, task: Task, **changes: Any) -> LawParams:
        """The default law (with ``changes``) resolved for ``task.n_parts``."""
        return cls(**changes).resolved(task.n_parts)

    def replace(self, **changes: Any) -> LawParams:
        """A copy with some fields changed (validated like the constructor)."""
        unknown = sorted(set(changes) - set(LAW_FIELDS))
        if unknown:
            raise TypeError(
                f"unknown LawParams field(s) {unknown}; valid fields: {list(LAW_FIELDS)}"
            )
        return dataclasses.replace(self, **changes)

    def check(self, task: Task) -> LawParams:
        """``self`` if it is resolved for ``task`` (``k2``/``k3`` set and in range), else raise
        ``ValueError`` naming the fix."""
        if self.k2 is None or self.k3 is None:
            raise ValueError(
                f"LawParams has k2={self.k2!r}, k3={self.k3!r}: None (the default for p parts) "
                f"must be resolved first; pass LawParams.for_task(task) or "
                f"law.resolved(task.n_parts)"
            )
        p = task.n_parts
        if not (self.k2 > p and self.k3 > 2 * (p - 1)):
            self.resolved(p)  # raises the message naming the exponent
        return self


def _is_real(v: Any) -> bool:
    """A real number that is not a bool."""
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


#: The field names of :class:`LawParams` (the navigation law's parameters).
LAW_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(LawParams))
