"""The controller's placement and stop rules (baselines.nav, DESIGN.md "The placement rule")."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.nav import NavigationController
from estimators.base import Estimate
from parts_env.env import PartsRearrangeEnv
from parts_env.spaces import split_observation


def _setup(p: int = 2):
    env = PartsRearrangeEnv(n_parts=p, noise="none")
    obs, _ = env.reset(seed=3)
    return env, obs, env.unwrapped.task


def _estimate(task, parts, cov=None, robot=None):
    p = task.n_parts
    robot = np.array([2.0, 2.0, 0.0]) if robot is None else robot
    cov = np.zeros((p, 2, 2)) if cov is None else cov
    return Estimate(
        robot_mean=robot,
        robot_cov=1e-6 * np.eye(3),
        parts_mean=np.asarray(parts, dtype=float),
        parts_cov=np.asarray(cov, dtype=float),
    )


def _obs_holding(obs, task, held):
    """The observation with the gripper closed on part ``held``."""
    flat = obs["observation"].copy()
    flat[3] = 1.0
    flat[4 : 4 + task.n_parts] = 0.0
    flat[4 + held] = 1.0
    return {**obs, "observation": flat}


@pytest.mark.parametrize("eps", [1e-6, 1e-3])
def test_rule_is_exact_on_a_point_mass_belief(eps):
    """Fed the truth (zero covariance) a part is placed iff it is within goal_tol."""
    _env, obs, task = _setup(2)
    goals = task.goals_array
    unit = np.array([0.6, 0.8])
    inside = goals + (task.goal_tol - eps) * unit
    outside = goals + (task.goal_tol + eps) * unit
    ctrl = NavigationController()
    ctrl.reset(obs, task)
    ctrl.act(_estimate(task, inside), obs)
    np.testing.assert_array_equal(ctrl.place_probs, [1.0, 1.0])
    assert ctrl.done and not ctrl.gave_up
    ctrl.reset(obs, task)
    mixed = np.stack([inside[0], outside[1]])
    ctrl.act(_estimate(task, mixed), obs)
    np.testing.assert_array_equal(ctrl.place_probs, [1.0, 0.0])
    assert not ctrl.done and ctrl.target == 1 and ctrl.phase == "engage"


def test_uncertain_parts_are_pending_and_the_controller_waits():
    """A belief centred on the goal but too wide to confirm is pending: with nothing else
    to do the controller with idle="wait" holds still (phase "wait"), and is done once the
    belief sharpens."""
    _env, obs, task = _setup(2)
    goals = task.goals_array
    sd = 0.2
    wide = np.broadcast_to(sd**2 * np.eye(2), (2, 2, 2)).copy()
    ctrl = NavigationController(idle="wait")
    ctrl.reset(obs, task)
    ctrl.act(_estimate(task, goals, wide), obs)
    p_in = 1 - np.exp(-(task.goal_tol**2) / (2 * sd**2))  # Rayleigh CDF at the centre
    np.testing.assert_allclose(ctrl.place_probs, p_in, atol=1e-6)
    assert ctrl.phase == "wait" and not ctrl.done
    sharp = np.broadcast_to(0.05**2 * np.eye(2), (2, 2, 2)).copy()
    ctrl.act(_estimate(task, goals, sharp), obs)
    assert ctrl.done


def test_a_sharp_belief_off_the_goal_is_doubted_and_taken():
    """Sharp enough to confirm a placement (sd below resolution_sd) and still P < keep_prob:
    the part is taken again even though P is above doubt_prob."""
    _env, obs, task = _setup(1)
    goal = task.goals_array[0]
    ctrl = NavigationController(idle="wait")  # a pending part is then left alone
    ctrl.reset(obs, task)
    cov = (0.08**2 * np.eye(2))[None]
    ctrl.act(_estimate(task, [goal + np.array([0.27, 0.0])], cov), obs)
    assert 0.05 < ctrl.place_probs[0] < 0.5
    assert ctrl.target == 0 and ctrl.phase == "engage"
    # the same mean with a wide belief is pending instead (P above doubt_prob, not sharp)
    ctrl.reset(obs, task)
    ctrl.act(_estimate(task, [goal + np.array([0.27, 0.0])], (0.3**2 * np.eye(2))[None]), obs)
    assert ctrl.place_probs[0] > 0.05 and ctrl.phase == "wait"


def test_literal_rule_uses_the_mean_with_hysteresis():
    _env, obs, task = _setup(1)
    goal = task.goals_array[0]
    wide = (1.0 * np.eye(2))[None]  # ignored by the literal rule
    ctrl = NavigationController(placement="literal")
    ctrl.reset(obs, task)
    ctrl.act(_estimate(task, [goal + np.array([0.2, 0.0])], wide), obs)
    assert ctrl.done
    ctrl.reset(obs, task)
    ctrl.act(_estimate(task, [goal + np.array([0.3, 0.0])], wide), obs)
    assert not ctrl.done and ctrl.target == 0


def test_give_up_after_max_attempts():
    """A part released max_attempts times and then doubted is given up; the controller stops
    and says so (the harness records the outcome give_up)."""
    _env, obs, task = _setup(1)
    goal = task.goals_array[0]
    ctrl = NavigationController(max_attempts=1)
    ctrl.reset(obs, task)
    held = _obs_holding(obs, task, 0)
    robot = np.r_[goal - [2.2, 0.0], 0.0]
    ctrl.act(_estimate(task, [goal], robot=robot), held)  # carried part on its goal: release
    assert ("release" in [e[1] for e in ctrl.events]) and not ctrl.done
    far = goal + np.array([1.5, 0.0])
    ctrl.act(_estimate(task, [far], robot=robot), obs)  # doubted after one attempt
    assert ctrl.gave_up and ctrl.given_up == {0} and ctrl.done
    split = split_observation(obs["observation"], 1)
    assert split.held is None


@pytest.mark.parametrize(
    "kwargs",
    [
        {"placement": "belieff"},
        {"place_prob": 1.0},
        {"doubt_prob": 0.6},
        {"keep_prob": 0.99},
        {"resolve_fraction": 0.0},
        {"max_attempts": 0},
        {"max_attempts": 2.5},
        {"hold_gap": float("nan")},
        {"grasp_gap": -1.0},
    ],
)
def test_bad_arguments_name_the_value(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        NavigationController(**kwargs)


def test_suite_policy_defaults_reach_the_controller():
    """[policy_defaults] go to a policy class that takes them; the method's own kwargs win;
    a policy that does not take a default never receives it."""
    from leaderboard.methods import build_policy

    ctrl = build_policy("nav", {}, defaults={"placement": "literal"})
    assert ctrl.placement == "literal"
    ctrl = build_policy("nav", {"placement": "belief"}, defaults={"placement": "literal"})
    assert ctrl.placement == "belief"
    spec = "tests.test_placement:NoKeywords"
    obj = build_policy(spec, {}, defaults={"placement": "literal"}, isolate=False)
    assert type(obj).__name__ == "NoKeywords"  # built without the suite's default
    remote = build_policy(spec, {}, defaults={"placement": "literal"})  # in its own process
    assert type(remote).__name__ == "RemotePolicy"  # built there, again without the default


class NoKeywords:
    """A third-party policy without keywords (the suite default must not reach it)."""

    def reset(self, obs, task):
        pass

    def act(self, estimate, obs):
        return np.zeros(4, dtype=np.float32)


def test_every_shipped_suite_states_its_placement_rule():
    from leaderboard.suites import list_suites, load_suite

    for name in list_suites():
        suite = load_suite(name)
        assert suite.policy_defaults.get("placement") in ("belief", "literal"), name


def test_a_suite_without_a_bound_records_no_crlb_gap(tmp_path):
    """``bound = "none"`` (robust-v3, rl-v1) is honoured: no crlb_gap of any kind; the same
    episode under ``bound = "env"`` has one (so the test fails if the key stops mattering)."""
    import dataclasses

    from leaderboard.evaluate import evaluate_episode
    from leaderboard.records import MethodSpec
    from leaderboard.suites import load_suite

    suite = load_suite("filters-v3", quick=True)
    episode = suite.episodes()[0]
    method = MethodSpec(estimator="kalman")
    with_bound = evaluate_episode(method, dataclasses.replace(episode, bound="env"))
    without = evaluate_episode(method, dataclasses.replace(episode, bound="none"))
    assert "crlb_gap" in with_bound and "crlb_gap_parts" in with_bound
    assert not {"crlb_gap", "crlb_gap_free", "crlb_gap_parts"} & set(without)
    assert with_bound["rmse_robot"] == without["rmse_robot"]


def test_prob_within_disk_far_from_the_boundary_is_zero_or_one(monkeypatch):
    """Beyond SURE_SD sds of the boundary the shortcut's 0 / 1 agree with the ray quadrature
    run without it (to 1e-15), and just inside the cut-off the quadrature still runs."""
    import estimators.belief as belief

    rng = np.random.default_rng(3)
    n = 200
    a = rng.normal(size=(n, 2, 2)) * 0.1
    cov = a @ np.swapaxes(a, 1, 2) + 1e-4 * np.eye(2)
    sd = np.sqrt(np.linalg.eigvalsh(cov)[:, 1])
    u = rng.normal(size=(n, 2))
    u /= np.linalg.norm(u, axis=1)[:, None]
    k = rng.choice([-9.5, -9.01, -8.9, 8.9, 9.01, 9.5], size=n)
    mean = (0.25 + k * sd)[:, None] * u  # k sds outside (> 0) or inside (< 0) the boundary
    mean[k < 0] = np.clip(mean[k < 0], -0.2, 0.2)  # stay inside the disk of radius 0.25
    fast = belief.prob_within_disk(mean, cov, np.zeros(2), 0.25)
    monkeypatch.setattr(belief, "SURE_SD", np.inf)
    slow = belief.prob_within_disk(mean, cov, np.zeros(2), 0.25)
    np.testing.assert_allclose(fast, slow, atol=1e-15, rtol=0)
    assert np.any(fast == 0.0) and np.any((fast > 0.0) & (fast < 1e-6))
