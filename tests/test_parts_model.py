"""The parts tracker (estimators/parts.py) and prob_within_disk (estimators/belief.py), each
against an independent reference: dense joint Gaussian solves, Monte-Carlo, grid
integration of the exact posterior, scipy's noncentral χ²."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from estimators.belief import prob_within_disk, resolution_sd
from estimators.parts import LOST_NIS, MEDIAN_EFFICIENCY, PartsTracker
from parts_env.spaces import ObservationParts
from parts_env.task import Task

FAR = np.array([-40.0, -40.0, 0.0])  # a robot far from every part: no push
ZERO3 = np.zeros((3, 3))


def ob(parts, held=None):
    return ObservationParts(
        robot=np.zeros(3),
        gripper_closed=held is not None,
        held=held,
        parts=np.asarray(parts, dtype=float).reshape(-1, 2),
    )


def rot(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def perp(v):
    return np.array([-v[1], v[0]])


def dense_chain_marginal(zs, r, fs, us, qs):
    """Posterior of ``b_K`` given ``z_0..z_K`` from one dense joint solve (flat prior):
    ``b_k = F_k b_{k-1} + u_k + N(0, Q_k)`` (k = 1..K), ``z_k = b_k + N(0, R)``."""
    n = len(zs)
    lam = np.zeros((2 * n, 2 * n))
    eta = np.zeros(2 * n)
    ri = np.linalg.inv(r)
    for k in range(n):
        s = slice(2 * k, 2 * k + 2)
        lam[s, s] += ri
        eta[s] += ri @ zs[k]
    for k in range(1, n):
        a = np.zeros((2, 2 * n))  # b_k - F_k b_{k-1}
        a[:, 2 * k : 2 * k + 2] = np.eye(2)
        a[:, 2 * k - 2 : 2 * k] = -fs[k - 1]
        qi = np.linalg.inv(qs[k - 1])
        lam += a.T @ qi @ a
        eta += a.T @ qi @ us[k - 1]
    cov = np.linalg.solve(lam, np.eye(2 * n))
    mean = np.linalg.solve(lam, eta)
    return mean[-2:], cov[-2:, -2:]


def grid_moments(prior_mean, prior_cov, log_lik, half=12.0, n=1201):
    """Mean and covariance of ``N(b; m, P) · exp(log_lik(b))`` on a fine grid around ``m``."""
    sd = math.sqrt(float(np.linalg.eigvalsh(prior_cov)[-1]))
    g = np.linspace(-half * sd, half * sd, n)
    x, y = np.meshgrid(prior_mean[0] + g, prior_mean[1] + g, indexing="ij")
    b = np.stack([x, y], axis=-1)
    d = b - prior_mean
    lp = -0.5 * np.einsum("abi,ij,abj->ab", d, np.linalg.inv(prior_cov), d) + log_lik(b)
    w = np.exp(lp - lp.max())
    w /= w.sum()
    mean = np.einsum("ab,abi->i", w, b)
    e = b - mean
    return mean, np.einsum("ab,abi,abj->ij", w, e, e)


def tracker_with_prior(task, mean, cov, **kw):
    tr = PartsTracker(task, **kw)
    tr.reset(ob(mean), FAR, ZERO3)
    tr.mean[:] = np.asarray(mean, dtype=float).reshape(-1, 2)
    tr.cov[:] = np.asarray(cov, dtype=float).reshape(-1, 2, 2)
    return tr


# ------------------------------------------------------------------ a. static parts
@pytest.mark.parametrize("meas_var", [0.2, 1.0, 5.0])
def test_static_parts_equal_the_dense_constant_position_solve(meas_var):
    rng = np.random.default_rng(int(meas_var * 10))
    task = Task(n_parts=3, meas_var=meas_var)
    truth = np.array([[12.0, 14.0], [20.0, 8.0], [25.0, 25.0]])
    r = task.part_meas_cov
    robot_cov = np.diag([0.01, 0.01, 0.001])
    zs = [truth + math.sqrt(meas_var) * rng.normal(size=(3, 2)) for _ in range(13)]
    tr = PartsTracker(task)
    m, c = tr.reset(ob(zs[0]), FAR, robot_cov)
    for k in range(len(zs)):
        if k:
            m, c = tr.step(ob(zs[k]), FAR, robot_cov, delta=np.zeros(3))
        # one constant 2-D position, K+1 readings: H = [I; ...; I], dense information solve
        h = np.tile(np.eye(2), (k + 1, 1))
        rinv = np.linalg.inv(np.kron(np.eye(k + 1), r))
        lam = h.T @ rinv @ h
        for j in range(3):
            z = np.concatenate([zs[i][j] for i in range(k + 1)])
            np.testing.assert_allclose(m[j], np.linalg.solve(lam, h.T @ rinv @ z), atol=1e-9)
            np.testing.assert_allclose(c[j], np.linalg.solve(lam, np.eye(2)), atol=1e-9)
        assert np.all(tr.push_prob == 0.0)


def test_random_walk_parts_equal_the_dense_random_walk_solve():
    rng = np.random.default_rng(5)
    task = Task(n_parts=2, meas_var=1.0)
    truth = np.array([[12.0, 14.0], [20.0, 8.0]])
    q = 0.3
    zs = [truth + rng.normal(size=(2, 2)) for _ in range(9)]
    tr = PartsTracker(task, model="random-walk", part_process_var=q)
    tr.reset(ob(zs[0]), FAR, ZERO3)
    for k in range(1, len(zs)):
        m, c = tr.step(ob(zs[k]), FAR, ZERO3)
        for j in range(2):
            rm, rc = dense_chain_marginal(
                [z[j] for z in zs[: k + 1]],
                task.part_meas_cov,
                [np.eye(2)] * k,
                [np.zeros(2)] * k,
                [q * np.eye(2)] * k,
            )
            np.testing.assert_allclose(m[j], rm, atol=1e-9)
            np.testing.assert_allclose(c[j], rc, atol=1e-9)


# ------------------------------------------------------------------ b. the carried part
def test_carried_part_under_translation_equals_the_dense_joint_solve():
    """``b_k = b_{k-1} + Δ_k + w_k``, ``w_k ~ N(0, Σ_xy + σ_θ² o⊥ o⊥ᵀ)`` at a fixed grip offset
    ``o`` (the robot means are chosen so that the tracker sees that offset)."""
    rng = np.random.default_rng(11)
    task = Task(n_parts=1, meas_var=0.5, proc_var=0.06, proc_var_heading=0.05)
    off = np.array([1.6, 1.2])  # part − robot
    qp = np.diag([task.proc_var, task.proc_var, task.proc_var_heading])
    q_step = qp[:2, :2] + qp[2, 2] * np.outer(perp(off), perp(off))
    steps = 12
    deltas = [np.r_[rng.uniform(-0.6, 0.6, 2), 0.0] for _ in range(steps)]
    b = np.array([10.0, 12.0])
    zs = [b + math.sqrt(task.meas_var) * rng.normal(size=2)]
    for d in deltas:
        b = b + d[:2] + rng.multivariate_normal(np.zeros(2), q_step)
        zs.append(b + math.sqrt(task.meas_var) * rng.normal(size=2))
    tr = PartsTracker(task)
    tr.reset(ob([zs[0]], held=0), np.r_[zs[0] - off, 0.3], ZERO3)
    for k in range(1, steps + 1):
        args = (zs[: k + 1], task.part_meas_cov, [np.eye(2)] * k)
        us = [d[:2] for d in deltas[:k]]
        rm, rc = dense_chain_marginal(*args, us, [q_step] * k)
        m, c = tr.step(ob([zs[k]], held=0), np.r_[rm - off, 0.3], ZERO3, delta=deltas[k - 1])
        np.testing.assert_allclose(m[0], rm, atol=1e-8, rtol=0)
        np.testing.assert_allclose(c[0], rc, atol=1e-8, rtol=0)
    # the offset term matters: without it the reference is far off
    _, rc_xy = dense_chain_marginal(*args, us, [qp[:2, :2]] * steps)
    assert np.abs(rc_xy - c[0]).max() > 1e-3


def test_carried_part_under_rotation_equals_the_exact_linearised_model():
    """Exactly known robot (Σ_r = 0): ``b_k = r + Δ_xy + R(Δθ + η_θ)(b − r) + η_xy`` linearised
    is ``F = R(Δθ)``, ``Q = J Σ_η Jᵀ`` with ``J = [I, R(Δθ) o⊥]``."""
    rng = np.random.default_rng(13)
    task = Task(n_parts=1, meas_var=0.5, proc_var=0.06, proc_var_heading=0.05)
    qp = np.diag([task.proc_var, task.proc_var, task.proc_var_heading])
    steps = 10
    deltas = [np.r_[rng.uniform(-0.6, 0.6, 2), 0.3] for _ in range(steps)]
    offs = [rot(0.3 * k) @ np.array([2.0, 0.0]) for k in range(steps + 1)]
    zs = [np.array([10.0, 12.0]) + rng.normal(size=2) * 0.7]
    tr = PartsTracker(task)
    tr.reset(ob([zs[0]], held=0), np.r_[zs[0] - offs[0], 0.0], ZERO3)
    fs, us, qs = [], [], []
    ref_prev = zs[0]
    for k in range(1, steps + 1):
        d = deltas[k - 1]
        f = rot(d[2])
        r_prev = ref_prev - offs[k - 1]
        o_new = f @ offs[k - 1]
        jac = np.c_[np.eye(2), perp(o_new)]
        fs.append(f)
        us.append((np.eye(2) - f) @ r_prev + d[:2])
        qs.append(jac @ qp @ jac.T)
        zs.append(r_prev + d[:2] + o_new + rng.normal(size=2) * 0.7)
        rm, rc = dense_chain_marginal(zs[: k + 1], task.part_meas_cov, fs, us, qs)
        m, c = tr.step(ob([zs[k]], held=0), np.r_[rm - offs[k], 0.0], ZERO3, delta=d)
        np.testing.assert_allclose(m[0], rm, atol=1e-8, rtol=0)
        np.testing.assert_allclose(c[0], rc, atol=1e-8, rtol=0)
        ref_prev = rm


def ob_robot(robot_xy, parts, held=None):
    return ObservationParts(
        robot=np.r_[robot_xy, 0.0],
        gripper_closed=held is not None,
        held=held,
        parts=np.asarray(parts, dtype=float).reshape(-1, 2),
    )


def dense_carry_posterior(m0, p0, z0, r_part, r_robot, deltas, q, z_robot, z_part):
    """Posterior of the carried part ``b_K`` by one dense Gaussian conditioning on every
    reading: latent ``x = [r_0, b_0, η_1..η_K]`` with independent priors ``N(m0, p0)``,
    ``N(z0, R_part)``, ``N(0, Q)``; ``r_k = r_0 + Σ_{j≤k}(Δ_j + η_j)``,
    ``b_k = b_0 + Σ_{j≤k}(Δ_j + η_j)`` (translation only: the arm ``b − r`` is constant);
    readings ``z_r,k = r_k + ν``, ``z_b,k = b_k + ν'``."""
    k_steps = len(deltas)
    n = 4 + 2 * k_steps
    mu = np.r_[m0, z0, np.zeros(2 * k_steps)]
    sig = np.zeros((n, n))
    sig[:2, :2], sig[2:4, 2:4] = p0, r_part
    for j in range(k_steps):
        sig[4 + 2 * j : 6 + 2 * j, 4 + 2 * j : 6 + 2 * j] = q
    rows, offs, noise = [], [], []
    for k in range(1, k_steps + 1):
        walk = np.zeros((2, n))
        for j in range(k):
            walk[:, 4 + 2 * j : 6 + 2 * j] = np.eye(2)
        shift = sum(d[:2] for d in deltas[:k])
        for start, r in ((0, r_robot), (2, r_part)):
            a = walk.copy()
            a[:, start : start + 2] += np.eye(2)
            rows.append(a)
            offs.append(shift)
            noise.append(r)
    a_mat = np.vstack(rows)
    c = np.concatenate(offs)
    y = np.concatenate([v for pair in zip(z_robot, z_part, strict=True) for v in pair])
    rn = np.zeros((len(y), len(y)))
    for i, r in enumerate(noise):
        rn[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = r
    t = rows[-1]  # b_K = the last part reading's row
    s = a_mat @ sig @ a_mat.T + rn
    gain = t @ sig @ a_mat.T @ np.linalg.inv(s)
    mean = t @ mu + offs[-1] + gain @ (y - a_mat @ mu - c)
    cov = t @ sig @ t.T - gain @ a_mat @ sig @ t.T
    return mean, cov


def test_joint_carry_equals_the_dense_solve_of_robot_and_part_readings():
    """``carry_model="joint"``: the carried part's belief after every step of a translation
    carry equals the dense posterior given the robot's position readings and the part's."""
    rng = np.random.default_rng(17)
    task = Task(n_parts=1, meas_var=1.0, proc_var=0.06, proc_var_heading=0.0)
    q = task.proc_var * np.eye(2)
    m0, p0 = np.array([8.0, 9.0]), np.diag([0.3, 0.2])
    r_true, b_true = m0 + rng.normal(size=2) * 0.5, np.array([10.5, 9.5])
    z0 = b_true + rng.normal(size=2)
    tr = PartsTracker(task, carry_model="joint", variance_floor=1e-15, lost_after=0)
    tr.reset(ob_robot(m0, [z0]), np.r_[m0, 0.0], np.diag([*np.diag(p0), 0.01]))
    deltas, z_robot, z_part = [], [], []
    rigid = PartsTracker(task, variance_floor=1e-15, lost_after=0)
    rigid.reset(ob_robot(m0, [z0]), np.r_[m0, 0.0], np.diag([*np.diag(p0), 0.01]))
    for _ in range(15):
        d = np.r_[rng.uniform(-0.6, 0.6, 2), 0.0]
        eta = rng.normal(size=2) * math.sqrt(task.proc_var)
        r_true, b_true = r_true + d[:2] + eta, b_true + d[:2] + eta
        deltas.append(d)
        z_robot.append(r_true + rng.normal(size=2))
        z_part.append(b_true + rng.normal(size=2))
        o = ob_robot(z_robot[-1], [z_part[-1]], held=0)
        robot_mean = np.r_[rng.normal(size=2) * 5.0, 0.0]  # unused after the grasp step
        m, c = tr.step(o, robot_mean, np.eye(3), delta=d)
        ref_m, ref_c = dense_carry_posterior(
            m0, p0, z0, task.part_meas_cov, task.meas_cov[:2, :2], deltas, q, z_robot, z_part
        )
        np.testing.assert_allclose(m[0], ref_m, atol=1e-8, rtol=0)
        np.testing.assert_allclose(c[0], ref_c, atol=1e-8, rtol=0)
        _, cr = rigid.step(o, np.r_[m0, 0.0], np.diag([*np.diag(p0), 0.01]), delta=d)
    # the robot's readings matter: the rigid model (part readings only) is less certain
    assert np.trace(cr[0]) > 1.2 * np.trace(c[0])


def test_joint_carry_ignores_an_outlier_reading_of_the_part_and_of_the_robot():
    task = Task(n_parts=1, meas_var=1.0, noise_model="outliers", outlier_prob=0.05)
    tr = PartsTracker(task, carry_model="joint")
    robot = np.array([10.0, 10.0, 0.0])
    tr.reset(ob_robot(robot[:2], [[12.2, 10.0]]), robot, np.diag([0.2, 0.2, 0.01]))
    d = np.array([0.3, 0.0, 0.0])
    good = ob_robot(robot[:2] + d[:2], [[12.5, 10.0]], held=0)
    m_good, _ = copy_step(tr, good, robot + d, d)
    for far in (ob_robot(robot[:2] + d[:2], [[45.0, 3.0]], held=0),
                ob_robot([40.0, 38.0], [[12.5, 10.0]], held=0)):  # fmt: skip
        m_far, c_far = copy_step(tr, far, robot + d, d)
        # an outlier carries no information: the belief is the prediction, not dragged
        assert np.hypot(*(m_far[0] - m_good[0])) < 0.5
        assert np.all(np.isfinite(c_far))


def copy_step(tr, o, robot_mean, d):
    import copy

    t = copy.deepcopy(tr)
    return t.step(o, robot_mean, np.diag([0.2, 0.2, 0.01]), delta=d)


def test_joint_carry_without_the_command_falls_back_to_the_rigid_model():
    task = Task(n_parts=1, meas_var=1.0)
    robot = np.array([10.0, 10.0, 0.0])
    beliefs = []
    for model in ("joint", "rigid"):
        tr = PartsTracker(task, carry_model=model)
        tr.reset(ob_robot(robot[:2], [[12.2, 10.0]]), robot, np.diag([0.2, 0.2, 0.01]))
        beliefs.append(tr.step(ob_robot([10.4, 10.1], [[12.6, 10.0]], held=0), robot + 0.3,
                               np.diag([0.2, 0.2, 0.01])))  # fmt: skip
    for a, b in zip(*beliefs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_carry_model_is_checked():
    with pytest.raises(ValueError, match=r"carry_model must be one of \('rigid', 'joint'\)"):
        PartsTracker(Task(n_parts=1), carry_model="fused")


# ------------------------------------------------------------------ c. pushes
def push_task():
    # a reading variance of 1e12 makes the update negligible (gain ~1e-12): the step's result
    # is the pushed prior; proc_var = 0 removes the slip term of a push
    return Task(n_parts=1, meas_var=1e12, proc_var=0.0)


@pytest.mark.parametrize(
    ("overlap", "robot_cov"),
    [
        (0.3, ZERO3),
        (0.8, ZERO3),
        (-0.4, ZERO3),  # a gap of 0.4: a push only in the tail
        (0.3, np.array([[0.05, 0.02, 0.0], [0.02, 0.08, 0.0], [0.0, 0.0, 0.01]])),
    ],
)
def test_push_moves_the_part_by_the_moments_of_the_maximum(overlap, robot_cov):
    """Along the normal the part ends at ``max(y, y_p + c)``; Monte-Carlo of that map on the
    part's 2-D prior (10^6 draws) against the tracker's mean (5 SE) and covariance (2 %)."""
    task = push_task()
    m0 = np.array([15.0, 15.0])
    p0 = np.array([[0.3, 0.1], [0.1, 0.2]])
    phi = 0.7
    n = np.array([math.cos(phi), math.sin(phi)])
    t = perp(n)
    c = task.robot_radius + task.radii[0]
    x = m0 - (c - overlap) * n  # the robot's centre, ``c − overlap`` from the part's mean
    tr = tracker_with_prior(task, [m0], [p0])
    m, cov = tr.step(ob([m0]), np.r_[x, 0.0], robot_cov)
    rng = np.random.default_rng(0)
    draws = 10**6
    b = rng.multivariate_normal(m0, p0, size=draws)
    y, tt = (b - x) @ n, (b - x) @ t
    yp = rng.normal(size=draws) * math.sqrt(n @ robot_cov[:2, :2] @ n)
    after = x + np.maximum(y, yp + c)[:, None] * n + tt[:, None] * t
    mc_mean, mc_cov = after.mean(axis=0), np.cov(after.T)
    se = np.sqrt(np.diag(mc_cov) / draws)
    assert np.all(np.abs(m[0] - mc_mean) < 5 * se), (m[0] - mc_mean, se)
    scale = np.sqrt(np.outer(np.diag(mc_cov), np.diag(mc_cov)))
    assert np.all(np.abs(cov[0] - mc_cov) < 0.02 * scale), (cov[0], mc_cov)
    assert 0.0 < tr.push_prob[0] <= 1.0


@pytest.mark.parametrize("phi", [0.0, 1.1, -2.5])
def test_noise_free_push_moves_the_part_by_the_overlap(phi):
    task = push_task()
    m0 = np.array([15.0, 15.0])
    n = np.array([math.cos(phi), math.sin(phi)])
    c = task.robot_radius + task.radii[0]
    x = m0 - (c - 0.37) * n
    # the pusher's variance is floored at 1e-14
    tr = tracker_with_prior(task, [m0], [1e-14 * np.eye(2)], variance_floor=1e-14)
    m, cov = tr.step(ob([m0]), np.r_[x, 0.3], ZERO3)
    np.testing.assert_allclose(m[0], x + c * n, atol=1e-6, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(m[0] - m0), 0.37, atol=1e-6)
    assert np.abs(cov[0]).max() < 1e-12
    assert tr.push_prob[0] == pytest.approx(1.0)


def test_part_far_from_every_pusher_is_untouched():
    """Part 1 is far from the robot and from part 0 (which the robot pushes): its result is
    bit-identical to a step without any pusher nearby, and is the plain Kalman update."""
    task = Task(n_parts=2, meas_var=1.0)
    prior_m = np.array([[15.0, 15.0], [25.0, 5.0]])
    prior_c = np.array([[[0.3, 0.1], [0.1, 0.2]], [[0.4, -0.1], [-0.1, 0.25]]])
    z = np.array([[15.4, 15.2], [25.3, 4.6]])
    c0 = task.robot_radius + task.radii[0]
    near = np.r_[prior_m[0] - (c0 - 0.5) * np.array([1.0, 0.0]), 0.0]
    pushed = tracker_with_prior(task, prior_m, prior_c)
    m_a, c_a = pushed.step(ob(z), near, ZERO3)
    alone = tracker_with_prior(task, prior_m, prior_c)
    m_b, c_b = alone.step(ob(z), FAR, ZERO3)
    assert pushed.push_prob[0] > 0.5 and pushed.push_prob[1] == 0.0
    assert not np.allclose(m_a[0], m_b[0])  # part 0 was pushed
    assert np.array_equal(m_a[1], m_b[1]) and np.array_equal(c_a[1], c_b[1])
    p, r = prior_c[1], task.part_meas_cov
    gain = p @ np.linalg.inv(p + r)
    np.testing.assert_allclose(m_a[1], prior_m[1] + gain @ (z[1] - prior_m[1]), atol=1e-12)
    np.testing.assert_allclose(c_a[1], (np.eye(2) - gain) @ p, atol=1e-12)


# ------------------------------------------------------------------ d. outliers
@pytest.mark.parametrize("eps", [0.05, 0.3])
@pytest.mark.parametrize("dist", [0.0, 1.0, 3.0, 4.5, 5.3, 6.0, 8.0])
def test_outlier_update_equals_the_grid_posterior(eps, dist):
    task = Task(n_parts=1, meas_var=1.0, noise_model="outliers", outlier_prob=eps)
    m0 = np.array([15.0, 15.0])
    p0 = np.array([[0.5, 0.15], [0.15, 0.3]])
    z = m0 + dist * np.array([0.8, -0.6])
    tr = tracker_with_prior(task, [m0], [p0])
    m, c = tr.step(ob([z]), FAR, ZERO3)
    r = task.part_meas_cov
    log_u = -math.log(float(np.prod(task.sensor_high - task.sensor_low)))
    norm = -math.log(2 * math.pi) - 0.5 * math.log(np.linalg.det(r))
    ri = np.linalg.inv(r)

    def log_lik(b):
        e = z - b
        log_n = norm - 0.5 * np.einsum("abi,ij,abj->ab", e, ri, e)
        return np.logaddexp(math.log1p(-eps) + log_n, math.log(eps) + log_u)

    gm, gc = grid_moments(m0, p0, log_lik)
    np.testing.assert_allclose(m[0], gm, atol=1e-4, rtol=0)
    np.testing.assert_allclose(c[0], gc, atol=1e-4, rtol=0)


def test_far_outlier_does_not_move_the_part():
    task = Task(n_parts=1, meas_var=1.0, noise_model="outliers")
    m0 = np.array([15.0, 15.0])
    p0 = np.array([[0.5, 0.15], [0.15, 0.3]])
    tr = tracker_with_prior(task, [m0], [p0])
    m, c = tr.step(ob([m0 + np.array([1e3, -2e2])]), FAR, ZERO3)
    assert np.linalg.norm(m[0] - m0) < 1e-6
    np.testing.assert_allclose(c[0], p0, atol=1e-6)


# ------------------------------------------------------------------ e. Student-t
def student_t_grid(task, m0, p0, z):
    nu = task.student_t_dof
    li = np.linalg.inv(task.part_meas_cov * (nu - 2.0) / nu)

    def log_lik(b):
        e = z - b
        return -0.5 * (nu + 2.0) * np.log1p(np.einsum("abi,ij,abj->ab", e, li, e) / nu)

    return grid_moments(m0, p0, log_lik, half=14.0, n=401)


@pytest.mark.parametrize("meas_var", [1.0, 5.0])
@pytest.mark.parametrize(
    ("prior", "bound"),
    [
        # a settled belief (P ≤ R/5): within 0.05 σ
        (np.array([[0.2, 0.0], [0.0, 0.2]]), 0.05),
        (np.array([[0.12, 0.05], [0.05, 0.08]]), 0.05),
        # a fresh belief (P ~ R, the first update after reset): the mean-field approximation
        # is off by up to 0.067 σ at a 1σ reading (measured; 0.03 σ at 0.5 σ)
        (np.array([[1.0, 0.0], [0.0, 1.0]]), 0.075),
        (np.array([[2.0, 0.5], [0.5, 0.7]]), 0.075),
    ],
)
def test_student_t_update_near_the_grid_posterior_for_a_plausible_reading(meas_var, prior, bound):
    task = Task(n_parts=1, meas_var=meas_var, noise_model="student_t")
    sig = math.sqrt(meas_var)
    m0 = np.array([15.0, 15.0])
    p0 = prior * meas_var
    for dist in (0.0, 0.5, 1.0):
        for ang in (0.3, 2.0, 4.0):
            z = m0 + dist * sig * np.array([math.cos(ang), math.sin(ang)])
            tr = tracker_with_prior(task, [m0], [p0])
            m, c = tr.step(ob([z]), FAR, ZERO3)
            gm, _ = student_t_grid(task, m0, p0, z)
            assert np.linalg.norm(m[0] - gm) < bound * sig, (dist, ang, m[0] - gm)
            assert np.allclose(c[0], c[0].T) and np.linalg.eigvalsh(c[0])[0] > 0


@pytest.mark.parametrize("meas_var", [0.2, 1.0, 5.0])
def test_student_t_update_ignores_a_reading_far_off(meas_var):
    task = Task(n_parts=1, meas_var=meas_var, noise_model="student_t")
    sig = math.sqrt(meas_var)
    m0 = np.array([15.0, 15.0])
    for p0 in (task.part_meas_cov, 0.2 * task.part_meas_cov):
        tr = tracker_with_prior(task, [m0], [p0])
        m, c = tr.step(ob([m0 + 1e4 * sig * np.array([0.6, 0.8])]), FAR, ZERO3)
        assert np.linalg.norm(m[0] - m0) < 1e-3 * sig
        assert np.allclose(c[0], c[0].T) and np.linalg.eigvalsh(c[0])[0] > 0


# ------------------------------------------------------------------ f. lost track
def is_reinit(cov, r, lost_after=3):
    """The tracker re-initialises a part at the window median with cov (π/2)·R/lost_after."""
    return np.allclose(cov, MEDIAN_EFFICIENCY * r / lost_after, rtol=1e-12, atol=0)


def settle_then_teleport(task, rng, jump, noisy, settle=20, steps=4):
    """Steps until the tracker re-initialises a part that jumped by ``jump`` (None: not in
    ``steps`` steps), and the last mean."""
    sd = math.sqrt(task.meas_var)
    b = np.array([15.0, 15.0])
    tr = PartsTracker(task)
    tr.reset(ob([b + sd * rng.normal(size=2)]), FAR, ZERO3)
    for _ in range(settle):
        tr.step(ob([b + sd * rng.normal(size=2)]), FAR, ZERO3)
    ang = rng.uniform(0, 2 * math.pi)
    b2 = b + jump * sd * np.array([math.cos(ang), math.sin(ang)])
    for k in range(1, steps + 1):
        m, c = tr.step(ob([b2 + noisy * sd * rng.normal(size=2)]), FAR, ZERO3)
        if is_reinit(c[0], task.part_meas_cov):
            return k, m[0], b2
    return None, m[0], b2


@pytest.mark.parametrize("kind", ["gaussian", "outliers", "student_t"])
def test_teleported_part_is_reinitialised_within_lost_after_plus_one_steps(kind):
    """A 5σ jump with exact readings afterwards: re-initialised at the readings."""
    task = Task(n_parts=1, meas_var=1.0, noise_model=kind)
    rng = np.random.default_rng(0)
    for _ in range(50):
        k, m, b2 = settle_then_teleport(task, rng, 5.0, noisy=False)
        assert k is not None and k <= 3 + 1
        np.testing.assert_allclose(m, b2, atol=1e-12)


@pytest.mark.parametrize("kind", ["gaussian", "outliers", "student_t"])
def test_teleported_part_with_noisy_readings_is_reinitialised(kind):
    """With noisy readings a jump of 8σ is always caught within lost_after + 1 steps."""
    task = Task(n_parts=1, meas_var=1.0, noise_model=kind)
    rng = np.random.default_rng(1)
    for _ in range(100):
        k, m, b2 = settle_then_teleport(task, rng, 8.0, noisy=True)
        assert k is not None and k <= 3 + 1
        assert np.linalg.norm(m - b2) < 4.0


def test_teleported_part_5_sigma_noisy_readings_gaussian():
    """A 5σ jump with noisy readings: ~12 % of them fall back inside the 3.7σ gate, so the
    rule tests the median of a window of readings (the last 5), which one reading inside the
    gate does not move back: every jump is caught within 25 steps, 90 % within 5."""
    task = Task(n_parts=1, meas_var=1.0)
    rng = np.random.default_rng(2)
    ks = [settle_then_teleport(task, rng, 5.0, noisy=True, steps=25)[0] for _ in range(200)]
    assert all(k is not None for k in ks)
    assert np.mean([k <= 5 for k in ks]) >= 0.9


def test_no_reinitialisation_of_a_static_part_under_outliers():
    task = Task(n_parts=1, meas_var=1.0, noise_model="outliers", outlier_prob=0.05)
    rng = np.random.default_rng(3)
    b = np.array([15.0, 15.0])
    lo, hi = task.sensor_low, task.sensor_high
    steps = 10**4
    hit = rng.random(steps + 1) < task.outlier_prob
    z = b + rng.normal(size=(steps + 1, 2))
    z[hit] = rng.uniform(lo, hi, size=(int(hit.sum()), 2))
    tr = PartsTracker(task)
    tr.reset(ob([b + rng.normal(size=2)]), FAR, ZERO3)  # a first reading that is not an outlier
    reinit, unexplained = 0, 0
    for k in range(1, steps + 1):
        m, c = tr.step(ob([z[k]]), FAR, ZERO3)
        reinit += is_reinit(c[0], task.part_meas_cov)
        e = z[k] - m[0]
        unexplained += float(e @ e) > LOST_NIS  # (P ≪ R late on: the NIS is ~|e|²/R)
    assert reinit == 0
    assert unexplained > 0.8 * hit.sum()  # the outliers were there and were not explained
    assert np.linalg.norm(m[0] - b) < 4.0 / math.sqrt(0.9 * steps)  # ~4 posterior sd


# ------------------------------------------------------------------ g. prob_within_disk
@pytest.mark.parametrize("sd", [0.05, 0.3, 1.0, 3.0])
@pytest.mark.parametrize("dist", [0.0, 0.1, 0.4, 0.99, 1.5, 3.0])
def test_prob_within_disk_isotropic_equals_noncentral_chi2(sd, dist):
    radius = 1.0
    centre = np.array([3.0, -2.0])
    mean = centre + dist * np.array([0.6, 0.8])
    p = prob_within_disk(mean[None], (sd**2 * np.eye(2))[None], centre, radius)[0]
    ref = stats.ncx2.cdf(radius**2 / sd**2, 2, dist**2 / sd**2)
    tol = 1e-5 if dist < radius else 1e-3
    assert abs(p - ref) < tol, (p, ref)


@pytest.mark.parametrize(
    ("cov", "offset", "radius"),
    [
        ([[1.0, 0.6], [0.6, 0.5]], [0.3, -0.2], 1.0),
        ([[0.02, 0.0], [0.0, 2.0]], [0.5, 0.5], 0.8),
        ([[0.3, -0.25], [-0.25, 0.3]], [1.2, 0.4], 1.0),  # mean outside
        ([[4.0, 1.0], [1.0, 0.5]], [-2.0, 1.0], 2.5),
        ([[1e-4, 0.0], [0.0, 1e-4]], [0.24, 0.0], 0.25),  # a sharp belief near the edge
    ],
)
def test_prob_within_disk_anisotropic_against_monte_carlo(cov, offset, radius):
    rng = np.random.default_rng(7)
    cov, centre = np.array(cov), np.array([10.0, 10.0])
    mean = centre + np.array(offset)
    p = prob_within_disk(mean[None], cov[None], centre, radius)[0]
    draws = 10**6
    x = rng.multivariate_normal(mean, cov, size=draws)
    frac = float(np.mean(np.sum((x - centre) ** 2, axis=1) <= radius**2))
    se = math.sqrt(max(frac * (1 - frac), 1.0 / draws) / draws)
    assert abs(p - frac) < 5 * se, (p, frac, se)


def test_prob_within_disk_batched_and_point_mass():
    centre = np.array([1.0, 2.0])
    # inside, on the boundary (exact in binary), inside, outside
    means = np.array([[1.0, 2.0], [1.25, 2.0], [1.1, 2.2], [1.3, 2.0]])
    covs = np.zeros((4, 2, 2))
    covs[1] = 1e-13 * np.eye(2)  # below the point-mass threshold
    p = prob_within_disk(means, covs, centre, 0.25)
    assert p.tolist() == [1.0, 1.0, 1.0, 0.0]
    # the batched result equals one-by-one (and a per-row centre broadcasts)
    covs2 = np.array([np.eye(2) * 0.01, [[0.02, 0.01], [0.01, 0.03]], np.eye(2), np.eye(2) * 4])
    batched = prob_within_disk(means, covs2, np.tile(centre, (4, 1)), 0.5)
    for i in range(4):
        assert batched[i] == prob_within_disk(means[i], covs2[i], centre, 0.5)[0]
    assert np.all((batched >= 0) & (batched <= 1))


def test_prob_within_disk_rejects_bad_input():
    good_m, good_c = np.zeros((2, 2)), np.stack([np.eye(2)] * 2)
    with pytest.raises(ValueError):
        prob_within_disk(np.zeros((2, 3)), good_c, [0.0, 0.0], 1.0)
    with pytest.raises(ValueError):
        prob_within_disk(good_m, np.stack([np.eye(2)] * 3), [0.0, 0.0], 1.0)
    with pytest.raises(ValueError):
        prob_within_disk(good_m, np.zeros((2, 3, 3)), [0.0, 0.0], 1.0)
    for radius in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="radius"):
            prob_within_disk(good_m, good_c, [0.0, 0.0], radius)


def test_resolution_sd_is_where_the_centred_belief_reaches_the_probability():
    for radius, prob in ((0.25, 0.95), (1.0, 0.5), (2.0, 0.999)):
        sd = resolution_sd(radius, prob)
        p = prob_within_disk([[0.0, 0.0]], [sd**2 * np.eye(2)], [0.0, 0.0], radius)[0]
        assert p == pytest.approx(prob, abs=1e-9)
        assert stats.chi2.cdf(radius**2 / sd**2, 2) == pytest.approx(prob, abs=1e-12)
    for prob in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="prob"):
            resolution_sd(1.0, prob)
