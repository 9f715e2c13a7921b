"""Small geometry helpers shared by the simulator, the potentials and the filters."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["heading_normal", "heading_vector", "wrap_angle"]


def wrap_angle(theta: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to the half-open interval (-π, π].

    Parameters
    ----------
    theta : array_like
        Angles in radians, any shape.

    Returns
    -------
    ndarray
        Same shape, wrapped.

    Examples
    --------
    >>> float(wrap_angle(np.pi)), float(wrap_angle(-np.pi)), float(wrap_angle(3 * np.pi / 2))
    (3.141592653589793, 3.141592653589793, -1.5707963267948966)
    """
    t = np.asarray(theta, dtype=float)
    out = np.pi - np.mod(np.pi - t, 2.0 * np.pi)
    return np.asarray(out)


def heading_vector(theta: ArrayLike) -> NDArray[np.float64]:
    """``u(θ) = (cos θ, sin θ)``; shape ``theta.shape + (2,)``."""
    t = np.asarray(theta, dtype=float)
    return np.stack([np.cos(t), np.sin(t)], axis=-1)


def heading_normal(theta: ArrayLike) -> NDArray[np.float64]:
    """``u'(θ) = (-sin θ, cos θ)``; shape ``theta.shape + (2,)``."""
    t = np.asarray(theta, dtype=float)
    return np.stack([-np.sin(t), np.cos(t)], axis=-1)
