"""The grasp-outcome measurement (estimators/grasp.py), each piece against an independent
reference: the env's own grasp rule (parts_env.geometry.grasp_candidate) on exact and on
Monte-Carlo part positions, importance sampling of the reweighted Gaussian, and the particle
filter against the Kalman filter's moment matching on the same episode step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators.base import make_estimator
from estimators.grasp import (
    GRASP_FLOOR,
    check_grasp_update,
    grasp_attempt,
    grasp_log_likelihood,
    grasp_moment_update,
    grasp_zone_probability,
)
from estimators.noise import PoseNoise
from estimators.particle import ParticleFilter
from parts_env.geometry import grasp_candidate, wrap_angle
from parts_env.task import make_task

TASK = make_task(2, noise="medium")
# part 0 straight ahead of the origin pose at a gap of 0.25; part 1 far away
PARTS = np.array([[TASK.robot_part_contact[0] + 0.25, 0.0], [8.0, 8.0]])


def _in_zone(pose: np.ndarray, parts: np.ndarray, j: int) -> bool:
    """Part ``j`` in the zone by the env's rule, with the other parts moved out of reach."""
    far = np.array([[1e6, 1e6]] * len(parts))
    far[j] = parts[j]
    return grasp_candidate(pose, far, TASK) == j


def test_point_mass_beliefs_give_the_envs_zone_indicator():
    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [rng.uniform(-1.5, 1.5, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(-1, 1, 400)]
    )
    prob = grasp_zone_probability(poses, PARTS, np.zeros((2, 2, 2)), TASK)
    want = np.array([[_in_zone(p, PARTS, j) for p in poses] for j in range(2)], dtype=float)
    assert want[0].sum() > 20 and (1 - want[0]).sum() > 20  # both sides sampled
    np.testing.assert_array_equal(prob, want)


@pytest.mark.parametrize("sd", [0.05, 0.15])
def test_zone_probability_matches_monte_carlo_of_the_envs_rule(sd):
    """First order in the part's spread: within 0.015 of the exact probability at sd 0.05,
    0.03 at 0.15, over poses on and off the zone's edges."""
    rng = np.random.default_rng(1)
    cov = np.array([[sd**2, 0.3 * sd**2], [0.3 * sd**2, 0.7 * sd**2]])
    poses = np.array(
        [[0.0, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, math.radians(28)],
         [0.1, 0.9, -0.3], [-0.3, -0.5, 0.4], [0.25, 0.1, 0.5]]
    )  # fmt: skip
    samples = rng.multivariate_normal(PARTS[0], cov, size=40_000)
    c = TASK.robot_part_contact[0]
    got = grasp_zone_probability(poses, PARTS, np.stack([cov, cov]), TASK)[0]
    for pose, g in zip(poses, got, strict=True):
        d = samples - pose[:2]
        gap = np.hypot(d[:, 0], d[:, 1]) - c
        bearing = np.abs(wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2]))
        exact = np.mean((gap <= TASK.grasp_reach) & (bearing <= TASK.grasp_half_angle))
        assert abs(g - exact) < (0.015 if sd < 0.1 else 0.03), (pose, g, exact)


def test_log_likelihood_of_both_outcomes_and_its_floor():
    poses = np.array([[0.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])  # in the zone of part 0; far
    cov = np.zeros((2, 2, 2))
    taken = grasp_log_likelihood(poses, PARTS, cov, TASK, 0)
    none = grasp_log_likelihood(poses, PARTS, cov, TASK, None)
    np.testing.assert_allclose(np.exp(taken), [1.0, GRASP_FLOOR])
    np.testing.assert_allclose(np.exp(none), [GRASP_FLOOR, 1.0])
    with pytest.raises(ValueError, match=r"part index in \[0, 2\)"):
        grasp_log_likelihood(poses, PARTS, cov, TASK, 2)


def test_attempt_is_a_closing_from_open():
    close, open_ = np.array([0, 0, 0, 1.0]), np.array([0, 0, 0, -1.0])
    assert grasp_attempt(close, False, 1) == (True, 1)
    assert grasp_attempt(close, False, None) == (True, None)
    assert grasp_attempt(close, True, 1) == (False, None)  # already closed: no grasp
    assert grasp_attempt(open_, False, None) == (False, None)
    assert grasp_attempt(None, False, 1) == (False, None)  # command withheld


def test_grasp_update_must_be_a_bool():
    assert check_grasp_update(True) is True
    with pytest.raises(TypeError, match="grasp_update must be True or False, got 'false'"):
        check_grasp_update("false")
    with pytest.raises(TypeError, match="grasp_update"):
        make_estimator("kalman", grasp_update=1)


@pytest.mark.parametrize("taken", [None, 0])
def test_moment_update_matches_importance_sampling(taken):
    mean = np.array([-0.2, 0.15, 0.1])
    cov = np.array([[0.16, 0.03, 0.0], [0.03, 0.2, 0.01], [0.0, 0.01, 0.02]])
    pcov = np.stack([np.diag([0.04, 0.02]), np.diag([0.04, 0.02])])
    got_m, got_c = grasp_moment_update(mean, cov, PARTS, pcov, TASK, taken)
    rng = np.random.default_rng(2)
    x = rng.multivariate_normal(mean, cov, size=400_000)
    w = np.exp(grasp_log_likelihood(x, PARTS, pcov, TASK, taken))
    w /= w.sum()
    ref_m = w @ x
    ref_c = ((x - ref_m) * w[:, None]).T @ (x - ref_m)
    np.testing.assert_allclose(got_m, ref_m, atol=3e-3)
    np.testing.assert_allclose(got_c, ref_c, atol=3e-3)
    # the outcome moves the belief the way the geometry says: a failed closing pushes the
    # pose back from part 0 (it was too far in), a grasp pulls it into the zone
    ahead = got_m[0] - mean[0]
    assert ahead < -0.02 if taken is None else ahead > 0.02


@pytest.mark.parametrize("taken", [None, 0])
def test_reweighted_particles_have_the_moment_updates_moments(taken):
    """The grasp factor alone, two ways: a 50,000-particle cloud drawn from a Gaussian and
    reweighted, against the Gauss–Hermite moments of the same Gaussian (sampling error of
    the cloud: about 0.005)."""
    task = make_task(2, noise="low")
    pf = ParticleFilter(50_000, PoseNoise.from_task(task), backend="numpy")
    pf.reset(np.array([[-0.1, 0.05, 0.05]]), [np.random.default_rng(6)])
    x = pf.x[0].T
    mean, cov = x.mean(axis=0), np.cov(x.T)
    pcov = np.stack([np.diag([0.01, 0.02])] * 2)
    pf.reweight(grasp_log_likelihood(x, PARTS, pcov, task, taken)[None, :])
    w = np.exp(pf.logw[0])
    pm = w @ x
    pc = ((x - pm) * w[:, None]).T @ (x - pm)
    km, kc = grasp_moment_update(mean, cov, PARTS, pcov, task, taken)
    np.testing.assert_allclose(pm, km, atol=0.008)
    np.testing.assert_allclose(pc, kc, atol=0.008)


def test_reweight_adds_the_log_likelihood_and_renormalises():
    pf = ParticleFilter(50, PoseNoise(np.eye(3), np.eye(3)), backend="numpy")
    pf.reset(np.zeros((1, 3)), [np.random.default_rng(3)])
    ll = np.random.default_rng(4).normal(size=(1, 50))
    before = pf.logw.copy()
    pf.reweight(ll)
    want = before + ll
    want -= np.log(np.exp(want).sum())
    np.testing.assert_allclose(pf.logw, want, atol=1e-12)
    with pytest.raises(ValueError, match=r"loglik must have shape \(1, 50\)"):
        pf.reweight(np.zeros(50))
    with pytest.raises(ValueError, match="finite"):
        pf.reweight(np.full((1, 50), -np.inf))


def _obs(robot, parts, closed, held):
    hot = np.zeros(2)
    if held is not None:
        hot[held] = 1.0
    flat = np.concatenate([robot, [float(closed)], hot, np.asarray(parts).ravel()])
    return {"observation": flat.astype(np.float32)}


@pytest.mark.parametrize("held", [None, 0])
def test_particle_filter_agrees_with_the_kalman_moment_update(held):
    """One closing step with the same readings: opt-pf (N = 20,000) against kalman. The
    model is linear-Gaussian but for the grasp factor, so the two differ only by the PF's
    sampling error and the KF's Gaussian approximation of the reweighted belief (a failed
    closing cuts the zone out of the prior: after the reading's update the exact posterior
    mean lies about 0.03 further back than the moment-matched one)."""
    robot0 = np.array([-0.1, 0.0, 0.0])
    obs0 = _obs(robot0, PARTS, False, None)
    step = np.array([0.0, 0.0, 0.0, 1.0])  # close the gripper, no motion
    obs1 = _obs(robot0, PARTS, True, held)
    means = {}
    for name, kw in (("kalman", {}), ("opt-pf", {"n_particles": 20_000, "backend": "numpy"})):
        with_grasp = make_estimator(name, grasp_update=True, **kw)
        without = make_estimator(name, **kw)
        for est in (with_grasp, without):
            est.reset(obs0, TASK, rng=np.random.default_rng(5))
        means[name] = (with_grasp.step(step, obs1).robot_mean, without.step(step, obs1).robot_mean)
    (kf_g, kf_0), (pf_g, pf_0) = means["kalman"], means["opt-pf"]
    np.testing.assert_allclose(pf_0, kf_0, atol=0.02)
    np.testing.assert_allclose(pf_g, kf_g, atol=0.04)
    for with_grasp, without in ((kf_g, kf_0), (pf_g, pf_0)):
        shift = with_grasp[0] - without[0]  # along the line of sight to part 0
        assert shift < -0.03 if held is None else shift > 0.1
        assert abs(with_grasp[1] - without[1]) < 0.01  # the lateral estimate stays
