"""Particle filters: convergence to the Kalman filter, exact weights, batching, robustness
(issue 3, acceptance 2-4 and the robustness list)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import (
    OptimalParticleEstimator,
    ParticleFilter,
    SIRParticleEstimator,
    kf_predict,
    kf_update,
    make_estimator,
)
from estimators.noise import PoseNoise
from estimators.particle import BootstrapProposal, OptimalGaussianProposal
from parts_env.geometry import wrap_angle
from parts_env.task import make_task


def make_obs(robot, parts, held=None):
    parts = np.asarray(parts, dtype=float)
    p = len(parts)
    onehot = np.zeros(p)
    if held is not None:
        onehot[held] = 1.0
    vec = np.concatenate([robot, [float(held is not None)], onehot, parts.ravel()])
    return {
        "observation": vec.astype(np.float32),
        "achieved_goal": parts.ravel().astype(np.float32),
        "desired_goal": np.zeros(2 * p, np.float32),
    }


def gens(seed, b):
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(b)]


def linear_gaussian_run(proposal, n, seeds, steps=8, noise="medium", seed=0):
    """B = seeds filters on the linear-Gaussian sub-model; returns per-seed mean squared
    deviation of the PF mean from the KF mean, and per-seed resampling counts."""
    task = make_task(1, noise=noise)
    pn = PoseNoise.from_task(task)
    rng = np.random.default_rng(1000 + seed)
    truth = np.tile([10.0, 10.0, 0.2], (seeds, 1))
    sd = np.sqrt(np.diag(pn.meas_cov))
    z = truth + rng.normal(size=(seeds, 3)) * sd
    pf = ParticleFilter(n, pn, proposal=proposal)
    res = pf.reset(z, gens(seed, seeds))
    km, kc = z.copy(), np.broadcast_to(pn.meas_cov, (seeds, 3, 3)).copy()
    dev2 = np.zeros(seeds)
    n_res = np.zeros(seeds)
    for _ in range(steps):
        delta = rng.uniform(-0.3, 0.3, size=(seeds, 3)) * [1, 1, 0.1]
        truth = truth + delta + rng.normal(size=(seeds, 3)) * np.sqrt(np.diag(pn.proc_cov))
        z = truth + rng.normal(size=(seeds, 3)) * sd
        res = pf.step(z, delta)
        km, kc = kf_predict(km, kc, pn.proc_cov, control=delta)
        km, kc = kf_update(km, kc, z, pn.meas_cov, angle_index=2)
        d = res.mean - km
        d[:, 2] = wrap_angle(d[:, 2])
        dev2 += np.sum(d**2, axis=1) / steps
        n_res += res.resampled
    return dev2, n_res


def slope(ns, rms):
    return np.polyfit(np.log(ns), np.log(rms), 1)[0]


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_pf_mean_converges_to_kalman_like_one_over_sqrt_n(proposal):
    ns = [100, 1000, 10000]
    rms = [np.sqrt(linear_gaussian_run(proposal, n, seeds=24)[0].mean()) for n in ns]
    s = slope(ns, rms)
    assert -0.6 <= s <= -0.4, (s, rms)
    assert rms[-1] < 0.05  # ~2.6/sqrt(N) here: SIR error accumulates over the memory


def test_optimal_not_worse_than_bootstrap_within_ci():
    for n in (100, 1000):
        d_opt, r_opt = linear_gaussian_run("optimal", n, seeds=24, seed=5)
        d_boot, r_boot = linear_gaussian_run("bootstrap", n, seeds=24, seed=5)
        for a, b in ((np.sqrt(d_opt), np.sqrt(d_boot)), (r_opt, r_boot)):
            diff = a - b
            half = 1.96 * diff.std(ddof=1) / np.sqrt(len(diff))
            assert diff.mean() - half <= 0.0, (n, diff.mean(), half)


@pytest.mark.slow
@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_pf_convergence_slope_many_seeds(proposal):
    ns = [100, 1000, 10000]
    rms = [np.sqrt(linear_gaussian_run(proposal, n, seeds=100, steps=15)[0].mean()) for n in ns]
    assert -0.6 <= slope(ns, rms) <= -0.4


# ------------------------------------------------------------------ importance weights
def _case(rng, kind):
    task = make_task(1, noise=["low", "medium", "high"][rng.integers(3)], noise_model=kind)
    pn = PoseNoise.from_task(task)
    f = np.array([rng.uniform(0, 20), rng.uniform(0, 20), rng.choice([0.3, 3.05])])
    z = f + rng.normal(size=3) * np.sqrt(np.diag(pn.meas_cov + pn.proc_cov))
    z[2] = wrap_angle(z[2])
    return pn, f, z


def brute_force_evidence(pn, f, z, rng, m=400_000):
    """p(z | x') = E_{x ~ N(f, Σ_η)}[p(z | x)] by plain Monte Carlo."""
    x = f[:, None] + np.linalg.cholesky(pn.proc_cov) @ rng.normal(size=(3, m))
    e = z[:, None] - x
    e[2] = wrap_angle(e[2])
    lik = np.exp(pn.meas_log_lik(e[None]))[0]
    return lik.mean(), lik.std() / np.sqrt(m)


@pytest.mark.parametrize("seed", range(6))
def test_optimal_weight_equals_brute_force_evidence(seed):
    rng = np.random.default_rng(seed)
    pn, f, z = _case(rng, "gaussian")
    prop = OptimalGaussianProposal(pn)
    _, inc, _ = prop.propose(f[None, :, None], z[None], rng.normal(size=(1, 3, 1)))
    ref, se = brute_force_evidence(pn, f, z, rng)
    assert abs(np.exp(inc[0, 0]) - ref) <= 5 * se, (np.exp(inc[0, 0]), ref, se)


@pytest.mark.parametrize("kind", ["student_t", "outliers"])
@pytest.mark.parametrize("proposal", [OptimalGaussianProposal, BootstrapProposal])
@pytest.mark.parametrize("seed", range(3))
def test_exact_importance_weight_under_heavy_tails(kind, proposal, seed):
    """E_q[w] = p(z | x') for the exact weight p(z|x)p(x|x')/q(x|x',z) (and for the outlier
    mixture's optimal weight, which is p(z | x') itself)."""
    rng = np.random.default_rng(100 + seed)
    pn, f, z = _case(rng, kind)
    m = 400_000
    prop = proposal(pn)
    gam = None if prop.gamma_shape is None else rng.standard_gamma(prop.gamma_shape, (1, 3, m))
    _, inc, _ = prop.propose(
        np.tile(f[None, :, None], (1, 1, m)), z[None], rng.normal(size=(1, 3, m)),
        rng.random((1, m)), gam,
    )  # fmt: skip
    w = np.exp(inc[0])
    ref, se_ref = brute_force_evidence(pn, f, z, rng, m)
    se = np.hypot(se_ref, w.std() / np.sqrt(m))
    assert abs(w.mean() - ref) <= 5 * se, (w.mean(), ref, se)


def _brute_force_posterior(pn, f, z, rng, m=1_000_000):
    """Mean and covariance of p(x | x', z) ∝ p(z | x) N(x; f, Σ_η) by self-normalised
    importance sampling from the prior (independent of any proposal code)."""
    x = f[:, None] + np.linalg.cholesky(pn.proc_cov) @ rng.normal(size=(3, m))
    e = z[:, None] - x
    e[2] = wrap_angle(e[2])
    lw = pn.meas_log_lik(e[None])[0]
    w = np.exp(lw - lw.max())
    w /= w.sum()
    mean = x @ w
    d = x - mean[:, None]
    return mean, (d * w) @ d.T, 1.0 / np.sum(w * w)


@pytest.mark.parametrize("where", ["inlier", "between", "outlier"])
def test_outlier_optimal_proposal_samples_the_exact_posterior(where):
    """Under the outlier model the optimal proposal is the posterior p(x | x', z): its
    samples' mean and covariance equal the brute-force posterior's, for a reading close to
    the prediction, one where the two mixture components weigh about the same, and an
    outlier (the samples stay at the prediction, not pulled towards the reading)."""
    task = make_task(1, noise="high", noise_model="outliers")
    pn = PoseNoise.from_task(task)
    prop = OptimalGaussianProposal(pn)
    assert prop.n_uniforms == 1
    f = np.array([12.0, 15.0, 0.4])
    s = np.sqrt(np.diag(pn.proc_cov + pn.meas_cov))
    # "between": the inlier component's evidence equals the outlier's along x
    log_in0 = math.log1p(-pn.outlier_prob) + prop.log_norm
    log_out = math.log(pn.outlier_prob) + pn.outlier_log_density
    q_eq = 2.0 * (log_in0 - log_out)  # Mahalanobis² at which π₁ = 1/2
    shift = {"inlier": 0.5, "between": math.sqrt(q_eq), "outlier": 12.0}[where]
    z = f + np.array([shift * s[0], 0.0, 0.0])
    rng = np.random.default_rng(7)
    m = 400_000
    x, inc, _ = prop.propose(
        np.tile(f[None, :, None], (1, 1, m)), z[None], rng.normal(size=(1, 3, m)),
        rng.random((1, m)),
    )  # fmt: skip
    ref_mean, ref_cov, ess = _brute_force_posterior(pn, f, z, rng)
    assert ess > 20_000
    mean = x[0].mean(axis=1)
    cov = np.cov(x[0])
    se = np.sqrt(np.diag(ref_cov) / min(m, ess))
    assert np.all(np.abs(mean - ref_mean) <= 6 * se + 1e-12), (mean, ref_mean, se)
    np.testing.assert_allclose(cov, ref_cov, rtol=0.03, atol=0.02 * np.max(np.diag(ref_cov)))
    assert np.ptp(inc) == 0.0  # the weight p(z | x') does not depend on the sample
    if where == "outlier":
        np.testing.assert_allclose(mean, f, atol=6 * np.max(se))


@pytest.mark.parametrize("where", ["inlier", "tail", "far"])
def test_student_t_scale_mixture_samples_the_posterior(where):
    """Under Student-t noise the weighted samples of the scale-mixture proposal have the
    brute-force posterior's mean and covariance (self-normalised importance sampling from
    the prior), for a typical reading, one 4 scales off and one 1e4 off (then the cloud
    stays at the prediction: the outlier does not pull it)."""
    task = make_task(1, noise="medium", noise_model="student_t")
    pn = PoseNoise.from_task(task)
    prop = OptimalGaussianProposal(pn)
    assert prop.gamma_shape == 2.0  # (dof + 1) / 2 with dof = 3
    f = np.array([12.0, 15.0, 0.4])
    scale = np.sqrt(np.diag(pn.meas_cov) / 3.0)
    shift = {"inlier": 0.7, "tail": 4.0, "far": 1e4}[where] * scale[0]
    z = f + np.array([shift, -0.5 * scale[1], 0.3 * scale[2]])
    rng = np.random.default_rng(17)
    m = 400_000
    x, inc, _ = prop.propose(
        np.tile(f[None, :, None], (1, 1, m)), z[None], rng.normal(size=(1, 3, m)),
        None, rng.standard_gamma(prop.gamma_shape, (1, 3, m)),
    )  # fmt: skip
    w = np.exp(inc[0] - inc[0].max())
    w /= w.sum()
    ess = 1.0 / np.sum(w * w)
    assert ess > 0.3 * m  # the latent draws are close to their posterior: weights even
    mean = x[0] @ w
    d = x[0] - mean[:, None]
    cov = (d * w) @ d.T
    ref_mean, ref_cov, ref_ess = _brute_force_posterior(pn, f, z, rng)
    se = np.sqrt(np.diag(ref_cov) / min(ess, ref_ess))
    assert np.all(np.abs(mean - ref_mean) <= 6 * se), (mean, ref_mean, se)
    np.testing.assert_allclose(cov, ref_cov, rtol=0.05, atol=0.03 * np.max(np.diag(ref_cov)))
    if where == "far":
        assert abs(mean[0] - f[0]) < 1e-3  # not pulled ~1e4 · Σ_k Σ_ν⁻¹ towards the reading


def test_student_t_outlier_does_not_capture_opt_pf():
    """Issue 13, acceptance 5: opt-pf at medium noise under Student-t, one robot reading
    1e4 off: over the 50 steps after it the estimate is within 3 units of the truth in all
    100 seeds, and the truth inside the estimate's 3σ ellipse in >= 97 % of seed-steps.
    (The Gaussian proposal sent the mean ~800 units away with sd 0.0014.)"""
    from estimators import OptimalParticleEstimator
    from parts_env.env import PartsRearrangeEnv

    inside = total = 0
    worst = 0.0
    for seed in range(100):
        env = PartsRearrangeEnv(n_parts=1, noise="medium", noise_model="student_t")
        obs, _ = env.reset(seed=seed)
        est = OptimalParticleEstimator(n_particles=100)
        est.reset(obs, env.task, rng=np.random.default_rng(seed))
        rng = np.random.default_rng(1000 + seed)
        for k in range(60):
            action = np.concatenate([rng.uniform(-0.5, 0.5, 3), [-1.0]]).astype(np.float32)
            obs, *_ = env.step(action)
            if k == 9:
                obs = {**obs, "observation": obs["observation"].copy()}
                obs["observation"][0] += 1e4  # one reading 1e4 off (beyond the sensor range)
            e = est.step(action, obs)
            if k < 10:
                continue
            err = e.robot_mean[:2] - env.true_state().robot[:2]
            worst = max(worst, float(np.hypot(*err)))
            total += 1
            inside += float(err @ np.linalg.solve(e.robot_cov[:2, :2], err)) <= 9.0
    assert worst < 3.0, worst
    assert inside / total >= 0.97, inside / total


def test_outlier_mixture_proposal_requires_uniforms():
    pn = PoseNoise.from_task(make_task(1, noise="high", noise_model="outliers"))
    prop = OptimalGaussianProposal(pn)
    f = np.zeros((1, 3, 4))
    with pytest.raises(ValueError, match=r"uniforms u of shape \(1, 4\)"):
        prop.propose(f, np.zeros((1, 3)), np.zeros((1, 3, 4)))


def test_optimal_proposal_moments_use_sigma_k():
    pn = PoseNoise.from_task(make_task(1, noise="medium"))
    prop = OptimalGaussianProposal(pn)
    q, r = pn.proc_cov, pn.meas_cov
    sk = np.linalg.inv(np.linalg.inv(q) + np.linalg.inv(r))
    f = np.array([1.0, 2.0, 0.1])
    z = np.array([1.5, 1.0, 0.4])
    x, _, _ = prop.propose(f[None, :, None], z[None], np.zeros((1, 3, 1)))
    m = sk @ (np.linalg.solve(q, f) + np.linalg.solve(r, z))  # docs/MODEL.md §5.3, Σ_k corrected
    np.testing.assert_allclose(x[0, :, 0], m, atol=1e-12)


# ------------------------------------------------------------------ batching
@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
@pytest.mark.parametrize("scheme", ["systematic", "stratified", "residual", "multinomial"])
@pytest.mark.parametrize("kind", ["gaussian", "student_t", "outliers"])
@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_batched_equals_one_by_one_bit_for_bit(proposal, scheme, kind, backend):
    b, n, steps = 5, 64, 12
    task = make_task(1, noise="high", noise_model=kind)
    pn = PoseNoise.from_task(task)
    rng = np.random.default_rng(42)
    z0 = rng.uniform(0, 30, size=(b, 3))
    z0[:, 2] = wrap_angle(z0[:, 2])
    zs = z0 + np.cumsum(rng.normal(size=(steps, b, 3)), axis=0)
    zs[5, 3] += 1e7  # one filter loses track once (recovery path)
    deltas = rng.uniform(-0.5, 0.5, size=(steps, b, 3))
    opts = dict(proposal=proposal, resampler=scheme, threshold=0.9, backend=backend)
    batched = ParticleFilter(n, pn, **opts)
    rb = [batched.reset(z0, gens(3, b))]
    rb += [batched.step(zs[k], deltas[k]) for k in range(steps)]
    for i in range(b):
        single = ParticleFilter(n, pn, **opts)
        gi = [gens(3, b)[i]]
        rs = [single.reset(z0[i : i + 1], gi)]
        rs += [single.step(zs[k, i : i + 1], deltas[k, i : i + 1]) for k in range(steps)]
        for k, (x, y) in enumerate(zip(rb, rs, strict=True)):
            for field in ("mean", "cov", "particles", "weights", "ess", "resampled", "recovered"):
                a, c = getattr(x, field)[i], getattr(y, field)[0]
                assert np.array_equal(a, c), (i, k, field)
        assert np.array_equal(batched.x[i], single.x[0])
    assert sum(r.resampled.sum() for r in rb) > 10
    if kind == "gaussian":
        assert rb[6].recovered[3]


def test_closed_loop_needs_a_bound_map_and_uses_it():
    task = make_task(1, noise="medium")
    pn = PoseNoise.from_task(task)
    pf = ParticleFilter(50, pn, motion="closed-loop")
    pf.reset(np.array([[5.0, 5.0, 0.0]]), gens(0, 1))
    with pytest.raises(RuntimeError, match="bind_closed_loop"):
        pf.step(np.array([[5.0, 5.0, 0.0]]), None)
    delta = np.array([0.3, -0.2, 0.05])
    pf.bind_closed_loop(lambda poses: poses + delta)
    ref = ParticleFilter(50, pn, motion="control-input")
    ref.reset(np.array([[5.0, 5.0, 0.0]]), gens(0, 1))
    a = pf.step(np.array([[5.3, 4.8, 0.0]]), None)
    b = ref.step(np.array([[5.3, 4.8, 0.0]]), delta[None])
    assert np.array_equal(a.mean, b.mean) and np.array_equal(pf.x, ref.x)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_closed_loop_map_output_is_validated(bad):
    pn = PoseNoise.from_task(make_task(1, noise="medium"))
    pf = ParticleFilter(50, pn, motion="closed-loop", backend="numpy")
    pf.reset(np.array([[5.0, 5.0, 0.0]]), gens(0, 1))

    def broken(poses):
        out = poses.copy()
        out[7, 1] = bad
        return out

    for fn in (broken, lambda poses: poses[:10]):
        pf.bind_closed_loop(fn)
        with pytest.raises(ValueError, match="closed-loop map must return finite poses"):
            pf.step(np.array([[5.0, 5.0, 0.0]]), None)


# ------------------------------------------------------------------ robustness
PARTS = [[3.0, 3.0], [20.0, 20.0]]


def run_estimator(est, readings, task=None, action=None):
    task = task or make_task(2, noise="medium")
    action = np.array([0.2, 0.0, 0.0, 0.0]) if action is None else action
    out = [est.reset(make_obs(readings[0], PARTS), task, rng=np.random.default_rng(0))]
    out += [est.step(action, make_obs(r, PARTS)) for r in readings[1:]]
    for e in out:
        e.validate(task.n_parts)
    return out


@pytest.mark.parametrize("cls", [OptimalParticleEstimator, SIRParticleEstimator])
def test_far_observation_recovers_around_it(cls):
    far = [10.0 + 1e6, 10.0, 0.0]  # 10^6 σ at medium noise
    out = run_estimator(cls(100), [[10, 10, 0], [10, 10, 0], far, [10 + 1e6, 10, 0]])
    assert out[2].recovered and not out[1].recovered
    assert abs(out[2].robot_mean[0] - far[0]) < 1.0
    assert np.all(np.isfinite(out[3].robot_cov))


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_all_zero_likelihoods_are_recovered(proposal):
    # (1e160)^2 overflows: every log-likelihood is -inf (a float32 reading cannot do this;
    # the filter's float64 interface can)
    pn = PoseNoise.from_task(make_task(1, noise="medium"))
    pf = ParticleFilter(100, pn, proposal=proposal, recovery_sigma=None)
    pf.reset(np.array([[10.0, 10.0, 0.0]]), gens(0, 1))
    r = pf.step(np.array([[1e160, 10.0, 0.0]]), np.zeros((1, 3)))
    assert r.recovered[0] and np.isfinite(r.mean).all() and np.isfinite(r.weights).all()
    assert np.isfinite(r.cov).all()
    assert r.weights[0] == pytest.approx(np.full(100, 0.01))


def test_far_reading_without_recovery_gives_defined_degenerate_result():
    est = OptimalParticleEstimator(100, recovery_sigma=None)
    out = run_estimator(est, [[10, 10, 0], [10 + 1e6, 10, 0]])
    assert not out[1].recovered and out[1].ess == pytest.approx(1.0) and out[1].resampled


@pytest.mark.parametrize("name", ["opt-pf", "sir-pf"])
def test_single_particle(name):
    est = make_estimator(name, n_particles=1)
    out = run_estimator(est, [[10 + 0.1 * k, 10, 0.01 * k] for k in range(30)])
    assert all(e.ess == 1.0 and not e.resampled for e in out[1:])
    assert np.all(np.diag(out[-1].robot_cov) > 0)


@pytest.mark.parametrize("name", ["raw", "kalman", "opt-pf", "sir-pf"])
def test_nan_observation_raises(name):
    est = make_estimator(name)
    task = make_task(2, noise="medium")
    est.reset(make_obs([10, 10, 0], PARTS), task, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="non-finite"):
        est.step(np.zeros(4), make_obs([np.nan, 10, 0], PARTS))
    with pytest.raises(ValueError, match="finite"):
        est.step(np.array([np.nan, 0, 0, 0]), make_obs([10, 10, 0], PARTS))


@pytest.mark.parametrize("name", ["raw", "kalman", "opt-pf", "sir-pf"])
def test_noise_none_uses_the_variance_floor(name):
    task = make_task(2, noise="none")
    est = make_estimator(name)
    action = np.array([1.0, 0.0, 0.5, 0.0])
    readings = [[10 + 0.6 * k, 10, 0.15 * k] for k in range(10)]
    out = run_estimator(est, readings, task=task, action=action)
    np.testing.assert_allclose(out[-1].robot_mean, readings[-1], atol=1e-3)


def test_parameters_are_validated():
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="n_particles must be a positive int"):
            OptimalParticleEstimator(bad)
    with pytest.raises(ValueError, match="threshold"):
        OptimalParticleEstimator(10, threshold=1.5)
    with pytest.raises(ValueError, match="systematic"):
        OptimalParticleEstimator(10, resampler="sys")
    with pytest.raises(ValueError, match="motion"):
        OptimalParticleEstimator(10, motion="closed_loop")


def test_estimator_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        OptimalParticleEstimator().step(np.zeros(4), make_obs([0, 0, 0], PARTS))


def test_estimate_is_mean_before_resampling():
    est = OptimalParticleEstimator(200, threshold=1.0)  # resample every step
    out = run_estimator(est, [[10, 10, 0], [10.5, 10, 0.1]])
    e = out[1]
    assert e.resampled
    m = e.weights @ e.particles[:, :2]
    np.testing.assert_allclose(e.robot_mean[:2], m, atol=1e-12)
    th = np.arctan2(e.weights @ np.sin(e.particles[:, 2]), e.weights @ np.cos(e.particles[:, 2]))
    assert e.robot_mean[2] == pytest.approx(th, abs=1e-12)


# ------------------------------------------------------------------ track loss (outliers)
def _outlier_filter(**kw):
    task = make_task(1, noise="high", noise_model="outliers")
    pn = PoseNoise.from_task(task)
    return ParticleFilter(200, pn, max_step=task.step_length, **kw), task


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_outlier_model_recovers_from_an_outlier_first_reading(proposal):
    """Started from an outlier, the cloud takes every later (correct) reading for an outlier
    too; after ``lost_after`` agreeing readings it re-initialises around them."""
    pf, task = _outlier_filter(proposal=proposal)
    truth = np.array([6.0, 18.8, -0.1])
    pf.reset(np.array([[22.0, 44.8, 0.26]]), gens(1, 1))  # the outlier (seed 3 of the env)
    rng = np.random.default_rng(0)
    sd = np.sqrt(np.diag(task.meas_cov))
    flags = []
    for _ in range(6):
        z = truth + sd * rng.normal(size=3)
        r = pf.step(z[None], np.zeros((1, 3)))
        flags.append(bool(r.recovered[0]))
    assert flags == [False, False, True, False, False, False]
    assert np.hypot(*(r.mean[0, :2] - truth[:2])) < 3 * sd[0]


def test_outlier_model_does_not_recover_on_outliers():
    """Isolated and paired outliers, and three in a row that disagree with one another, never
    re-initialise a filter that is on track; lost_after=0 disables the rule."""
    pf, task = _outlier_filter()
    off, _ = _outlier_filter(lost_after=0)
    truth = np.array([15.0, 15.0, 0.0])
    pf.reset(truth[None], gens(2, 1))
    off.reset(truth[None], gens(2, 1))
    rng = np.random.default_rng(1)
    sd = np.sqrt(np.diag(task.meas_cov))
    far = [np.array([2.0, 28.0, 1.0]), np.array([28.0, 3.0, -2.0]), np.array([3.0, 3.0, 2.5])]
    seq = ["in", far[0], "in", far[0], far[1], "in", far[0], far[1], far[2], "in", "in"]
    prev = truth
    for item in seq:
        z = truth + sd * rng.normal(size=3) if isinstance(item, str) else item
        r = pf.step(z[None], np.zeros((1, 3)))
        assert not r.recovered[0]
        assert np.hypot(*(r.mean[0, :2] - truth[:2])) < sd[0]
        if not isinstance(item, str):  # an outlier leaves the estimate where it was
            assert np.hypot(*(r.mean[0, :2] - prev[:2])) < 0.1
        prev = r.mean[0]
    # an outlier start with lost_after=0: never recovers (the rule is what recovers)
    off.reset(np.array([[22.0, 44.8, 0.26]]), gens(2, 1))
    for _ in range(8):
        r = off.step((truth + sd * rng.normal(size=3))[None], np.zeros((1, 3)))
        assert not r.recovered[0]
    assert np.hypot(*(r.mean[0, :2] - truth[:2])) > 10


def test_lost_after_is_validated():
    task = make_task(1, noise="high", noise_model="outliers")
    pn = PoseNoise.from_task(task)
    with pytest.raises(ValueError, match="lost_after must be >= 0"):
        ParticleFilter(10, pn, lost_after=-1)
    with pytest.raises(TypeError, match="lost_after must be an int"):
        ParticleFilter(10, pn, lost_after=2.5)
    with pytest.raises(ValueError, match="max_step"):
        ParticleFilter(10, pn, max_step=-1.0)


@pytest.mark.parametrize("kind", ["gaussian", "student_t", "outliers"])
@pytest.mark.parametrize("n", [1, 50])
def test_absurd_readings_give_finite_estimates_without_warnings(kind, n):
    """Readings 1e7 and 1e300 away under every noise model: finite estimates, no overflow
    warnings (they are expected and handled: a zero likelihood, an outlier)."""
    import warnings

    task = make_task(1, noise="medium", noise_model=kind)
    pf = ParticleFilter(n, PoseNoise.from_task(task), max_step=task.step_length)
    pf.reset(np.array([[10.0, 10.0, 0.0]]), gens(0, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for z in ([10, 10, 0], [1e7, 10, 0], [10, 10, 0], [1e300, 1e300, 0], [10.2, 10, 0]):
            r = pf.step(np.array([z], float), np.zeros((1, 3)))
            assert np.isfinite(r.mean).all() and np.isfinite(r.cov).all()
    assert np.hypot(*(r.mean[0, :2] - [10.2, 10.0])) < 5.0
