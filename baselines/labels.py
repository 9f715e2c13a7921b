"""Board labels of methods: a policy fed by an estimator, ``policy(estimator[, options])``.

The label names a method on the board and in a trained model's sidecar; the harness
(:class:`leaderboard.records.MethodSpec`) and the RL trainer use this one definition.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["PARTICLE_FILTERS", "method_label"]

#: Estimator keyword arguments whose *value* is shown bare in a label (the motion model).
_BARE_OPTIONS: tuple[str, ...] = ("motion", "motion_model")


def _short(spec: str) -> str:
    """Display name of a policy/estimator spec: built-in name, ``Class`` or file stem."""
    if ":" in spec:
        return spec.rpartition(":")[2]
    if "/" in spec or "\\" in spec or spec.endswith(".zip"):
        return Path(spec).stem
    return spec


def _fmt_value(v: Any) -> str:
    if isinstance(v, str):
        return v
    return json.dumps(v, sort_keys=True, separators=(",", ":"))


#: Built-in particle filters: their labels name the motion model (docs/MODEL.md §5.3).
PARTICLE_FILTERS = ("sir-pf", "opt-pf")


def method_label(
    policy: str, estimator: str, estimator_kwargs: Mapping[str, Any] | None = None
) -> str:
    """Board label ``policy(estimator[, options])``.

    The motion model (kwarg ``motion``) is shown by its value; other keyword arguments as
    ``key=value`` in sorted order.

    Examples
    --------
    >>> method_label("nav", "opt-pf", {"motion": "closed-loop"})
    'nav(opt-pf, closed-loop)'
    >>> method_label("nav", "opt-pf", {"motion": "control-input", "n_particles": 1000})
    'nav(opt-pf, control-input, n_particles=1000)'
    >>> method_label("nav", "my_filters/ukf.py:UKF")
    'nav(UKF)'
    >>> method_label("nav", "sir-pf")  # a particle filter's label always names its model
    'nav(sir-pf, control-input)'
    """
    kw = dict(estimator_kwargs or {})
    if estimator in PARTICLE_FILTERS:
        kw.setdefault("motion", "control-input")
    opts = [_fmt_value(kw.pop(k)) for k in _BARE_OPTIONS if k in kw]
    opts += [f"{k}={_fmt_value(kw[k])}" for k in sorted(kw)]
    inner = ", ".join([_short(estimator), *opts])
    return f"{_short(policy)}({inner})"
