"""The compiled (numba) backend against the pure-numpy reference (issue 3, acceptance 5):
same draws, agreement to 1e-12, bit-for-bit batching, buffer reuse that never overwrites
what a caller holds, and the numerics the kernels rely on."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import (
    OptimalParticleEstimator,
    ParticleFilter,
    kf_update,
    make_estimator,
)
from estimators.model import command_displacement
from estimators.noise import PoseNoise
from estimators.particle import BACKENDS, numba_available, resolve_backend
from parts_env.geometry import wrap_angle
from parts_env.task import make_task

needs_numba = pytest.mark.skipif(not numba_available(), reason="numba not installed")
FIELDS = ("mean", "cov", "particles", "weights", "ess", "resampled", "recovered")


def gens(seed, b):
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(b)]


def circ_close(a, b, rtol):
    """``|a − b| ≤ rtol·(1 + |a|)`` per entry, the heading difference taken on the circle."""
    a = np.asarray(a)
    d = a - np.asarray(b)
    d[..., 2] = wrap_angle(d[..., 2])  # a heading of π and one of -π are the same
    return bool(np.all(np.abs(d) <= rtol * (1.0 + np.abs(a))))


def run_filter(backend, *, n, b, steps, proposal, kind="gaussian", scheme="systematic",
               motion="control-input", seed=7, far=True):  # fmt: skip
    task = make_task(1, noise="high", noise_model=kind)
    pn = PoseNoise.from_task(task)
    rng = np.random.default_rng(seed)
    z0 = rng.uniform(5, 25, size=(b, 3))
    z0[:, 2] = wrap_angle(z0[:, 2])
    deltas = rng.uniform(-0.5, 0.5, size=(steps, b, 3))
    zs = z0 + np.cumsum(deltas + 0.3 * rng.normal(size=(steps, b, 3)), axis=0)
    if far:
        zs[steps // 2, b - 1, 0] += 1e7  # one filter loses track (recovery)
    pf = ParticleFilter(n, pn, proposal=proposal, resampler=scheme, threshold=0.9,
                        motion=motion, backend=backend)  # fmt: skip
    if motion == "closed-loop":
        step_d = deltas.copy()
        pf.bind_closed_loop([lambda p, i=i: p + step_d[k_[0], i] for i in range(b)])
    k_ = [0]
    out = [pf.reset(z0, gens(seed, b))]
    for k in range(steps):
        k_[0] = k
        out.append(pf.step(zs[k], deltas[k] if motion == "control-input" else None))
    return out, pf


# ------------------------------------------------------------------ backend choice
def test_backend_names_are_validated():
    assert set(BACKENDS) == {"auto", "numpy", "numba"}
    assert resolve_backend("numpy") == "numpy"
    assert resolve_backend("auto") == ("numba" if numba_available() else "numpy")
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend("cython")
    with pytest.raises(ValueError, match="backend must be one of"):
        OptimalParticleEstimator(10, backend="fast")
    est = make_estimator("opt-pf", n_particles=10, backend="numpy")
    assert est.backend == "numpy"


# ------------------------------------------------------------------ agreement
@needs_numba
@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
@pytest.mark.parametrize(
    ("n", "kind", "scheme", "motion"),
    [
        (64, "gaussian", "systematic", "control-input"),
        (64, "gaussian", "stratified", "control-input"),
        (64, "gaussian", "systematic", "closed-loop"),
        (64, "student_t", "systematic", "control-input"),
        (3000, "gaussian", "systematic", "control-input"),  # the unfused large-N path
        (3000, "outliers", "residual", "control-input"),
    ],
)
def test_numba_agrees_with_numpy(proposal, n, kind, scheme, motion):
    steps = 14 if n < 1000 else 6
    kw = dict(n=n, b=3, steps=steps, proposal=proposal, kind=kind, scheme=scheme, motion=motion)
    ref, pf_ref = run_filter("numpy", **kw)
    fast, pf_fast = run_filter("numba", **kw)
    n_res = 0
    for k, (a, c) in enumerate(zip(ref, fast, strict=True)):
        assert np.array_equal(a.resampled, c.resampled), k
        assert np.array_equal(a.recovered, c.recovered), k
        n_res += int(a.resampled.sum())
        assert circ_close(a.mean, c.mean, 1e-12), (k, a.mean - c.mean)
        # residuals x − mean carry ulp(|x|): a reading 1e7 away limits the cross terms
        sig = np.sqrt(np.diagonal(a.cov, axis1=1, axis2=2))
        am = np.abs(a.mean)
        tol = 1e-12 + 1e-14 * (am[:, :, None] * sig[:, None, :] + sig[:, :, None] * am[:, None, :])
        assert np.all(np.abs(c.cov - a.cov) <= tol + 1e-10 * np.abs(a.cov)), k
        np.testing.assert_allclose(c.particles, a.particles, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c.weights, a.weights, rtol=1e-11, atol=1e-15)
        np.testing.assert_allclose(c.ess, a.ess, rtol=1e-11)
    np.testing.assert_allclose(pf_fast.x, pf_ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pf_fast.logw, pf_ref.logw, rtol=1e-12, atol=1e-9)
    assert n_res > 3
    if kind == "gaussian":
        assert any(r.recovered.any() for r in ref)


@needs_numba
@pytest.mark.parametrize(
    "bitgen", [np.random.PCG64, np.random.PCG64DXSM, np.random.Philox, np.random.SFC64,
               np.random.MT19937],
)  # fmt: skip
def test_kernel_draws_are_numpys_draws(bitgen):
    """numba's Generator methods in the kernels draw numpy's values and leave each
    generator in numpy's state (anchor: numpy's own ``standard_normal`` / ``random``);
    200k normals per row reach the ziggurat's tail and wedge branches many times."""
    from estimators import _kernels

    b, n = 3, 70_000
    mine = [np.random.Generator(bitgen(s)) for s in range(b)]
    ref = [np.random.Generator(bitgen(s)) for s in range(b)]
    out = np.empty((b, 3, n))
    gl = _kernels.generator_list(mine)
    _kernels.draw_normals(gl, out)
    u = np.full(b, -1.0)
    _kernels.draw_uniforms(gl, np.array([0, 2]), u)
    for i in range(b):
        assert np.array_equal(out[i], ref[i].standard_normal((3, n))), i
    assert u[0] == ref[0].random() and u[2] == ref[2].random() and u[1] == -1.0
    assert np.abs(out).max() > 4.0  # the tail branch was taken
    for g, h in zip(mine, ref, strict=True):  # states, through numpy, after the kernels
        assert np.array_equal(g.random(8), h.random(8))


@needs_numba
def test_backends_consume_the_generators_identically():
    """After the same steps the filters' generators are in the same state on both backends
    (same seed, same bytes downstream of the filter)."""
    _, a = run_filter("numpy", n=64, b=3, steps=10, proposal="optimal")
    _, c = run_filter("numba", n=64, b=3, steps=10, proposal="optimal")
    for g, h in zip(a.rngs, c.rngs, strict=True):
        assert np.array_equal(g.random(8), h.random(8))


@needs_numba
def test_numba_propose_is_bit_identical_to_numpy():
    """The proposal kernel runs numpy's operations in numpy's order, without fast-math."""
    a, _ = run_filter("numpy", n=50, b=2, steps=1, proposal="optimal", far=False)
    c, _ = run_filter("numba", n=50, b=2, steps=1, proposal="optimal", far=False)
    assert np.array_equal(a[1].particles, c[1].particles)


@needs_numba
@pytest.mark.parametrize("n", [64, 3000])
def test_numba_batched_equals_one_by_one_bit_for_bit(n):
    b, steps = 4, 8
    batched, pfb = run_filter("numba", n=n, b=b, steps=steps, proposal="optimal")
    task = make_task(1, noise="high")
    pn = PoseNoise.from_task(task)
    rng = np.random.default_rng(7)
    z0 = rng.uniform(5, 25, size=(b, 3))
    z0[:, 2] = wrap_angle(z0[:, 2])
    deltas = rng.uniform(-0.5, 0.5, size=(steps, b, 3))
    zs = z0 + np.cumsum(deltas + 0.3 * rng.normal(size=(steps, b, 3)), axis=0)
    zs[steps // 2, b - 1, 0] += 1e7
    for i in range(b):
        pf = ParticleFilter(n, pn, threshold=0.9, backend="numba")
        rs = [pf.reset(z0[i : i + 1], [gens(7, b)[i]])]
        rs += [pf.step(zs[k, i : i + 1], deltas[k, i : i + 1]) for k in range(steps)]
        for k, (x, y) in enumerate(zip(batched, rs, strict=True)):
            for field in FIELDS:
                assert np.array_equal(getattr(x, field)[i], getattr(y, field)[0]), (i, k, field)
        assert np.array_equal(pfb.x[i], pf.x[0])


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_pooled_buffers_never_overwrite_held_results(backend):
    """Large arrays are reused only when nothing outside the filter references them."""
    n = 4000  # 3·N >= the pool's threshold
    task = make_task(1, noise="medium")
    pf = ParticleFilter(n, PoseNoise.from_task(task), threshold=1.0, backend=backend)
    pf.reset(np.array([[10.0, 10.0, 0.0]]), gens(0, 1))
    held, copies = [], []
    for k in range(12):
        r = pf.step(np.array([[10.0 + 0.1 * k, 10.0, 0.0]]), np.array([[0.1, 0.0, 0.0]]))
        if k % 3 == 0:
            held.append(r)
            copies.append((r.particles.copy(), r.weights.copy()))
        view = r.particles[0].T  # a view (as Estimate.particles is) keeps its base alive
        if k == 4:
            kept_view, kept_copy = view, view.copy()
    for r, (p, w) in zip(held, copies, strict=True):
        assert np.array_equal(r.particles, p) and np.array_equal(r.weights, w)
    assert np.array_equal(kept_view, kept_copy)


@needs_numba
def test_estimators_agree_across_backends():
    task = make_task(3, noise="medium")
    rng = np.random.default_rng(0)
    parts = rng.uniform(5, 25, size=(3, 2))
    readings = np.array([10.0, 10.0, 3.0]) + np.cumsum(rng.normal(size=(25, 3)) * 0.3, axis=0)

    def obs(r, held=None):
        onehot = np.zeros(3)
        if held is not None:
            onehot[held] = 1.0
        z = parts + rng.normal(size=(3, 2))
        vec = np.concatenate([r, [float(held is not None)], onehot, z.ravel()])
        return {"observation": vec, "achieved_goal": z.ravel(), "desired_goal": z.ravel()}

    obs_list = [obs(r, held=0 if 8 <= k < 14 else None) for k, r in enumerate(readings)]
    # (the Kalman estimator has no backend: its parts tracker is numpy only)
    outs = []
    for backend in ("numpy", "numba"):
        est = OptimalParticleEstimator(100, backend=backend)
        o = [est.reset(obs_list[0], task, rng=np.random.default_rng(5))]
        a = np.array([0.3, -0.2, 0.1, 0.0])
        o += [est.step(a, ob) for ob in obs_list[1:]]
        outs.append(o)
    for a, c in zip(*outs, strict=True):
        assert circ_close(a.robot_mean, c.robot_mean, 1e-11)
        np.testing.assert_allclose(c.robot_cov, a.robot_cov, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(c.parts_mean, a.parts_mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(c.parts_cov, a.parts_cov, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------ numerics used
def test_whole_circle_series_for_sin_and_cos():
    """The kernels' Taylor series (evaluated as they do) match libm on |δ| ≤ π to 4e-15
    absolute; that is what the circular mean sums."""
    from math import factorial

    sin_c = [(-1.0) ** k / factorial(2 * k + 1) for k in range(14)]
    cos_c = [(-1.0) ** k / factorial(2 * k) for k in range(15)]
    d = np.linspace(-math.pi, math.pi, 200_001)
    u = d * d
    sp = np.full_like(d, sin_c[-1])
    for c in sin_c[-2::-1]:
        sp = c + u * sp
    cp = np.full_like(d, cos_c[-1])
    for c in cos_c[-2::-1]:
        cp = c + u * cp
    assert np.max(np.abs(d * sp - np.sin(d))) < 4e-15
    assert np.max(np.abs(cp - np.cos(d))) < 4e-15
    if numba_available():
        from estimators import _kernels

        assert list(_kernels.SIN_COEFS) == sin_c and list(_kernels.COS_COEFS) == cos_c


@pytest.mark.parametrize("spread", [0.01, 0.5, 2.0, 10.0])
def test_circular_mean_about_a_reference_is_an_identity(spread):
    """atan2(Σw sin θ, Σw cos θ) = ref + atan2(Σw sin δ, Σw cos δ), δ = wrap(θ − ref), for
    any ref and any spread (10 rad: nearly uniform on the circle) — exact, unlike the mean
    of wrapped residuals, which differs from the circular mean by O(spread³)."""
    rng = np.random.default_rng(int(spread * 100))
    th = wrap_angle(3.0 + spread * rng.standard_normal(5000) ** 3)  # skewed-tailed cloud
    w = rng.random(5000)
    w /= w.sum()
    circ = math.atan2(w @ np.sin(th), w @ np.cos(th))
    for ref in (th[np.argmax(w)], th[0], -2.0):
        dl = wrap_angle(th - ref)
        alt = ref + math.atan2(w @ np.sin(dl), w @ np.cos(dl))
        assert abs(wrap_angle(alt - circ)) < 1e-12
    if spread == 0.5:
        ref = th[np.argmax(w)]
        resid_mean = ref + w @ wrap_angle(th - ref)
        assert abs(wrap_angle(resid_mean - circ)) > 1e-4  # a different estimator


def test_kalman_update_equals_the_information_form():
    """``kf_update`` (Joseph form, batched as the parts tracker calls it: ``(p, 2)`` beliefs,
    one or ``p`` reading covariances; and ``H``-less 3-D) against the information form
    ``P⁺ = (P⁻¹ + R⁻¹)⁻¹``, ``x⁺ = P⁺ (P⁻¹ x + R⁻¹ z)``, a different route to the posterior."""
    rng = np.random.default_rng(3)
    for d, p in ((2, 7), (3, 1), (2, 1)):
        a = rng.normal(size=(p, d, d))
        cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(d)
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        mean, z = rng.normal(size=(p, d)), rng.normal(size=(p, d)) * 3
        b = rng.normal(size=(d, d))
        r = b @ b.T + 0.2 * np.eye(d)
        for rr in (r, np.stack([r * (1 + i) for i in range(p)])):
            rb = np.broadcast_to(rr, (p, d, d))
            info = np.linalg.inv(cov) + np.linalg.inv(rb)
            ref_c = np.linalg.inv(info)
            ref_m = np.einsum("nij,nj->ni", ref_c, np.einsum("nij,nj->ni", np.linalg.inv(cov), mean)
                              + np.einsum("nij,nj->ni", np.linalg.inv(rb), z))  # fmt: skip
            m, c = kf_update(mean, cov, z, rr)
            np.testing.assert_allclose(m, ref_m, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(c, ref_c, rtol=1e-9, atol=1e-10)
            assert np.array_equal(c, np.swapaxes(c, -1, -2))


def test_scalar_command_displacement_equals_the_batched_one():
    task = make_task(2)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1.5, 1.5, size=(200, 4))
    batched = command_displacement(acts, task)
    for a, d in zip(acts, batched, strict=True):
        assert np.array_equal(command_displacement(a, task), d)
    with pytest.raises(ValueError, match="finite"):
        command_displacement(np.array([0.0, 0.0, 0.0, np.inf]), task)
