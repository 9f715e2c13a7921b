"""Estimators: the ``Estimate`` record, the ``Estimator`` protocol, raw / kalman / sir-pf /
opt-pf, resampling schemes (docs/MODEL.md §5, §9)."""

from estimators.base import (
    ESTIMATORS,
    Estimate,
    Estimator,
    make_estimator,
    resolve_estimator_class,
    validate_estimate,
)
from estimators.kalman import KalmanEstimator, kf_predict, kf_update
from estimators.particle import (
    OptimalParticleEstimator,
    ParticleEstimator,
    ParticleFilter,
    SIRParticleEstimator,
)
from estimators.raw import RawEstimator
from estimators.resampling import RESAMPLERS, resample

__all__ = [
    "ESTIMATORS",
    "RESAMPLERS",
    "Estimate",
    "Estimator",
    "KalmanEstimator",
    "OptimalParticleEstimator",
    "ParticleEstimator",
    "ParticleFilter",
    "RawEstimator",
    "SIRParticleEstimator",
    "kf_predict",
    "kf_update",
    "make_estimator",
    "resample",
    "resolve_estimator_class",
    "validate_estimate",
]
