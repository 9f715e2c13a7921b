"""NEES and its χ² intervals (leaderboard.consistency), against scipy and against filters
whose covariances are known to be right, too small or too large."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit

from baselines.nav import NavigationController
from estimators.base import make_estimator
from leaderboard.consistency import chi2_cdf, chi2_interval, chi2_ppf, nees, nees_metrics
from leaderboard.episode import run_episode
from leaderboard.evaluate import consistency_metrics, score
from parts_env.env import PartsRearrangeEnv
from parts_env.geometry import wrap_angle

stats = pytest.importorskip("scipy.stats")


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 36, 150, 600])
def test_chi2_cdf_and_ppf_match_scipy(dof: int) -> None:
    for q in (1e-4, 0.025, 0.3, 0.5, 0.975, 0.9999):
        x = stats.chi2.ppf(q, dof)
        assert chi2_cdf(x, dof) == pytest.approx(q, rel=1e-9, abs=1e-12)
        assert chi2_ppf(q, dof) == pytest.approx(x, rel=1e-9)
    lo, hi = chi2_interval(dof, runs=3)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 3 * dof) / (3 * dof), rel=1e-9)
    assert hi == pytest.approx(stats.chi2.ppf(0.975, 3 * dof) / (3 * dof), rel=1e-9)


def test_chi2_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="q must be in"):
        chi2_ppf(1.0, 3)
    with pytest.raises(ValueError, match="dof must be > 0"):
        chi2_cdf(1.0, 0)
    with pytest.raises(ValueError, match="ints >= 1"):
        chi2_interval(2, runs=0)


def test_nees_is_the_quadratic_form_of_the_inverse() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 4, 3, 3))
    cov = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(3)
    err = rng.normal(size=(5, 4, 3))
    want = np.array(
        [[err[i, j] @ np.linalg.inv(cov[i, j]) @ err[i, j] for j in range(4)] for i in range(5)]
    )
    np.testing.assert_allclose(nees(err, cov), want, rtol=1e-10)
    with pytest.raises(ValueError, match="cov must have shape"):
        nees(err, cov[..., :2])


def test_nees_metrics_of_exact_gaussian_samples() -> None:
    """Errors drawn from the covariance the 'filter' reports: mean 1, 95 % inside."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20000, 3, 3))
    cov = a @ np.swapaxes(a, -1, -2) + 0.2 * np.eye(3)
    err = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.normal(size=(20000, 3)))
    m = nees_metrics(err, cov)
    assert m["nees"] == pytest.approx(1.0, abs=0.03)
    assert m["inside"] == pytest.approx(0.95, abs=0.01)
    small = nees_metrics(err, 0.25 * cov)
    assert small["nees"] == pytest.approx(4.0, abs=0.15)
    assert small["inside"] < 0.7
    half = nees_metrics(err, cov, mask=np.arange(20000) % 2 == 0)
    assert half["terms"] == 10000
    assert nees_metrics(err[:0], cov[:0])["nees"] is None


class _Scaled:
    """kalman with its means and its covariances multiplied by ``factor``."""

    def __init__(self, factor: float) -> None:
        self.inner = make_estimator("kalman")
        self.factor = factor

    def _scale(self, est: Any) -> Any:
        return dataclasses.replace(
            est, robot_cov=self.factor * est.robot_cov, parts_cov=self.factor * est.parts_cov
        )

    def reset(self, obs: Any, task: Any, *, rng: np.random.Generator) -> Any:
        return self._scale(self.inner.reset(obs, task, rng=rng))

    def step(self, action: Any, obs: Any) -> Any:
        return self._scale(self.inner.step(action, obs))


def _per_step_nees(factor: float, runs: int = 12, steps: int = 60) -> tuple[float, float]:
    """Bar-Shalom's N-run test on the robot pose: at each contact-free step the NEES averaged
    over the runs; returns (mean over steps of that average / 3, share of steps inside the
    95 % interval of χ²_{3N}/(3N))."""
    eps = np.full((runs, steps + 1), np.nan)
    for r in range(runs):
        env = TimeLimit(PartsRearrangeEnv(n_parts=1, noise="medium"), max_episode_steps=steps)
        res = run_episode(
            env,
            NavigationController(),
            _Scaled(factor),
            seed=100 + r,
            estimator_rng=np.random.default_rng(r),
        )
        assert res.estimates is not None and res.robot_covs is not None
        err = res.estimates - res.robot
        err[:, 2] = wrap_angle(err[:, 2])
        e = nees(err, res.robot_covs)
        contact = np.zeros(res.steps + 1, dtype=bool)
        for k, info in enumerate(res.infos, start=1):
            c = info["contacts"]
            contact[k] = bool(c["robot_part"] or c["held_part"] or c["wall"] or info["touched"])
        free = ~(contact | np.roll(contact, 1))
        e[~free] = np.nan
        eps[r, : len(e)] = e
        env.close()
    means, inside = [], []
    for k in range(1, steps + 1):
        col = eps[:, k][np.isfinite(eps[:, k])]
        if len(col) < runs // 2:
            continue
        lo, hi = chi2_interval(3, runs=len(col))
        m = float(np.mean(col)) / 3.0
        means.append(m)
        inside.append(lo <= m <= hi)
    return float(np.mean(means)), float(np.mean(inside))


def test_kalman_is_consistent_and_scaled_covariances_are_caught() -> None:
    """The acceptance check of the consistency score: kalman's robot NEES lies inside its χ²
    interval on contact-free Gaussian steps; the same means with covariances × 0.25
    (overconfident) or × 4 (underconfident) lie outside it."""
    mean, inside = _per_step_nees(1.0)
    assert 0.85 <= mean <= 1.15
    assert inside >= 0.85
    mean, inside = _per_step_nees(0.25)
    assert mean > 3.0 and inside < 0.1
    mean, inside = _per_step_nees(4.0)
    assert mean < 0.35 and inside < 0.1


def _kalman_episode(noise: str, steps: int) -> tuple[Any, Any]:
    env = PartsRearrangeEnv(n_parts=2, noise=noise)
    res = run_episode(
        TimeLimit(env, max_episode_steps=steps),
        NavigationController(),
        make_estimator("kalman"),
        seed=3,
        estimator_rng=np.random.default_rng(0),
    )
    return res, env.task


def test_records_carry_nees_except_for_the_oracle_and_noise_free() -> None:
    res, task = _kalman_episode("low", 40)
    m = score(res, task, {})
    keys = ("nees_robot", "nees_robot_inside", "nees_parts", "nees_parts_inside")
    for key in keys:
        assert isinstance(m[key], float) and m[key] >= 0
        assert f"{key}_free" in m
    assert set(consistency_metrics(res)) == set(keys)
    assert not any(k.startswith("nees") for k in score(res, task, {}, consistency=False))
    res, task = _kalman_episode("none", 10)
    assert not any(k.startswith("nees") for k in score(res, task, {}))
