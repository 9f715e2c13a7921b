"""Physics: free-space exactness, interpenetration, contact onsets, gripper, fuzz."""

from __future__ import annotations

import numpy as np
import pytest

from parts_env.env import PartsRearrangeEnv
from parts_env.metrics import episode_collisions
from parts_env.physics import PhysicsParams, World, max_interpenetration
from parts_env.task import DIFFICULTY_LEVELS, NOISE_LEVELS, make_task

TOL_OVERLAP = 0.02  # 2 % of a unit radius


def _chol(task):
    return np.sqrt(np.diag(task.proc_cov))


# ---------------------------------------------------------------- free space
@pytest.mark.parametrize("held", [False, True])
def test_free_space_displacement_is_tau_u_plus_eta(held: bool) -> None:
    task = make_task(2, noise="medium")
    rng = np.random.default_rng(1)
    w = World(task, [15.0, 15.0, 0.0], [[17.4, 15.0], [1.5, 1.5]])
    if held:
        w.step([0.0, 0.0], 0.0, [0.0, 0.0, 0.0], True)
        assert w.held == 0
    std = _chol(task)
    checked = 0
    for _ in range(150):
        a = rng.uniform(-1, 1, 3)
        v = 6.0 * a[:2] / max(1.0, float(np.hypot(*a[:2])))
        centre = w.robot_pose()[:2] - 15.0
        if np.hypot(*centre) > 4.0:  # stay away from the walls
            v = -6.0 * centre / np.hypot(*centre)
        om = 3.0 * a[2]
        eta = std * rng.standard_normal(3)
        before = w.robot_pose()
        free = not w._in_contact()
        ev = w.step(v, om, eta, held)
        if not free or any(ev.contacts.values()):
            continue
        checked += 1
        err = w.robot_pose() - before - np.r_[task.tau * v, task.tau * om] - eta
        assert np.max(np.abs(err)) < 0.01 * task.step_length
    assert checked > 100


@pytest.mark.parametrize("held", [False, True])
def test_free_flight_is_exact_and_matches_every_substep(held: bool) -> None:
    """Between contacts the free flight moves the robot by exactly ``τu + η`` (1e-9) and the
    held part rigidly with it, and agrees with the world that runs all 100 substeps in pymunk
    (1e-9; 5e-3 with a carried part, whose arm that world's joint lets drift by up to 2e-3);
    no step of the run needs a pymunk substep."""
    task = make_task(2, noise="medium")
    rng = np.random.default_rng(7)
    # held: part 0 in the gripper; else far from the robot
    start = ([15.0, 15.0, 0.0], [[17.4, 15.0] if held else [3.0, 27.0], [1.5, 1.5]])
    fly = World(task, *start, PhysicsParams(free_flight=True))
    ref = World(task, *start, PhysicsParams(free_flight=False))
    if held:
        for w in (fly, ref):
            w.step([0.0, 0.0], 0.0, [0.0, 0.0, 0.0], True)
            assert w.held == 0
    std = _chol(task)
    calls = []
    for _ in range(120):
        a = rng.uniform(-1, 1, 3)
        v = 6.0 * a[:2] / max(1.0, float(np.hypot(*a[:2])))
        centre = fly.robot_pose()[:2] - 15.0
        if np.hypot(*centre) > 3.0:  # stay in the middle, far from the walls and part 1
            v = -6.0 * centre / np.hypot(*centre)
        om = 3.0 * a[2]
        eta = std * rng.standard_normal(3)
        before, part_before = fly.robot_pose(), fly.part_positions()[0]
        k, n = fly._free_substeps(float(v[0] + eta[0] / task.tau),
                                  float(v[1] + eta[1] / task.tau),
                                  float(om + eta[2] / task.tau))  # fmt: skip
        calls.append(k == n)
        fly.step(v, om, eta, held)
        ref.step(v, om, eta, held)
        err = fly.robot_pose() - before - np.r_[task.tau * v, task.tau * om] - eta
        assert np.max(np.abs(err)) < 1e-9
        if held:
            arm = np.hypot(*(fly.part_positions()[0] - fly.robot_pose()[:2]))
            assert abs(arm - np.hypot(*(part_before - before[:2]))) < 1e-12
            turn = fly.robot_pose()[2] - before[2]
            c, s = np.cos(turn), np.sin(turn)
            off = part_before - before[:2]
            want = fly.robot_pose()[:2] + np.array(
                [c * off[0] - s * off[1], s * off[0] + c * off[1]]
            )
            np.testing.assert_allclose(fly.part_positions()[0], want, atol=1e-9, rtol=0)
        # the substepped world's joint lets a carried part's arm drift (up to 2e-3 in this
        # run; the free flight keeps it to 1e-14); without one both worlds are exact
        tol = 5e-3 if held else 1e-9
        np.testing.assert_allclose(fly.robot_pose(), ref.robot_pose(), atol=tol, rtol=0)
        np.testing.assert_allclose(fly.part_positions(), ref.part_positions(), atol=tol, rtol=0)
    assert all(calls)


def test_free_flight_stops_short_of_a_contact() -> None:
    """A robot driving at a part: the free substeps end before the gap can close, the rest run
    in pymunk, and the push happens as in the world that runs every substep."""
    task = make_task(1, noise="none")
    start = ([10.0, 15.0, 0.0], [[12.5, 15.0]])  # gap 0.5, a full step is 0.6
    fly = World(task, *start, PhysicsParams(free_flight=True))
    ref = World(task, *start, PhysicsParams(free_flight=False))
    k, n = fly._free_substeps(6.0, 0.0, 0.0)
    # the gap less the margin, at 6 units/s, on the n-substep grid
    assert k == int((0.5 - 0.02) / 6.0 * n / task.tau) and 0 < k < n
    touching = 0
    for _ in range(3):
        ev_f = fly.step([6.0, 0.0], 0.0, [0.0, 0.0, 0.0], False)
        ev_r = ref.step([6.0, 0.0], 0.0, [0.0, 0.0, 0.0], False)
        assert ev_f.contacts == ev_r.contacts
        if fly._touching:  # in contact: no free flight
            touching += 1
            assert fly._free_substeps(6.0, 0.0, 0.0)[0] == 0
    assert touching > 0
    assert fly.part_positions()[0, 0] > 12.6  # pushed
    np.testing.assert_allclose(fly.part_positions(), ref.part_positions(), atol=0.02, rtol=0)


def test_held_part_keeps_relative_pose() -> None:
    task = make_task(1, noise="none")
    w = World(task, [15.0, 15.0, 0.3], [[15.0 + 2.3 * np.cos(0.3), 15.0 + 2.3 * np.sin(0.3)]])
    w.step([0, 0], 0.0, [0, 0, 0], True)
    assert w.held == 0

    def rel() -> np.ndarray:
        pose = w.robot_pose()
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = w.part_positions()[0] - pose[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    r0 = rel()
    for k in range(40):
        w.step([3.0 * np.cos(k / 5), 3.0 * np.sin(k / 5)], 3.0, [0, 0, 0], True)
    assert np.allclose(rel(), r0, atol=0.01)


# ---------------------------------------------------------------- interpenetration
def _worst_overlap(task, robot, parts, policy, n: int, seed: int = 0) -> float:
    w = World(task, robot, parts)
    rng = np.random.default_rng(seed)
    std = _chol(task)
    worst = [0.0]

    def probe() -> None:
        worst[0] = max(worst[0], max_interpenetration(w))

    for k in range(n):
        v, om, g = policy(k)
        w.step(v, om, std * rng.standard_normal(3), g, on_substep=probe)
    return worst[0]


def test_interpenetration_pushing_parts_into_wall() -> None:
    task = make_task(4, noise="medium")
    parts = [[7.0, 15.0], [10.0, 15.0], [13.0, 15.5], [16.0, 14.5]]
    worst = _worst_overlap(
        task, [4.0, 15.0, 0.0], parts, lambda k: (np.array([6.0, 0.0]), 0.0, False), 60
    )
    assert worst < TOL_OVERLAP


def test_interpenetration_hitting_walls() -> None:
    task = make_task(1, noise="medium")

    def pol(k: int):
        ang = (k // 20) * 2.3
        return 6.0 * np.array([np.cos(ang), np.sin(ang)]), 0.0, False

    assert _worst_overlap(task, [15.0, 15.0, 0.0], [[3.0, 3.0]], pol, 120) < TOL_OVERLAP


def test_interpenetration_swinging_a_held_part() -> None:
    task = make_task(3, noise="medium")

    def pol(k: int):
        if k < 2:
            return np.zeros(2), 0.0, True
        ang = (k // 30) * 1.7
        return 6.0 * np.array([np.cos(ang), np.sin(ang)]), 3.0 * (1 if (k // 15) % 2 else -1), True

    parts = [[17.3, 15.0], [20.0, 18.0], [11.0, 13.0]]
    assert _worst_overlap(task, [15.0, 15.0, 0.0], parts, pol, 150) < TOL_OVERLAP


# ---------------------------------------------------------------- scripted contacts
def _env(layout, p: int) -> PartsRearrangeEnv:
    env = PartsRearrangeEnv(n_parts=p, noise="none")
    env.reset(seed=0, options={"layout": layout})
    return env


def _run(env, actions):
    infos = [env.step(np.asarray(a, dtype=np.float32))[4] for a in actions]
    return infos


def _sum(infos, kind):
    return sum(i["contacts"][kind] for i in infos)


def test_one_robot_part_onset_while_pushing() -> None:
    layout = {"robot": [5.0, 15.0, 0.0], "parts": [[9.0, 15.0]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)
    infos = _run(env, [[1.0, 0.0, 0.0, -1.0]] * 20)  # push the part 2.6 units further
    assert _sum(infos, "robot_part") == 1
    assert _sum(infos, "part_part") == 0 and _sum(infos, "wall") == 0
    onset = next(i for i in infos if i["contacts"]["robot_part"])
    assert onset["touched"] == [0] and onset["cost"] == 1.0
    assert env.true_state().parts[0, 0] > 10.0  # the part moved
    assert episode_collisions(infos)[0] == 1


def test_one_part_part_onset() -> None:
    layout = {
        "robot": [5.0, 15.0, 0.0],
        "parts": [[8.5, 15.0], [12.0, 15.0]],
        "goals": [[20.0, 20.0], [20.0, 24.0]],
    }
    env = _env(layout, 2)
    infos = _run(env, [[1.0, 0.0, 0.0, -1.0]] * 6 + [[0.0, 0.0, 0.0, -1.0]] * 10)
    assert _sum(infos, "robot_part") == 1
    assert _sum(infos, "part_part") == 1
    assert _sum(infos, "wall") == 0
    assert episode_collisions(infos)[0] == 2


def test_one_wall_onset() -> None:
    layout = {"robot": [26.0, 15.0, 0.0], "parts": [[5.0, 5.0]], "goals": [[10.0, 10.0]]}
    env = _env(layout, 1)
    infos = _run(env, [[1.0, 0.0, 0.0, -1.0]] * 15)  # drive into the wall and keep pushing
    assert _sum(infos, "wall") == 1
    assert episode_collisions(infos) == (
        0,
        {"robot_part": 0, "held_part": 0, "part_part": 0, "wall": 1, "grasp_touch": 0},
    )
    assert infos[-1]["cost"] == 0.0
    assert env.true_state().robot[0] <= 29.0 + 0.02  # stopped at the wall


def test_grasp_and_carry() -> None:
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[12.3, 15.0]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)
    obs, _, _, _, info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))
    assert info["grasped"] == 0 and not info["grasp_failed"] and info["grasp_touch"] == 0
    assert obs["observation"][3] == 1.0 and obs["observation"][4] == 1.0
    st = env.true_state()
    assert st.held == 0 and st.gripper_closed
    for _ in range(10):
        env.step(np.array([1.0, 0.0, 0.0, 1.0], dtype=np.float32))
    st2 = env.true_state()
    assert np.allclose(st2.parts[0] - st2.robot[:2], st.parts[0] - st.robot[:2], atol=1e-3)
    assert st2.robot[0] == pytest.approx(10.0 + 10 * 0.6, abs=1e-6)
    obs, _, _, _, info = env.step(np.array([0, 0, 0, -1], dtype=np.float32))
    assert env.true_state().held is None and obs["observation"][3] == 0.0
    # the released part stays where it is (floor friction)
    before = env.true_state().parts[0].copy()
    _run(env, [[-1.0, 0.0, 0.0, -1.0]] * 3)
    assert np.allclose(env.true_state().parts[0], before, atol=1e-6)


def test_failed_grasp() -> None:
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[10.0, 18.0]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)  # the part is in reach (gap 1.0 > 0.5: no) -> nothing
    info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4]
    assert info["grasp_failed"] and info["grasped"] is None
    assert env.true_state().gripper_closed and env.true_state().held is None
    # staying closed does not retry
    info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4]
    assert not info["grasp_failed"]


def test_bearing_outside_gripper_cone_fails() -> None:
    # in reach (gap 0.3) but at 90 degrees from the heading
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[10.0, 17.3]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)
    info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4]
    assert info["grasp_failed"]


def test_grasp_takes_nearest_in_cone() -> None:
    layout = {
        "robot": [10.0, 15.0, 0.0],
        "parts": [[12.18, 16.11], [11.99, 14.07]],
        "goals": [[20.0, 20.0], [20.0, 24.0]],
    }
    env = _env(layout, 2)
    info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4]
    gaps = np.hypot(*(np.array(layout["parts"]) - [10.0, 15.0]).T) - 2.0
    assert np.all(gaps <= 0.5)
    assert info["grasped"] == int(np.argmin(gaps)) == 1


def test_grasp_touch_is_not_a_collision() -> None:
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[13.0, 15.0]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)
    infos = _run(env, [[1.0, 0.0, 0.0, -1.0]] * 3)  # touch (and push a little)
    assert _sum(infos, "robot_part") == 1
    infos.append(env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4])  # grasp while touching
    assert infos[-1]["grasped"] == 0 and infos[-1]["grasp_touch"] == 1
    infos += _run(env, [[0.0, 1.0, 0.0, 1.0]] * 5 + [[0.0, 0.0, 0.0, -1.0]] * 2)
    # release while touching: the contact continues, no new onset
    infos += _run(env, [[-1.0, 0.0, 0.0, -1.0]] * 3)
    assert _sum(infos, "robot_part") == 1
    assert episode_collisions(infos)[0] == 0


def test_separated_contact_then_grasp_is_a_collision() -> None:
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[13.0, 15.0]], "goals": [[20.0, 20.0]]}
    env = _env(layout, 1)
    infos = _run(env, [[1.0, 0.0, 0.0, -1.0]] * 2 + [[-0.1, 0.0, 0.0, -1.0]] * 1)
    assert env.true_state().parts[0, 0] - env.true_state().robot[0] > 2.0  # separated
    infos.append(env.step(np.array([0, 0, 0, 1], dtype=np.float32))[4])
    assert infos[-1]["grasped"] == 0 and infos[-1]["grasp_touch"] == 0
    assert episode_collisions(infos)[0] == 1


def test_physics_params_validation() -> None:
    with pytest.raises(ValueError, match="substeps"):
        PhysicsParams(substeps=0)
    with pytest.raises(ValueError, match="floor_deceleration"):
        PhysicsParams(floor_deceleration=-1.0)


# ---------------------------------------------------------------- fuzz
def test_fuzz_random_configurations() -> None:
    rng = np.random.default_rng(2024)
    noises = list(NOISE_LEVELS)
    diffs: list[str | None] = [None, *DIFFICULTY_LEVELS]
    envs: dict[tuple[int, str], PartsRearrangeEnv] = {}
    n_configs = 1000
    for c in range(n_configs):
        p = int(rng.integers(1, 7))
        noise = noises[int(rng.integers(len(noises)))]
        diff = None if p == 1 else diffs[int(rng.integers(len(diffs)))]
        key = (p, noise, diff)
        env = envs.get(key)  # type: ignore[call-overload]
        if env is None:
            env = PartsRearrangeEnv(n_parts=p, noise=noise, difficulty=diff)
            envs[key] = env  # type: ignore[index]
        env.reset(seed=int(rng.integers(2**31)))
        task = env.unwrapped.task
        lo = np.array(task.workspace[:2]) + task.radii[:, None] - TOL_OVERLAP
        hi = np.array(task.workspace[2:]) - task.radii[:, None] + TOL_OVERLAP
        n = int(rng.integers(10, 21))
        if c % 4 == 0:  # extremes: full speed, full turn, gripper toggling
            acts = rng.choice([-1.0, 1.0], size=(n, 4))
        else:
            acts = rng.uniform(-1, 1, size=(n, 4))
        for a in acts.astype(np.float32):
            obs, r, term, _, _ = env.step(a)
            assert np.isfinite(r)
            for v in obs.values():
                assert np.all(np.isfinite(v))
            st = env.true_state()
            assert np.all(np.isfinite(st.robot)) and np.all(np.isfinite(st.parts))
            assert np.all(st.parts >= lo) and np.all(st.parts <= hi), (c, st.parts)
            over = max_interpenetration(env._world)  # type: ignore[arg-type]
            assert over < TOL_OVERLAP, (c, key, over)
            if term:
                break
    for env in envs.values():
        env.close()


@pytest.mark.parametrize("at_rest", [True, False])
def test_release_sets_the_part_down_where_it_is(at_rest: bool) -> None:
    """v1 (``release_at_rest``): a part released after a full-speed carry step stays where
    the gripper opened; v0's part kept the carry's velocity and slid ``v²/(2 μ g)`` (0.3)."""
    layout = {"robot": [10.0, 15.0, 0.0], "parts": [[12.3, 15.0]], "goals": [[20.0, 20.0]]}
    env = PartsRearrangeEnv(n_parts=1, noise="none", physics=PhysicsParams(release_at_rest=at_rest))
    env.reset(seed=0, options={"layout": layout})
    env.step(np.array([0, 0, 0, 1], dtype=np.float32))
    env.step(np.array([1.0, 0.0, 0.0, 1.0], dtype=np.float32))  # 6 units/s along +x
    at_open = env.true_state().parts[0].copy()
    # open and back away at full speed in the same step, then wait
    for _ in range(4):
        env.step(np.array([-1.0, 0.0, 0.0, -1.0], dtype=np.float32))
    slid = env.true_state().parts[0] - at_open
    if at_rest:
        assert float(np.hypot(*slid)) < 1e-6
    else:
        assert slid[0] == pytest.approx(6.0**2 / (2 * 60.0), abs=0.02)  # v²/(2 μ g)
        assert abs(slid[1]) < 1e-6


def test_v0_id_keeps_round_one_dynamics() -> None:
    import gymnasium as gym

    import parts_env  # noqa: F401

    v0 = gym.make("PartsRearrange-v0", n_parts=1).unwrapped
    v1 = gym.make("PartsRearrange-v1", n_parts=1).unwrapped
    v2 = gym.make("PartsRearrange-v2", n_parts=1).unwrapped
    assert not v0.physics_params.release_at_rest and not v0.physics_params.free_flight
    assert v1.physics_params.release_at_rest and not v1.physics_params.free_flight
    assert v2.physics_params.release_at_rest and v2.physics_params.free_flight
