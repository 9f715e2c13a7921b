"""Measurement-noise models of the robot pose reading, as the filters see them.

``gaussian``: ``z = x + ν``, ``ν ~ N(0, Σ_ν)``. ``student_t``: each axis independently
Student-t with ``task.student_t_dof`` degrees of freedom scaled to the variance on the
diagonal of ``Σ_ν`` (the env's construction; docs/MODEL.md §4.4). ``outliers``: with probability
``task.outlier_prob`` the whole pose reading is replaced by a uniform draw over the sensor
range (position) and the circle (heading), otherwise Gaussian. All covariances are floored
on the diagonal at :data:`estimators.model.VARIANCE_FLOOR`.

Every log-likelihood here is fully normalised (the constants matter in the outlier mixture
and in the brute-force checks of the importance weights).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimators.model import VARIANCE_FLOOR, floored_cov
from parts_env.task import Task

__all__ = ["PoseNoise"]

FloatArray = NDArray[np.float64]
_LOG2PI = math.log(2.0 * math.pi)


def _is_diag(m: NDArray[np.floating]) -> bool:
    return bool(np.all(m == np.diag(np.diag(m))))


@dataclass(frozen=True)
class PoseNoise:
    """Process and measurement noise of the 3-D robot pose, with derived matrices.

    Attributes
    ----------
    proc_cov, meas_cov : (3, 3) ndarray
        Floored ``Σ_η`` and ``Σ_ν``.
    kind : str
        ``"gaussian" | "student_t" | "outliers"``.
    dof : float
        Student-t degrees of freedom.
    outlier_prob : float
    outlier_log_density : float
        ``log`` of the uniform outlier density over the sensor range × circle.
    """

    proc_cov: FloatArray
    meas_cov: FloatArray
    kind: str = "gaussian"
    dof: float = 3.0
    outlier_prob: float = 0.0
    outlier_log_density: float = 0.0

    @classmethod
    def from_task(cls, task: Task) -> PoseNoise:
        """Read the noise of ``task`` (floored covariances)."""
        lo, hi = task.sensor_low, task.sensor_high
        area = float(np.prod(hi - lo)) * 2.0 * math.pi
        return cls(
            proc_cov=floored_cov(task.proc_cov, VARIANCE_FLOOR),
            meas_cov=floored_cov(task.meas_cov, VARIANCE_FLOOR),
            kind=task.noise_model,
            dof=float(task.student_t_dof),
            outlier_prob=float(task.outlier_prob) if task.noise_model == "outliers" else 0.0,
            outlier_log_density=-math.log(area),
        )

    # ------------------------------------------------------------------ derived
    @property
    def outlier_log_terms(self) -> tuple[float, float]:
        """The outlier model's two components of ``log p(z | x')``, ``N`` at zero innovation:
        ``(log((1 − ε) N(0; 0, Σ_η + Σ_ν)), log(ε·u))``; the inlier one falls by ``q/2`` at
        squared Mahalanobis distance ``q``. Defined for ``outlier_prob`` in ``(0, 1)``."""
        s = self.proc_cov + self.meas_cov
        log_norm = -0.5 * (3 * _LOG2PI + np.linalg.slogdet(s)[1])
        return (
            math.log1p(-self.outlier_prob) + log_norm,
            math.log(self.outlier_prob) + self.outlier_log_density,
        )

    @property
    def diagonal(self) -> bool:
        """Both covariances diagonal (the fast path)."""
        return _is_diag(self.proc_cov) and _is_diag(self.meas_cov)

    def meas_log_lik(self, e: FloatArray) -> FloatArray:
        """``log p(z | x)`` for residuals ``e = z − x`` (heading wrapped).

        Parameters
        ----------
        e : (B, 3, N) ndarray

        Returns
        -------
        (B, N) ndarray
        """
        r = self.meas_cov
        if self.kind == "student_t":
            nu = self.dof
            var = np.diag(r)
            scale2 = var * (nu - 2.0) / nu
            const = 3 * (
                math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
            ) - 0.5 * float(np.sum(np.log(scale2)))
            with np.errstate(over="ignore"):  # a reading ~1e154 away: log-likelihood -inf
                t = (
                    np.log1p(e[:, 0] ** 2 / (nu * scale2[0]))
                    + np.log1p(e[:, 1] ** 2 / (nu * scale2[1]))
                    + np.log1p(e[:, 2] ** 2 / (nu * scale2[2]))
                )
            return const - 0.5 * (nu + 1.0) * t
        g = gaussian_log_density(e, r)
        if self.kind == "outliers" and self.outlier_prob > 0:
            return np.logaddexp(
                math.log1p(-self.outlier_prob) + g,
                math.log(self.outlier_prob) + self.outlier_log_density,
            )
        return g


def quad_form(e: FloatArray, precision: NDArray[np.floating]) -> FloatArray:
    """``eᵀ P e`` over axis 1 of ``e`` (B, 3, N) -> (B, N), element-wise (no BLAS)."""
    p = precision
    with np.errstate(over="ignore"):  # a reading ~1e154 away: q = inf, weight 0
        q = p[0, 0] * e[:, 0] * e[:, 0]
        q += p[1, 1] * e[:, 1] * e[:, 1]
        q += p[2, 2] * e[:, 2] * e[:, 2]
        for i, j in ((0, 1), (0, 2), (1, 2)):
            if p[i, j] != 0.0:
                q += 2.0 * p[i, j] * e[:, i] * e[:, j]
    return q


def gaussian_log_density(e: FloatArray, cov: FloatArray) -> FloatArray:
    """``log N(e; 0, cov)`` for ``e`` (B, 3, N) -> (B, N)."""
    prec = np.linalg.inv(cov)
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * quad_form(e, prec) - 0.5 * (3 * _LOG2PI + logdet)


def mat_apply(
    mat: NDArray[np.floating], v: FloatArray, diag: FloatArray | None = None
) -> FloatArray:
    """``mat @ v`` over axis 1 of ``v`` (B, 3, N), element-wise (no BLAS, bit-stable).

    ``diag`` (shape (1, 3, 1)), when given, is ``mat``'s diagonal and ``mat`` is diagonal
    (see :func:`diag_or_none`): one multiply.
    """
    if diag is not None:
        return diag * v
    out = np.zeros_like(v)
    for i in range(3):
        for j in range(3):
            if mat[i, j] != 0.0:
                out[:, i] += mat[i, j] * v[:, j]
    return out


def diag_or_none(mat: NDArray[np.floating]) -> FloatArray | None:
    """``mat``'s diagonal as a ``(1, 3, 1)`` array if ``mat`` is diagonal, else None."""
    if not _is_diag(mat):
        return None
    return np.asarray(np.diag(mat).reshape(1, 3, 1).copy(), dtype=np.float64)
