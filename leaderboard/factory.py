"""How a method's estimator or policy is built in this process, from its spec.

One place decides which class a spec names and which keyword arguments it gets: the
method's own, always (so a typo fails loudly), plus the suite defaults the class accepts
(:func:`estimators.base.accepted_keywords`; a default never breaks a class that has no use
for it). :mod:`leaderboard.methods` builds with it, the plug-in servers of
:mod:`leaderboard.isolation` build with it, and :func:`leaderboard.runner.method_kwargs`
records what it passes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from estimators.base import accepted_keywords, make_estimator, resolve_estimator_class
from parts_env.plugins import load_object

__all__ = ["accepted_kwargs", "builder"]


def accepted_kwargs(
    cls: Any, defaults: Mapping[str, Any], explicit: Mapping[str, Any]
) -> dict[str, Any]:
    """Suite defaults the class accepts, plus every explicit (method) keyword."""
    names = accepted_keywords(cls)
    kept = dict(defaults) if names is None else {k: v for k, v in defaults.items() if k in names}
    return {**kept, **explicit}


def builder(
    kind: str, spec: str, kwargs: Mapping[str, Any], defaults: Mapping[str, Any] | None = None
) -> tuple[Callable[[], Any], dict[str, Any]]:
    """The zero-argument factory of a method's ``kind`` (``"estimator"`` or ``"policy"``)
    named by ``spec``, and the keyword arguments it passes.

    Estimators: a built-in name, ``module:Class`` or ``path.py:Class``
    (:func:`estimators.base.make_estimator`). Policies: ``nav`` (the analytic controller), a
    saved SB3 model (``.zip``, loaded with the method's kwargs only), or ``module:Name`` /
    ``path.py:Name`` (a class is called with the kwargs; any other object is the policy).
    Resolving a spec imports it; building happens when the factory is called.

    Raises
    ------
    ValueError
        A spec that names nothing (:func:`estimators.base.resolve_estimator_class`,
        :func:`parts_env.plugins.load_object`).
    """
    explicit, base = dict(kwargs), dict(defaults or {})
    if kind == "estimator":
        cls = resolve_estimator_class(spec)
        used = accepted_kwargs(cls, base, explicit)
        return (lambda: make_estimator(spec, **used)), used
    if kind != "policy":
        raise ValueError(f"kind must be 'estimator' or 'policy', got {kind!r}")
    if spec == "nav":
        from baselines.nav import NavigationController

        used = accepted_kwargs(NavigationController, base, explicit)
        return (lambda: NavigationController(**used)), used
    if spec.endswith(".zip") or ":" not in spec:
        return (lambda: _load_model(spec, explicit)), explicit
    obj = load_object(spec)
    if isinstance(obj, type):
        used = accepted_kwargs(obj, base, explicit)
        return (lambda: obj(**used)), used
    return (lambda: obj), explicit


def _load_model(spec: str, kwargs: dict[str, Any]) -> Any:
    from baselines.rl.policy import load_policy  # the optional rl extra

    return load_policy(spec, **kwargs)
