"""crlb-v3's eq. 9 truth: bounds against a finite-difference Jacobian, PF near the bound."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from baselines.nav import NavigationController
from estimators import make_estimator
from leaderboard.eq9 import PER_STEP_KEYS, evaluate_eq9, simulate_eq9
from leaderboard.records import MethodSpec
from leaderboard.suites import load_suite
from parts_env.env import PartsRearrangeEnv


def _episode(noise: str, jacobian: str, seed: int = 3) -> dict:
    env = PartsRearrangeEnv(n_parts=3, difficulty="hard", noise=noise)
    env.reset(seed=seed)
    st, task = env.true_state(), env.task
    env.close()
    _, meas, act = np.random.SeedSequence(seed).spawn(3)
    return simulate_eq9(
        task,
        st.robot,
        st.parts,
        make_estimator("opt-pf", n_particles=100, motion="closed-loop"),
        meas_rng=np.random.default_rng(meas),
        act_rng=np.random.default_rng(act),
        estimator_rng=np.random.default_rng(seed),
        jacobian=jacobian,
    )


@pytest.mark.parametrize("noise", ["low", "high"])
def test_bound_matches_finite_difference_jacobian(noise: str) -> None:
    a = _episode(noise, "analytic")
    f = _episode(noise, "fd")
    assert a["sq_err"] == f["sq_err"]  # same truth, same filter: F̃ enters only the bound
    assert a["phase"] == f["phase"] and "move" in a["phase"]
    np.testing.assert_allclose(a["bound_full_sq"], f["bound_full_sq"], rtol=1e-4, atol=1e-9)


def test_truth_is_the_controllers_plan_and_pf_is_near_the_bound() -> None:
    r = _episode("medium", "analytic")
    assert r["success"] and r["steps"] == len(r["sq_err"]) - 1
    assert len(r["bound_full_sq"]) == len(r["sq_err"]) == len(r["seed_valid"])
    assert 0.8 < r["crlb_gap"] < 1.5
    # the seed's eq. 10 drops the process noise: it lies below the full bound
    full, seed = np.array(r["bound_full_sq"]), np.array(r["bound_seed_sq"])
    ok = np.array(r["seed_valid"])
    assert np.all(seed[ok] <= full[ok] + 1e-9)
    assert not ok.all()  # it breaks where the saturated law is singular (docs/MODEL.md §6.3)


def test_suite_episode_and_bad_methods() -> None:
    ep = load_suite("crlb-v3", quick=True).episodes()[0]
    out = evaluate_eq9(MethodSpec("nav", "kalman", {"motion": "closed-loop"}), ep)
    assert out["steps"] > 10 and out["kurtosis_excess"] is None
    assert ep.per_step and all(k in out for k in PER_STEP_KEYS)  # Figs 4-6 need them
    with pytest.raises(ValueError, match="policy must be 'nav'"):
        evaluate_eq9(MethodSpec("some.module:Policy", "kalman"), ep)
    with pytest.raises(ValueError, match="oracle"):
        evaluate_eq9(MethodSpec("nav", "oracle"), ep)


def test_withheld_command_reaches_no_estimator() -> None:
    """withheld-v2: every estimator step gets ``action=None``; a control-input filter is
    refused with a message that names the fix; the truth's command cannot be asked for; the
    records drop the per-step series (``per_step = false``)."""
    ep = load_suite("withheld-v2", quick=True).episodes()[0]
    assert ep.command == "withheld" and not ep.per_step
    seen: list = []
    inner = make_estimator("kalman", motion="random-walk")

    class Spy:
        motion = "random-walk"

        def reset(self, obs, task, *, rng):
            return inner.reset(obs, task, rng=rng)

        def step(self, action, obs):
            seen.append(action)
            return inner.step(action, obs)

    env = PartsRearrangeEnv(n_parts=3, difficulty="hard", noise="medium")
    env.reset(seed=ep.arrangement_seed)
    st, task = env.true_state(), env.task
    env.close()
    rngs = {
        "meas_rng": np.random.default_rng(1),
        "act_rng": np.random.default_rng(2),
        "estimator_rng": np.random.default_rng(3),
    }
    out = simulate_eq9(task, st.robot, st.parts, Spy(), **rngs)
    assert out["steps"] == len(seen) > 10 and all(a is None for a in seen)
    with pytest.raises(ValueError, match="no estimator may be handed it"):
        simulate_eq9(task, st.robot, st.parts, Spy(), **rngs, command="given")
    with pytest.raises(ValueError, match="withholds it"):
        evaluate_eq9(MethodSpec("nav", "opt-pf"), ep)
    for spec in ("kalman", "opt-pf"):
        kw = {"motion": "random-walk" if spec == "kalman" else "closed-loop"}
        got = evaluate_eq9(MethodSpec("nav", spec, kw), ep)
        assert got["steps"] > 10 and not any(k in got for k in PER_STEP_KEYS)


def test_closed_loop_map_is_the_belief_controllers() -> None:
    """A closed-loop filter is bound to the second controller (the belief's, stepped on the
    filter's estimate), never to the truth's; the replay check is tests/test_replay.py."""
    env = PartsRearrangeEnv(n_parts=3, difficulty="hard", noise="high")
    env.reset(seed=3)
    st, task = env.true_state(), env.task
    env.close()
    made: list[NavigationController] = []
    bound: list = []

    def controller() -> NavigationController:
        made.append(NavigationController())
        return made[-1]

    inner = make_estimator("kalman", motion="closed-loop")

    class Spy:
        motion = "closed-loop"

        def bind_closed_loop(self, fn):
            bound.append(fn)
            inner.bind_closed_loop(fn)

        def reset(self, obs, task, *, rng):
            return inner.reset(obs, task, rng=rng)

        def step(self, action, obs):
            return inner.step(action, obs)

    rng = np.random.default_rng
    simulate_eq9(
        task, st.robot, st.parts, Spy(), meas_rng=rng(0), act_rng=rng(1),
        estimator_rng=rng(2), max_steps=30, controller=controller,
    )  # fmt: skip
    assert len(made) == 2 and bound == [made[1].closed_loop_map]
    assert made[1].target is not None  # it planned: it was stepped on the estimate


def test_per_phase_summaries_match_the_per_step_series() -> None:
    r = _episode("medium", "analytic")
    ph = np.array(r["phase"])
    sq, full = np.array(r["sq_err"]), np.array(r["bound_full_sq"])
    assert r["rmse_engage"] == pytest.approx(np.sqrt(sq[ph == "engage"].mean()))
    assert r["rmse_move"] == pytest.approx(np.sqrt(sq[ph == "move"].mean()))
    assert r["bound_full_move"] == pytest.approx(np.sqrt(full[ph == "move"].mean()))
    ok = np.array(r["seed_valid"])
    assert r["bound_seed_valid"] == pytest.approx(np.sqrt(np.array(r["bound_seed_sq"])[ok].mean()))


def test_eq10_failures_are_classified() -> None:
    """Every step of eq. 10 is singular-F̃, overflowed, or valid; decayed ⊂ valid."""
    r = _episode("medium", "analytic")
    sing, over = r["seed_singular_steps"], r["seed_overflow_steps"]
    val, dec = r["seed_valid_steps"], r["seed_decayed_steps"]
    assert sing + over + val == len(r["phase"]) == r["steps"] + 1
    assert val == sum(r["seed_valid"]) and 0 <= dec <= val
    seed = np.sqrt(np.array(r["bound_seed_sq"]))[np.array(r["seed_valid"])]
    assert dec == int(np.sum(seed < 3e-6 * (1 + 1e-6)))


def test_plan_differs_counts_the_steps_the_two_plans_part() -> None:
    """``plan_differs``: 0 when the belief's controller sees the truth (noise-free readings,
    an estimate equal to them), positive when it plans on a noisy estimate."""
    env = PartsRearrangeEnv(n_parts=3, difficulty="hard", noise="high")
    env.reset(seed=3)
    st, task = env.true_state(), env.task
    env.close()
    rng = np.random.default_rng

    class Truthful:
        """Returns the noise-free reading as the estimate (a point mass)."""

        def reset(self, obs, task, *, rng):
            self._raw = make_estimator("raw")
            return self._raw.reset(obs, task, rng=rng)

        def step(self, action, obs):
            return self._raw.step(action, obs)

    exact = task.replace(meas_var=0.0, meas_var_heading=0.0)
    kw = {"act_rng": rng(1), "estimator_rng": rng(2), "max_steps": 200}
    same = simulate_eq9(exact, st.robot, st.parts, Truthful(), meas_rng=rng(0), **kw)
    assert same["plan_differs"] == 0.0 and same["steps"] > 50
    kw = {"act_rng": rng(1), "estimator_rng": rng(2), "max_steps": 200}
    noisy = simulate_eq9(
        task, st.robot, st.parts, make_estimator("kalman", motion="random-walk"),
        meas_rng=rng(0), **kw,
    )  # fmt: skip
    assert 0.0 < noisy["plan_differs"] <= 1.0


def test_every_estimate_is_checked_as_in_env_episodes() -> None:
    """The eq. 9 truth checks the estimator's output at reset and every step, as
    ``run_episode`` does: a bad estimate fails with the step and the field named."""
    inner = make_estimator("kalman", motion="random-walk")

    class Broken:
        motion = "random-walk"

        def __init__(self, bad_at: int) -> None:
            self.k, self.bad_at = 0, bad_at

        def reset(self, obs, task, *, rng):
            est = inner.reset(obs, task, rng=rng)
            return dataclasses.replace(est, robot_cov=-est.robot_cov) if self.bad_at == 0 else est

        def step(self, action, obs):
            self.k += 1
            est = inner.step(action, obs)
            if self.k == self.bad_at:
                est = dataclasses.replace(est, parts_mean=np.full_like(est.parts_mean, np.nan))
            return est

    env = PartsRearrangeEnv(n_parts=3, difficulty="hard", noise="medium")
    env.reset(seed=5)
    st, task = env.true_state(), env.task
    env.close()

    def run(bad_at: int) -> dict:
        rngs = [np.random.default_rng(i) for i in (1, 2, 3)]
        return simulate_eq9(
            task, st.robot, st.parts, Broken(bad_at),
            meas_rng=rngs[0], act_rng=rngs[1], estimator_rng=rngs[2], command="withheld",
        )  # fmt: skip

    with pytest.raises(ValueError, match=r"at step 0: .*robot_cov"):
        run(0)
    with pytest.raises(ValueError, match=r"at step 7: .*parts_mean"):
        run(7)
    assert run(-1)["steps"] > 10
