"""The Gymnasium environment: API conformance, seeding, noise, errors, rewards, info."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import parts_env
from estimators.model import command_displacement
from parts_env.env import PartsRearrangeEnv
from parts_env.metrics import success
from parts_env.spaces import split_observation, velocity, velocity_scalar
from parts_env.task import NOISE_LEVELS, make_task

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
ENV_ID = "PartsRearrange-v2"
INFO_KEYS = {
    "is_success",
    "contacts",
    "touched",
    "grasped",
    "grasp_failed",
    "grasp_touch",
    "saturated",
    "cost",
}
CENTRE = {"robot": [15.0, 15.0, 0.0], "parts": [[4.0, 4.0]], "goals": [[24.0, 24.0]]}


def _rollout(env, seed: int, n: int, action_seed: int = 0):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [(obs, 0.0, False, False, info)]
    for _ in range(n):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        step = env.step(a)
        out.append(step)
        if step[2] or step[3]:
            break
    return out


# ---------------------------------------------------------------- conformance
@pytest.mark.parametrize("noise", list(NOISE_LEVELS))
@pytest.mark.parametrize("p", [1, 3, 6])
def test_gymnasium_check_env(p: int, noise: str) -> None:
    env = gym.make(ENV_ID, n_parts=p, noise=noise)
    assert env.spec is not None  # check_env re-makes it for every render mode
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("model", ["student_t", "outliers"])
def test_check_env_heavy_tailed(model: str) -> None:
    env = gym.make(ENV_ID, n_parts=3, noise_model=model)
    check_env(env.unwrapped)
    env.close()


def test_sb3_check_env() -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    for p in (1, 3, 6):
        for noise in ("none", "high"):
            env = gym.make(ENV_ID, n_parts=p, noise=noise)
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # SB3's advice counts as a failure here
                sb3_checker.check_env(env.unwrapped, warn=True)
            env.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(mode: str) -> None:
    envs = gym.make_vec(f"parts_env:{ENV_ID}", num_envs=2, vectorization_mode=mode, n_parts=2)
    obs, _ = envs.reset(seed=3)
    assert obs["observation"].shape == (2, 4 + 3 * 2)
    for _ in range(3):
        obs, r, _, _, _ = envs.step(envs.action_space.sample())
    assert r.shape == (2,)
    envs.close()


def test_make_without_import() -> None:
    code = (
        "import gymnasium as gym, sys\n"
        "assert 'parts_env' not in sys.modules\n"
        "env = gym.make('parts_env:PartsRearrange-v2', n_parts=2)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs['observation'].shape)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert res.returncode == 0, res.stderr
    assert "(10,)" in res.stdout


def test_registration_and_exports() -> None:
    assert ENV_ID in gym.registry
    spec = gym.registry[ENV_ID]
    assert spec.max_episode_steps is None
    assert parts_env.__version__ == "0.1.0"
    for name in ("Task", "make_task", "PartsRearrangeEnv", "Layout", "sample_layout"):
        assert hasattr(parts_env, name)
    env = gym.make(ENV_ID)
    assert env.unwrapped.n_parts == 6
    env.close()


# ---------------------------------------------------------------- determinism and streams
def test_same_seed_same_rollout_500_steps() -> None:
    a = _rollout(PartsRearrangeEnv(n_parts=4), seed=7, n=500)
    b = _rollout(PartsRearrangeEnv(n_parts=4), seed=7, n=500)
    assert len(a) == len(b)
    for (o1, r1, t1, u1, i1), (o2, r2, t2, u2, i2) in zip(a, b, strict=True):
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
        assert r1 == r2 and t1 == t2 and u1 == u2
        assert i1 == i2


def test_different_seeds_differ() -> None:
    env = PartsRearrangeEnv(n_parts=3)
    o1, _ = env.reset(seed=1)
    o2, _ = env.reset(seed=2)
    assert not np.array_equal(o1["desired_goal"], o2["desired_goal"])
    assert not np.array_equal(o1["observation"], o2["observation"])


def test_unseeded_reset_after_seeded_is_reproducible() -> None:
    env = PartsRearrangeEnv(n_parts=3)
    env.reset(seed=5)
    o1, _ = env.reset()
    env.reset(seed=5)
    o2, _ = env.reset()
    np.testing.assert_array_equal(o1["observation"], o2["observation"])


def test_streams_are_independent() -> None:
    # noise level only changes the measurement and actuation streams, never the layout
    quiet, noisy = PartsRearrangeEnv(n_parts=4, noise="none"), PartsRearrangeEnv(n_parts=4)
    oq, _ = quiet.reset(seed=11)
    on, _ = noisy.reset(seed=11)
    np.testing.assert_array_equal(oq["desired_goal"], on["desired_goal"])
    np.testing.assert_array_equal(quiet.true_state().parts, noisy.true_state().parts)
    np.testing.assert_array_equal(quiet.true_state().robot, noisy.true_state().robot)
    # the measurement model never shifts the actuation stream: same true trajectory
    g = PartsRearrangeEnv(n_parts=4, noise="high")
    t = PartsRearrangeEnv(n_parts=4, noise="high", noise_model="outliers")
    g.reset(seed=3)
    t.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        og = g.step(a)[0]
        ot = t.step(a)[0]
        np.testing.assert_array_equal(g.true_state().robot, t.true_state().robot)
        np.testing.assert_array_equal(g.true_state().parts, t.true_state().parts)
    assert not np.array_equal(og["observation"], ot["observation"])


def test_free_space_matches_actuation_stream() -> None:
    seed = 21
    env = PartsRearrangeEnv(n_parts=1, noise="medium")
    env.reset(seed=seed, options={"layout": CENTRE})
    task = env.unwrapped.task
    act = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
    std = np.sqrt(np.diag(task.proc_cov))
    rng = np.random.default_rng(0)
    for k in range(25):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        a[3] = -1.0
        centre = env.true_state().robot[:2] - 15.0
        if np.hypot(*centre) > 3.0:
            a[:2] = -centre / np.hypot(*centre)
        before = env.true_state().robot
        env.step(a)
        eta = std * act.standard_normal(3)
        v = a[:2].astype(float)
        v = v / max(1.0, float(np.hypot(*v)))
        turn = task.tau * task.max_turn_rate * float(a[2])
        expected = before + np.r_[task.tau * task.max_speed * v, turn] + eta
        # the filters' command model is the env's action decoding (two codes, one meaning)
        np.testing.assert_allclose(
            command_displacement(a, task), expected - before - eta, rtol=0, atol=1e-12
        )
        got = env.true_state().robot
        dth = np.angle(np.exp(1j * (got[2] - expected[2])))
        assert np.max(np.abs(got[:2] - expected[:2])) < 0.01 * task.step_length, k
        assert abs(dth) < 0.01 * task.step_length


# ---------------------------------------------------------------- noise and truth
def test_observation_noise_levels() -> None:
    for noise, exact in (("none", True), ("medium", False)):
        env = PartsRearrangeEnv(n_parts=3, noise=noise)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs = env.step(env.action_space.sample())[0]
        st = env.true_state()
        fields = split_observation(obs["observation"], 3)
        truth = np.concatenate([st.robot, st.parts.ravel()]).astype(np.float32)
        seen = np.concatenate([fields.robot, fields.parts.ravel()]).astype(np.float32)
        assert np.array_equal(seen, truth) == exact
        np.testing.assert_array_equal(obs["achieved_goal"], obs["observation"][7:])
        assert obs["observation"].dtype == np.float32


def test_measurement_variance_matches_task() -> None:
    env = PartsRearrangeEnv(n_parts=2, noise="high", noise_model="student_t")
    env.reset(
        seed=0,
        options={"layout": {**CENTRE, "parts": [[4, 4], [26, 4]], "goals": [[24, 24], [6, 24]]}},
    )
    errs = []
    for _ in range(2000):
        obs = env.step(np.zeros(4, dtype=np.float32))[0]
        st = env.true_state()
        errs.append(obs["achieved_goal"] - st.parts.ravel())
    var = np.var(np.array(errs), axis=0)
    assert np.allclose(var, 5.0, rtol=0.25)


def test_saturation_is_counted() -> None:
    env = PartsRearrangeEnv(n_parts=1, noise=400.0, sensor_margin=1.0)
    env.reset(seed=0)
    total = 0
    for _ in range(20):
        obs, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        total += info["saturated"]
        assert obs in env.observation_space
    assert total > 0


def test_no_info_value_holds_the_truth() -> None:
    env = PartsRearrangeEnv(n_parts=3, noise="none")
    _, info = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(50):
        st = env.true_state()
        truth = set(np.round(np.concatenate([st.robot, st.parts.ravel()]), 9).tolist())
        assert set(info) == INFO_KEYS

        def scan(v, truth=truth):
            if isinstance(v, dict):
                for x in v.values():
                    scan(x, truth)
            elif isinstance(v, (list, tuple)):
                for x in v:
                    scan(x, truth)
            elif isinstance(v, float):
                assert round(v, 9) not in truth or v in (0.0, 1.0)
            else:
                assert not isinstance(v, np.ndarray)

        scan(info)
        info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))[4]


def test_fresh_arrays_every_call() -> None:
    env = PartsRearrangeEnv(n_parts=2)
    o1, _ = env.reset(seed=0)
    o2 = env.step(np.zeros(4, dtype=np.float32))[0]
    for k in o1:
        assert o1[k] is not o2[k] and not np.shares_memory(o1[k], o2[k])
    assert not np.shares_memory(o2["observation"], o2["achieved_goal"])
    s1, s2 = env.true_state(), env.true_state()
    assert s1.parts is not s2.parts


# ---------------------------------------------------------------- rewards and episode end
def test_compute_reward_vectorised() -> None:
    for reward_type in ("dense", "sparse"):
        env = PartsRearrangeEnv(n_parts=3, reward_type=reward_type)
        obs, info = env.reset(seed=0)
        obs, r, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert isinstance(r, float)
        assert r == env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        ag = np.stack([obs["achieved_goal"], obs["desired_goal"]])
        dg = np.stack([obs["desired_goal"], obs["desired_goal"]])
        batch = env.compute_reward(ag, dg, [info, info])
        assert batch.shape == (2,) and batch.dtype == np.float32
        assert batch[0] == np.float32(r) and batch[1] == 0.0
        assert env.compute_reward(ag[None], dg[None], None).shape == (1, 2)
    env = PartsRearrangeEnv(n_parts=1)
    assert env.compute_reward(np.array([3.0, 4.0]), np.zeros(2), {}) == -5.0


# ---------------------------------------------------------------- the step's shortcuts, to the bit
def test_velocity_scalar_is_velocity_to_the_bit() -> None:
    """The step's float decoder gives :func:`velocity`'s bits, round the unit circle too."""
    task = make_task(2)
    rng = np.random.default_rng(0)
    ang = rng.uniform(-np.pi, np.pi, 300)
    cases = [*rng.uniform(-1, 1, (300, 3)).tolist(), [1.0, 0.0, 1.0], [-0.0, 0.0, -0.0]]
    cases += [[c, s, 0.5] for c, s in zip(np.cos(ang), np.sin(ang), strict=True)]
    cases += [[c * (1 + d), s * (1 + d), 0.1] for c, s in zip(np.cos(ang), np.sin(ang), strict=True)
              for d in (-1e-9, -1e-12, 1e-12)]  # fmt: skip
    for vx, vy, w in cases:
        want = [float(v).hex() for v in velocity(vx, vy, w, task)]
        got = velocity_scalar(vx, vy, w, task.max_speed, task.max_turn_rate)
        assert [v.hex() for v in got] == want, (vx, vy, w)


@pytest.mark.parametrize("reward_type", ["dense", "sparse"])
def test_step_reward_and_success_are_the_reference_to_the_bit(reward_type: str) -> None:
    """The step's reward is ``compute_reward``'s and its termination ``metrics.success``'s."""
    layout = {"robot": [15.0, 15.0, 0.0], "parts": [[8.0, 8.0], [22.0, 8.0]],
              "goals": [[8.1, 8.0], [22.0, 8.2]]}  # fmt: skip
    env = PartsRearrangeEnv(n_parts=2, noise="low", reward_type=reward_type)
    env.reset(seed=5, options={"layout": layout})
    rng = np.random.default_rng(1)
    for _ in range(60):
        a = (0.05 * rng.uniform(-1, 1, 4)).astype(np.float32)
        obs, r, term, _, info = env.step(a)
        ref = float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        assert r.hex() == ref.hex()
        assert term is success(env.true_state().parts, env.unwrapped.task)


def test_step_success_at_the_goal_tolerance() -> None:
    """The step's success test is ``metrics.success`` for offsets at and about ``goal_tol``."""
    env = PartsRearrangeEnv(n_parts=2, noise="none")
    tol = env.unwrapped.base_task.goal_tol
    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, 200)
    for k, a in enumerate(ang):
        r = tol * (1.0 + rng.choice([0.0, -1e-16, 1e-16, -1e-9, 1e-9, -1e-6, 1e-3, -0.5]))
        off = [r * np.cos(a), r * np.sin(a)] if k % 4 else [r, 0.0]
        layout = {"robot": [15.0, 15.0, 0.0], "parts": [[5.0 + off[0], 5.0 + off[1]], [25.0, 25.0]],
                  "goals": [[5.0, 5.0], [25.0, 25.0 + tol * (k % 3 == 0)]]}  # fmt: skip
        _, info = env.reset(options={"layout": layout})
        assert env.unwrapped._success() is info["is_success"]  # reset's is metrics.success


def test_float32_rounding_by_struct_is_numpys() -> None:
    """The reward's float32 rounding (``struct``'s C cast) is numpy's, ties to even too."""
    from parts_env.env import _F32

    rng = np.random.default_rng(4)
    f32 = rng.uniform(-200, 200, 2000).astype(np.float32).astype(np.float64)
    ulp = np.spacing(f32.astype(np.float32)).astype(np.float64)
    xs = [*rng.uniform(-200, 200, 2000), *(f32 + ulp / 2), *(f32 - ulp / 2), -0.0, 0.0, 1e-45]
    for x in xs:
        assert _F32.unpack(_F32.pack(float(x)))[0].hex() == float(np.float32(x)).hex()


def test_a_subclass_compute_reward_is_the_step_reward() -> None:
    class Shifted(PartsRearrangeEnv):
        def compute_reward(self, achieved_goal, desired_goal, info):  # type: ignore[no-untyped-def]
            return super().compute_reward(achieved_goal, desired_goal, info) - 1.0

    env = Shifted(n_parts=2)
    env.reset(seed=0)
    obs, r, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert (
        r
        == PartsRearrangeEnv.compute_reward(env, obs["achieved_goal"], obs["desired_goal"], info)
        - 1.0
    )


def test_observation_clip_is_numpys() -> None:
    """The readings' clip in Python floats is numpy's; a NaN goes to numpy's clip."""
    env = PartsRearrangeEnv(n_parts=3, sensor_margin=1.0)
    lo, hi = env.unwrapped._lo, env.unwrapped._hi
    rng = np.random.default_rng(2)
    for _ in range(200):
        xy = rng.uniform(-3.0, 33.0, 8)
        xy[rng.integers(8)] = rng.choice([lo[0], hi[1], -1.0, 31.0])  # ties with the bounds
        clipped, saturated = env.unwrapped._clip(xy.tolist())
        ref = np.minimum(np.maximum(xy.reshape(4, 2), lo), hi)
        assert np.array_equal(np.array(clipped), ref.reshape(-1))
        assert saturated == np.count_nonzero(ref != xy.reshape(4, 2))
    assert env.unwrapped._clip([np.nan] + [1.0] * 7) is None


@pytest.mark.parametrize("model", ["gaussian", "student_t"])
def test_prefetched_draws_are_the_per_step_draws(model: str) -> None:
    """The prefetched blocks of draws are the per-step draws of the same stream."""
    env = PartsRearrangeEnv(n_parts=2, noise="medium", noise_model=model)
    env.reset(seed=4)
    task = env.unwrapped.task
    sensor, act = (np.random.default_rng(s) for s in parts_env.env.env_streams(4)[1:])
    dof = task.student_t_dof

    def sensor_draw() -> list[float]:
        if model == "gaussian":
            return sensor.standard_normal(7).tolist()
        return (sensor.standard_t(dof, size=7) * np.sqrt((dof - 2.0) / dof)).tolist()

    sensor_draw()  # reset's reading
    for _ in range(150):  # across block boundaries
        assert env.unwrapped._draw("actuation") == act.standard_normal(3).tolist()
        assert env.unwrapped._draw("sensor") == sensor_draw()


def test_success_terminates_on_true_state() -> None:
    layout = {"robot": [15.0, 15.0, 0.0], "parts": [[5.0, 5.0]], "goals": [[5.1, 5.0]]}
    env = PartsRearrangeEnv(n_parts=1, noise="high")
    _, info = env.reset(seed=0, options={"layout": layout})
    assert info["is_success"]
    _, _, term, trunc, info = env.step(np.zeros(4, dtype=np.float32))
    assert term is True and trunc is False and info["is_success"] is True


def test_truncation_at_own_limit() -> None:
    env = PartsRearrangeEnv(n_parts=1, noise="none")
    env.reset(seed=0, options={"layout": CENTRE})
    limit = env.unwrapped.task.max_episode_steps
    assert limit == 800 + 500 * 1
    zero = np.zeros(4, dtype=np.float32)
    for k in range(limit):
        _, _, term, trunc, _ = env.step(zero)
        assert trunc is (k == limit - 1) and term is False


def test_task_after_reset_has_goals() -> None:
    env = PartsRearrangeEnv(n_parts=3, difficulty="hard")
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    assert task.goals is not None and task.difficulty == 30.0
    np.testing.assert_allclose(task.goals_array.ravel(), obs["desired_goal"], atol=1e-5)


def test_action_dtypes_accepted() -> None:
    """float64, float16 and list actions act as the float32 action of the same values."""
    values = [0.0, 0.5, -1.0, 1.0]

    def first_obs(action: object) -> np.ndarray:
        env = PartsRearrangeEnv(n_parts=1)
        env.reset(seed=0)
        obs, *_ = env.step(action)
        return obs["observation"]

    ref = first_obs(np.array(values, np.float32))
    for a in (np.array(values, np.float64), np.array(values, np.float16), values):
        np.testing.assert_array_equal(first_obs(a), ref)


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.array([np.nan, 0, 0, 0], dtype=np.float32), "finite"),
        (np.zeros(3, dtype=np.float32), r"shape \(4,\).*got shape \(3,\)"),
        (np.zeros((1, 4), dtype=np.float32), "shape"),
        (np.array([1.5, 0, 0, 0], dtype=np.float32), r"\[-1, 1\].*1\.5"),
        (np.array(["a", "b", "c", "d"]), "dtype"),
    ],
)
def test_bad_actions(action, match: str) -> None:
    env = PartsRearrangeEnv(n_parts=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_configurations() -> None:
    with pytest.raises(ValueError, match="noise variance"):
        PartsRearrangeEnv(noise=-1.0)
    with pytest.raises(ValueError, match="proc_var"):
        PartsRearrangeEnv(proc_var=-0.1)
    with pytest.raises(TypeError, match="valid are"):
        PartsRearrangeEnv(n_part=3)
    with pytest.raises(ValueError, match="reward_type"):
        PartsRearrangeEnv(reward_type="shaped")
    with pytest.raises(ValueError, match="render_mode"):
        PartsRearrangeEnv(render_mode="ansi")
    with pytest.raises(TypeError, match="either task"):
        PartsRearrangeEnv(task=make_task(2), tau=0.2)
    with pytest.raises(ValueError, match=r"difficulty 90.0 cannot be reached .* range"):
        PartsRearrangeEnv(n_parts=6, difficulty=90.0)
    with pytest.raises(ValueError, match="undefined for n_parts=1"):
        PartsRearrangeEnv(n_parts=1, difficulty="hard")
    env = PartsRearrangeEnv(n_parts=2)
    with pytest.raises(ValueError, match="overlap"):
        env.reset(
            options={
                "layout": {
                    "robot": [15, 15, 0],
                    "parts": [[5, 5], [5.5, 5]],
                    "goals": [[10, 10], [20, 20]],
                }
            }
        )
    with pytest.raises(ValueError, match="outside the workspace"):
        env.reset(
            options={
                "layout": {
                    "robot": [15, 15, 0],
                    "parts": [[5, 5], [9, 5]],
                    "goals": [[10, 10], [40, 20]],
                }
            }
        )
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"layuot": {}})
    with pytest.raises(RuntimeError, match="reset"):
        PartsRearrangeEnv(n_parts=1).step(np.zeros(4))


def test_task_argument() -> None:
    task = make_task(2, noise="low", tau=0.05)
    env = PartsRearrangeEnv(task=task)
    env.reset(seed=0)
    assert env.unwrapped.task.tau == 0.05 and env.metadata["render_fps"] == 20


# ---------------------------------------------------------------- rendering
class _Est:
    robot_mean = np.array([15.0, 15.0, 0.0])
    robot_cov = np.diag([1.0, 0.5, 0.1])
    parts_mean = np.array([[10.0, 10.0], [20.0, 20.0]])
    particles = np.random.default_rng(0).normal(15.0, 1.0, size=(50, 3))


def test_render_rgb_array_and_overlay() -> None:
    env = PartsRearrangeEnv(n_parts=2, render_mode="rgb_array")
    env.reset(seed=0)
    plain = env.render()
    assert plain is not None and plain.dtype == np.uint8 and plain.shape[2] == 3
    env.unwrapped.set_overlay(_Est())
    over = env.render()
    assert over is not None and over.shape == plain.shape and not np.array_equal(over, plain)
    env.step(np.array([0, 0, 0, 1], dtype=np.float32))
    assert env.render() is not None
    env.close()
    env.close()


def test_render_human_headless() -> None:
    env = PartsRearrangeEnv(n_parts=1, render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.step(np.zeros(4, dtype=np.float32))
    env.close()
    env.close()


def test_animation_frames_show_the_estimate_numbers_legend_and_step() -> None:
    """Issue 14, acceptance 2: a frame of ``run_episode(..., frames=...)`` with an estimator
    shows the estimate (particles, ellipses) — found by comparing with the frame without
    it — and the strip below the scene holds the legend and the step caption."""
    from gymnasium.wrappers import TimeLimit

    from baselines.nav import NavigationController
    from estimators import OptimalParticleEstimator
    from leaderboard.episode import run_episode
    from parts_env.rendering import _EST, _PARTICLE, STRIP

    def frames_of(estimator):
        env = TimeLimit(PartsRearrangeEnv(n_parts=3, noise="high", render_mode="rgb_array"), 8)
        frames: list[np.ndarray] = []
        run_episode(env, NavigationController(), estimator, seed=5, frames=frames,
                    frame_every=4, estimator_rng=np.random.default_rng(0))  # fmt: skip
        env.close()
        return frames

    with_est = frames_of(OptimalParticleEstimator(n_particles=100))
    without = frames_of(None)
    assert len(with_est) == len(without) == 3
    a, b = with_est[-1], without[-1]
    scene = a.shape[0] - STRIP

    def count(img: np.ndarray, colour: tuple[int, int, int]) -> int:
        return int(np.all(img[:scene] == colour, axis=-1).sum())

    assert count(a, _EST) > 100 and count(a, _PARTICLE) > 50  # ellipses, marks, particles
    assert count(b, _EST) == 0 and count(b, _PARTICLE) == 0
    # the strip: the legend in both (its estimate swatch too), a caption that changes
    assert np.any(np.all(b[scene:] == _EST, axis=-1))
    strip0, strip8 = with_est[0][scene:], with_est[-1][scene:]
    assert not np.array_equal(strip0, strip8)  # "step 0" vs "step 8"
    assert np.any(np.all(strip0 == _EST, axis=-1))  # the legend's estimate swatch


def test_mp4_of_20_steps_with_the_video_extra(tmp_path: Path) -> None:
    """Issue 14, acceptance 2: with the ``video`` extra, Gymnasium's ``RecordVideo`` and
    ``parts-bench episode --video`` write MP4 files (20 steps)."""
    pytest.importorskip("moviepy")
    import contextlib
    import io

    from gymnasium.wrappers import RecordVideo, TimeLimit

    from leaderboard.cli import main

    env = RecordVideo(
        TimeLimit(gym.make(ENV_ID, n_parts=2, render_mode="rgb_array"), 20),
        str(tmp_path / "rv"),
        episode_trigger=lambda i: True,
        disable_logger=True,
    )
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        done = term or trunc
    env.close()
    videos = list((tmp_path / "rv").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
    out = tmp_path / "run.mp4"
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main(["episode", "--parts", "1", "--noise", "none", "--seed", "1",
                   "--estimator", "kalman", "--video", str(out), "--gif-every", "1"])  # fmt: skip
    assert rc == 0 and out.stat().st_size > 1000
