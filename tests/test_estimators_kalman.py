"""Kalman filters against an exact dense joint Gaussian solve (issue 3, acceptance 1)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import KalmanEstimator, kf_predict, kf_update
from estimators.model import VARIANCE_FLOOR, command_displacement, floored_cov
from parts_env.task import make_task


def make_obs(robot, parts, held=None, closed=None):
    parts = np.asarray(parts, dtype=float)
    p = len(parts)
    onehot = np.zeros(p)
    if held is not None:
        onehot[held] = 1.0
    closed = float(held is not None) if closed is None else float(closed)
    vec = np.concatenate([robot, [closed], onehot, parts.ravel()]).astype(np.float32)
    return {
        "observation": vec,
        "achieved_goal": parts.ravel().astype(np.float32),
        "desired_goal": np.zeros(2 * p, np.float32),
    }


def dense_filter_marginal(m0, p0, fs, us, qs, hs, zs, rs):
    """Posterior of x_K given z_0..z_K from one joint information-form solve.

    States x_0..x_K (each d), prior N(m0, P0) on x_0 (or flat when p0 is None),
    x_{k+1} = F_k x_k + u_k + N(0, Q_k), z_k = H_k x_k + N(0, R_k).
    """
    d = len(fs[0]) if fs else hs[0].shape[1]
    n_states = len(zs)
    lam = np.zeros((d * n_states, d * n_states))
    eta = np.zeros(d * n_states)

    def blk(i):
        return slice(d * i, d * (i + 1))

    if p0 is not None:
        pi = np.linalg.inv(p0)
        lam[blk(0), blk(0)] += pi
        eta[blk(0)] += pi @ m0
    for k in range(n_states - 1):
        qi = np.linalg.inv(qs[k])
        a = np.zeros((d, d * n_states))  # x_{k+1} - F x_k
        a[:, blk(k + 1)] = np.eye(d)
        a[:, blk(k)] = -fs[k]
        lam += a.T @ qi @ a
        eta += a.T @ qi @ us[k]
    for k in range(n_states):
        ri = np.linalg.inv(rs[k])
        c = np.zeros((hs[k].shape[0], d * n_states))
        c[:, blk(k)] = hs[k]
        lam += c.T @ ri @ c
        eta += c.T @ ri @ zs[k]
    cov = np.linalg.inv(lam)
    mean = cov @ eta
    last = blk(n_states - 1)
    return mean[last], cov[last, last]


def random_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T + 0.3 * np.eye(d))


@pytest.mark.parametrize("seed", range(5))
def test_kf_functions_equal_dense_joint_posterior(seed):
    rng = np.random.default_rng(seed)
    d, m, steps = 3, 2, 6
    m0, p0 = rng.normal(size=d), random_spd(rng, d)
    fs = [np.eye(d) + 0.3 * rng.normal(size=(d, d)) for _ in range(steps)]
    us = [rng.normal(size=d) for _ in range(steps)]
    qs = [random_spd(rng, d, 0.2) for _ in range(steps)]
    hs = [rng.normal(size=(m, d)) for _ in range(steps + 1)]
    rs = [random_spd(rng, m, 0.5) for _ in range(steps + 1)]
    zs = [rng.normal(size=m) * 3 for _ in range(steps + 1)]
    mean, cov = kf_update(m0, p0, zs[0], rs[0], observation=hs[0])
    for k in range(steps + 1):
        ref_m, ref_c = dense_filter_marginal(
            m0, p0, fs[:k], us[:k], qs[:k], hs[: k + 1], zs[: k + 1], rs[: k + 1]
        )
        np.testing.assert_allclose(mean, ref_m, atol=1e-9, rtol=0)
        np.testing.assert_allclose(cov, ref_c, atol=1e-9, rtol=0)
        if k < steps:
            mean, cov = kf_predict(mean, cov, qs[k], transition=fs[k], control=us[k])
            mean, cov = kf_update(mean, cov, zs[k + 1], rs[k + 1], observation=hs[k + 1])


def test_kf_functions_are_batched_over_leading_axis():
    rng = np.random.default_rng(7)
    b, d = 4, 2
    means = rng.normal(size=(b, d))
    covs = np.stack([random_spd(rng, d) for _ in range(b)])
    q = random_spd(rng, d, 0.1)
    r = np.stack([random_spd(rng, d) for _ in range(b)])
    z = rng.normal(size=(b, d))
    bm, bc = kf_update(*kf_predict(means, covs, q), z, r)
    for i in range(b):
        m1, c1 = kf_update(*kf_predict(means[i], covs[i], q), z[i], r[i])
        np.testing.assert_allclose(bm[i], m1, atol=1e-12)
        np.testing.assert_allclose(bc[i], c1, atol=1e-12)


@pytest.mark.parametrize("part_model", ["static", "random-walk"])
@pytest.mark.parametrize("noise", ["low", "high"])
def test_kalman_estimator_equals_dense_posterior(noise, part_model):
    """Robot (control input, heading far from the wrap) and parts, flat prior. The parts are
    far from the robot's path (no push): a static part is one constant position observed
    k + 1 times, a random-walk part (the seed's model) a chain with ``task.proc_var``."""
    rng = np.random.default_rng(3)
    task = make_task(3, noise=noise)
    est = KalmanEstimator(part_model=part_model)
    steps = 7
    # beyond the workspace (the sensor reads 25 units past it): at noise high the beliefs are
    # so wide that a part anywhere in the workspace has a push probability above the
    # tracker's cut-off (1e-9) and moves by ~1e-9
    parts = np.array([[45.0, 45.0], [45.0, -20.0], [-20.0, 45.0]])
    actions = [np.r_[rng.uniform(-1, 1, 3) * [1, 1, 0.2], 0.0] for _ in range(steps)]
    robot = np.array([10.0, 12.0, 0.3])
    obs_list = []
    for k in range(steps + 1):
        z = robot + rng.normal(size=3) * np.sqrt(np.diag(task.meas_cov)) * [1, 1, 0.2]
        zp = parts + rng.normal(size=(3, 2)) * np.sqrt(task.meas_var)
        obs_list.append(make_obs(z, zp))
        if k < steps:
            robot = robot + command_displacement(actions[k], task)
    e = est.reset(obs_list[0], task, rng=np.random.default_rng(0))
    zs = [np.asarray(o["observation"][:3], dtype=float) for o in obs_list]
    zparts = [np.asarray(o["observation"][7:], dtype=float).reshape(3, 2) for o in obs_list]
    q, r = task.proc_cov, task.meas_cov
    for k in range(steps + 1):
        if k > 0:
            e = est.step(actions[k - 1], obs_list[k])
        us = [command_displacement(a, task) for a in actions[:k]]
        ref_m, ref_c = dense_filter_marginal(
            None,
            None,
            [np.eye(3)] * k,
            us,
            [q] * k,
            [np.eye(3)] * (k + 1),
            zs[: k + 1],
            [r] * (k + 1),
        )
        np.testing.assert_allclose(e.robot_mean, ref_m, atol=1e-9, rtol=0)
        np.testing.assert_allclose(e.robot_cov, ref_c, atol=1e-9, rtol=0)
        for j in range(3):
            readings = [zp_[j] for zp_ in zparts[: k + 1]]
            if part_model == "static":
                pm, pc = dense_filter_marginal(
                    None, None, [], [], [], [np.tile(np.eye(2), (k + 1, 1))],
                    [np.concatenate(readings)], [np.kron(np.eye(k + 1), task.part_meas_cov)],
                )  # fmt: skip
            else:
                pm, pc = dense_filter_marginal(
                    None,
                    None,
                    [np.eye(2)] * k,
                    [np.zeros(2)] * k,
                    [task.proc_var * np.eye(2)] * k,
                    [np.eye(2)] * (k + 1),
                    readings,
                    [task.part_meas_cov] * (k + 1),
                )
            np.testing.assert_allclose(e.parts_mean[j], pm, atol=1e-9, rtol=0)
            np.testing.assert_allclose(e.parts_cov[j], pc, atol=1e-9, rtol=0)
        assert np.all(est._parts.push_prob == 0.0)


def test_kalman_heading_innovation_is_wrapped():
    task = make_task(1, noise="medium")
    est = KalmanEstimator()
    est.reset(make_obs([5, 5, 3.1], [[20, 20]]), task, rng=np.random.default_rng(0))
    e = est.step(np.zeros(4), make_obs([5, 5, -3.1], [[20, 20]]))
    # the two readings are 0.083 rad apart across ±π: the mean stays near ±π
    assert abs(abs(e.robot_mean[2]) - np.pi) < 0.05
    assert -np.pi < e.robot_mean[2] <= np.pi


def test_carried_part_moves_rigidly_with_the_command_and_is_static_after_release():
    """Each step against the model equations from the previous estimate: carried,
    ``b⁻ = r̂ + Δ_xy + R(Δθ)(b̂ − r̂)``, ``P⁻ = R P Rᵀ + (I − R) Σ_r (I − R)ᵀ + J Σ_η Jᵀ``
    (``Σ_r`` the robot's previous position covariance), ``J = [I, (R(Δθ)(b̂ − r̂))⊥]``;
    released, ``b⁻ = b̂``, ``P⁻ = P``; then the Kalman update
    with the part's reading (the carried part's reading is used too). The part is held 6
    units ahead, so that no push applies after the release (pushes: tests/test_parts_model)."""
    task = make_task(2, noise="low")
    est = KalmanEstimator()
    parts = np.array([[16.0, 10.0], [25.0, 25.0]])
    e = est.reset(make_obs([10.0, 10.0, 0.0], parts), task, rng=np.random.default_rng(0))
    q = floored_cov(task.proc_cov, VARIANCE_FLOOR)
    plan = [  # (action, robot reading, part 0 reading, held)
        (np.array([0.0, 0.0, 0.0, 1.0]), [10.0, 10.0, 0.0], [16.1, 9.9], 0),  # grasp, still
        (np.array([1.0, 0.0, 0.0, 1.0]), [10.6, 10.0, 0.0], [16.5, 10.1], 0),  # carry forward
        (np.array([0.5, 0.5, 0.8, 1.0]), [10.9, 10.3, 0.24], [16.4, 11.8], 0),  # carry, turn
        (np.array([0.0, 0.0, 0.0, 0.0]), [10.9, 10.3, 0.24], [16.5, 11.7], None),  # release
        (np.array([0.0, 0.0, 0.0, 0.0]), [10.9, 10.3, 0.24], [16.3, 11.6], None),
    ]
    for action, robot_z, part_z, held in plan:
        r_prev, b_prev, p_prev = e.robot_mean.copy(), e.parts_mean[0], e.parts_cov[0]
        sr_prev = e.robot_cov[:2, :2].copy()
        obs = make_obs(robot_z, [part_z, [25.0, 25.0]], held=held)
        e = est.step(action, obs)
        z = np.asarray(obs["observation"][6:8], dtype=float)
        if held == 0:
            d = command_displacement(action, task)
            o = np.array([[np.cos(d[2]), -np.sin(d[2])], [np.sin(d[2]), np.cos(d[2])]]) @ (
                b_prev - r_prev[:2]
            )
            m_pred = r_prev[:2] + d[:2] + o
            jac = np.c_[np.eye(2), [-o[1], o[0]]]
            rot = np.array([[np.cos(d[2]), -np.sin(d[2])], [np.sin(d[2]), np.cos(d[2])]])
            keep = np.eye(2) - rot
            c_pred = rot @ p_prev @ rot.T + keep @ sr_prev @ keep.T + jac @ q @ jac.T
        else:
            m_pred, c_pred = b_prev, p_prev
        ref_m, ref_c = kf_update(m_pred, c_pred, z, task.part_meas_cov)
        np.testing.assert_allclose(e.parts_mean[0], ref_m, atol=1e-9, rtol=0)
        np.testing.assert_allclose(e.parts_cov[0], ref_c, atol=1e-9, rtol=0)
        assert est._parts.held == held
        assert np.all(est._parts.push_prob == 0.0)


@pytest.mark.parametrize("motion", ["random-walk", "closed-loop"])
def test_command_free_motion_models_equal_dense_posterior(motion):
    """``random-walk``: x' = x + N(0, random_walk_cov); ``closed-loop`` bound to a linear map
    f(x) = A x + c: the EKF is then the exact filter of x' = A x + c + N(0, Σ_η). Both run
    with the command withheld (action=None) and match a dense joint Gaussian solve."""
    from estimators.kalman import random_walk_cov

    rng = np.random.default_rng(5)
    task = make_task(3, noise="medium")
    est = KalmanEstimator(motion=motion)
    a_map = np.array([[0.9, 0.05, 0.0], [-0.04, 0.95, 0.0], [0.0, 0.0, 0.8]])
    c_map = np.array([0.3, -0.2, 0.05])
    if motion == "closed-loop":
        est.bind_closed_loop(lambda poses: poses @ a_map.T + c_map)
        f, u, q = a_map, c_map, task.proc_cov
    else:
        f, u, q = np.eye(3), np.zeros(3), random_walk_cov(task)
    parts = np.array([[45.0, 45.0], [45.0, -20.0], [-20.0, 45.0]])
    robot = np.array([10.0, 12.0, 0.3])
    zs, steps = [], 6
    for k in range(steps + 1):
        z = robot + rng.normal(size=3) * np.sqrt(np.diag(task.meas_cov)) * [1, 1, 0.1]
        obs = make_obs(z, parts + rng.normal(size=(3, 2)))
        zs.append(np.asarray(obs["observation"][:3], dtype=float))  # the float32 reading
        e = est.reset(obs, task, rng=np.random.default_rng(0)) if k == 0 else est.step(None, obs)
        hs, rs = [np.eye(3)] * (k + 1), [task.meas_cov] * (k + 1)
        ref_m, ref_c = dense_filter_marginal(None, None, [f] * k, [u] * k, [q] * k, hs, zs, rs)
        np.testing.assert_allclose(e.robot_mean, ref_m, atol=1e-8, rtol=0)
        np.testing.assert_allclose(e.robot_cov, ref_c, atol=1e-8, rtol=0)
        robot = robot + rng.normal(size=3) * 0.2


def test_random_walk_cov_and_motion_errors():
    from estimators.kalman import random_walk_cov

    task = make_task(2, noise="low")
    s, turn = task.step_length, task.tau * task.max_turn_rate
    np.testing.assert_allclose(
        random_walk_cov(task), task.proc_cov + np.diag([s * s / 2, s * s / 2, turn**2 / 3])
    )
    with pytest.raises(ValueError, match="motion must be one of"):
        KalmanEstimator(motion="constant-velocity")
    obs = make_obs(np.zeros(3), np.ones((2, 2)) * 5)
    est = KalmanEstimator()
    est.reset(obs, task, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="withholds it"):
        est.step(None, obs)
    ekf = KalmanEstimator(motion="closed-loop")
    ekf.reset(obs, task, rng=np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="bind_closed_loop"):
        ekf.step(None, obs)
