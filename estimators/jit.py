"""Lazy numba compilation of the estimators' loop kernels.

A kernel is written as plain Python loops beside its numpy reference; :func:`compiled`
turns it into a numba function on first use, so importing an estimator never imports
numba, and a missing numba falls back to the reference.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

__all__ = ["compiled"]


@functools.cache
def compiled(*fns: Callable[..., Any]) -> tuple[Any, ...] | None:
    """``numba.njit(cache=True)`` of each of ``fns`` (compiled once per process, or loaded
    from numba's disk cache), or None without numba."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a core dependency
        return None
    jit = numba.njit(cache=True)
    return tuple(jit(fn) for fn in fns)
