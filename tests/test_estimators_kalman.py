"""Kalman filters against an exact dense joint Gaussian solve (issue 3, acceptance 1)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import KalmanEstimator, kf_predict, kf_update
from estimators.model import command_displacement, floored_cov
from parts_env.geometry import heading_normal, heading_vector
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


@pytest.mark.parametrize("noise", ["low", "high"])
def test_kalman_estimator_equals_dense_posterior(noise):
    """Robot (control input, heading far from the wrap) and parts (static model), flat prior."""
    rng = np.random.default_rng(3)
    task = make_task(3, noise=noise)
    est = KalmanEstimator()
    steps = 7
    parts = rng.uniform(5, 25, size=(3, 2))
    actions = [np.r_[rng.uniform(-1, 1, 3) * [1, 1, 0.2], 0.0] for _ in range(steps)]
    robot = np.array([10.0, 12.0, 0.3])
    obs_list = []
    for k in range(steps + 1):
        z = robot + rng.normal(size=3) * np.sqrt(np.diag(task.meas_cov)) * [1, 1, 0.2]
        zp = parts + rng.normal(size=(3, 2))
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
            pm, pc = dense_filter_marginal(
                None,
                None,
                [np.eye(2)] * k,
                [np.zeros(2)] * k,
                [task.part_proc_cov] * k,
                [np.eye(2)] * (k + 1),
                [zp_[j] for zp_ in zparts[: k + 1]],
                [task.part_meas_cov] * (k + 1),
            )
            np.testing.assert_allclose(e.parts_mean[j], pm, atol=1e-9, rtol=0)
            np.testing.assert_allclose(e.parts_cov[j], pc, atol=1e-9, rtol=0)


def test_kalman_heading_innovation_is_wrapped():
    task = make_task(1, noise="medium")
    est = KalmanEstimator()
    est.reset(make_obs([5, 5, 3.1], [[20, 20]]), task, rng=np.random.default_rng(0))
    e = est.step(np.zeros(4), make_obs([5, 5, -3.1], [[20, 20]]))
    # the two readings are 0.083 rad apart across ±π: the mean stays near ±π
    assert abs(abs(e.robot_mean[2]) - np.pi) < 0.05
    assert -np.pi < e.robot_mean[2] <= np.pi


def test_carried_part_rides_with_robot_and_is_reinitialised_on_release():
    task = make_task(2, noise="low")
    est = KalmanEstimator(part_process_var=0.0)
    parts = np.array([[12.0, 10.0], [20.0, 20.0]])
    est.reset(make_obs([10.0, 10.0, 0.0], parts), task, rng=np.random.default_rng(0))
    e = est.step(np.zeros(4), make_obs([10.0, 10.0, 0.0], parts, held=0))
    # part 0 is 2.0 from the robot: d̂ = clip(2.0-ish, c_r0 = 2, 2 + reach)
    c = task.robot_part_contact[0]
    d_hat = est._parts.grasp_distance
    assert c <= d_hat <= c + task.grasp_reach
    expected = e.robot_mean[:2] + d_hat * heading_vector(e.robot_mean[2])
    np.testing.assert_allclose(e.parts_mean[0], expected, atol=1e-12)
    jac = np.c_[np.eye(2), d_hat * heading_normal(e.robot_mean[2])]
    np.testing.assert_allclose(
        e.parts_cov[0], floored_cov(jac @ e.robot_cov @ jac.T, task.variance_floor), atol=1e-12
    )
    # carry: move forward; the part follows the robot estimate, not its reading
    e = est.step(
        np.array([1.0, 0.0, 0.0, 1.0]), make_obs([10.6, 10.0, 0.0], [[99, 99], [20, 20]], 0)
    )
    carried_mean, carried_cov = e.parts_mean[0].copy(), e.parts_cov[0].copy()
    np.testing.assert_allclose(
        carried_mean, e.robot_mean[:2] + d_hat * heading_vector(e.robot_mean[2]), atol=1e-12
    )
    # release: KF re-initialised at the last carried estimate, then updated with the reading
    z = np.array([12.7, 10.1], dtype=np.float32).astype(float)
    e = est.step(np.zeros(4), make_obs([10.6, 10.0, 0.0], [z, [20, 20]]))
    r = task.part_meas_cov
    gain = carried_cov @ np.linalg.inv(carried_cov + r)
    np.testing.assert_allclose(e.parts_mean[0], carried_mean + gain @ (z - carried_mean), atol=1e-9)
    np.testing.assert_allclose(e.parts_cov[0], (np.eye(2) - gain) @ carried_cov, atol=1e-9)
    assert est._parts.held is None


def test_grasp_distance_is_clipped_to_reach():
    task = make_task(1, noise="low")
    est = KalmanEstimator()
    est.reset(make_obs([10.0, 10.0, 0.0], [[19.0, 10.0]]), task, rng=np.random.default_rng(0))
    est.step(np.zeros(4), make_obs([10.0, 10.0, 0.0], [[19.0, 10.0]], held=0))
    assert est._parts.grasp_distance == pytest.approx(task.robot_part_contact[0] + task.grasp_reach)
