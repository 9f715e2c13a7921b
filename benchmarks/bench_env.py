"""Throughput of ``PartsRearrange-v2`` against a bare pymunk world, and the substep study.

Usage::

    python benchmarks/bench_env.py [--steps N] [--repeats R] [--parts P]
    python benchmarks/bench_env.py --overlap [--substeps 20 40 60 80 100]
    python benchmarks/bench_env.py [--overlap --substeps 100] --substep-travel 0.012

The first form prints env steps/s (unwrapped env; random actions, a straight-line drive and,
at p = 6, the replayed actions of the analytic controller;
``env`` is ``PartsRearrange-v2``'s free flight, ``env-v1`` the same env with every substep in
pymunk) and steps/s of a bare pymunk world with the same bodies, joints, collision types and
100 substeps (no callbacks, no observation, no noise), all in this process, as medians of
``R`` repeats, and the env's step time as a fraction of the bare world's (the v2 target is
0.25). ``bare`` steps through pymunk's public
``Space.step``; ``bare-C`` calls chipmunk's ``cpSpaceStep`` directly for all but the first
substep, as the env does, so ``bare-C/env`` is the env's own overhead. The second form
measures the worst
end-of-substep interpenetration (in % of the smallest radius) per substep count, over
scripted pushes, wall hits, a carried part swung at the full turn rate, and random actions,
all with the medium actuation noise.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import pymunk

import parts_env.physics as physics_module
from parts_env.env import PartsRearrangeEnv
from parts_env.physics import PhysicsParams, World, _cp_step, max_interpenetration
from parts_env.task import Task, make_task

LAYOUT6 = {
    "robot": [15.0, 15.0, 0.0],
    "parts": [[8.0, 8.0], [22.0, 8.0], [8.0, 22.0], [22.0, 22.0], [15.0, 6.0], [15.0, 24.0]],
    "goals": [[11.0, 11.0], [19.0, 11.0], [11.0, 19.0], [19.0, 19.0], [15.0, 10.0], [15.0, 20.0]],
}


def bare_world(task: Task, robot: np.ndarray, parts: np.ndarray, params: PhysicsParams):
    """The same bodies, shapes and joints as :class:`World`, nothing else."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.collision_slop = params.collision_slop
    space.iterations = params.iterations
    static = space.static_body
    xmin, ymin, xmax, ymax = task.workspace
    w = params.wall_thickness
    for a, b in (
        ((xmin - 2 * w, ymin - w), (xmax + 2 * w, ymin - w)),
        ((xmin - 2 * w, ymax + w), (xmax + 2 * w, ymax + w)),
        ((xmin - w, ymin - 2 * w), (xmin - w, ymax + 2 * w)),
        ((xmax + w, ymin - 2 * w), (xmax + w, ymax + 2 * w)),
    ):
        seg = pymunk.Segment(static, a, b, w)
        seg.collision_type = 3
        seg.friction = params.contact_friction
        space.add(seg)
    control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    body = pymunk.Body()
    body.position = control.position = (float(robot[0]), float(robot[1]))
    shape = pymunk.Circle(body, task.robot_radius)
    shape.mass = task.robot_radius**2
    shape.collision_type = 1
    shape.friction = params.contact_friction
    drive = pymunk.PivotJoint(control, body, (0, 0), (0, 0))
    drive.max_bias, drive.max_force = 0.0, params.drive_force * shape.mass
    turn = pymunk.GearJoint(control, body, 0.0, 1.0)
    turn.max_bias, turn.max_force = 0.0, params.drive_torque * body.moment
    space.add(control, body, shape, drive, turn)
    for j, c in enumerate(parts):
        rj = float(task.radii[j])
        pb = pymunk.Body()
        pb.position = (float(c[0]), float(c[1]))
        ps = pymunk.Circle(pb, rj)
        ps.mass = rj * rj
        ps.collision_type = 2
        ps.friction = params.contact_friction
        piv = pymunk.PivotJoint(static, pb, (0, 0), (0, 0))
        piv.max_bias, piv.max_force = 0.0, ps.mass * params.floor_deceleration
        gear = pymunk.GearJoint(static, pb, 0.0, 1.0)
        gear.max_bias = 0.0
        gear.max_force = params.spin_friction * ps.mass * params.floor_deceleration * rj
        space.add(pb, ps, piv, gear)
    return space, control


def _public_step(cp_space: object, dt: float) -> None:  # pragma: no cover - fallback
    raise RuntimeError("this pymunk build does not expose cpSpaceStep")


def _actions(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "controller":
        return _controller_actions(n)
    if kind == "random":
        a = rng.uniform(-1, 1, size=(n, 4)).astype(np.float32)
        a[:, 3] = -1.0  # keep the gripper open so both worlds have the same bodies/joints
        return a
    a = np.zeros((n, 4), dtype=np.float32)
    k = np.arange(n)
    a[:, 0] = np.where((k // 40) % 2 == 0, 1.0, -1.0)  # drive back and forth, hitting parts
    a[:, 3] = -1.0
    return a


def _controller_actions(n: int) -> np.ndarray:
    """The actions of the analytic controller on the raw readings (p = 6, medium noise, the
    benchmark layout, reset seed 0, restarted when an episode ends): a scripted episode
    whose contacts (approaches, grasps, carries) are the controller's. Replayed with the same
    reset, the env (v2) repeats the episode exactly; v1 and the bare world see the same
    commands (the bare world keeps its gripper open)."""
    from baselines.nav import NavigationController

    env = PartsRearrangeEnv(n_parts=6, noise="medium")
    obs, _ = env.reset(seed=0, options={"layout": LAYOUT6})
    ctrl = NavigationController()
    ctrl.reset(obs, env.task)
    out = np.empty((n, 4), dtype=np.float32)
    for k in range(n):
        a = ctrl.act(None, obs)
        out[k] = a
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc or ctrl.done:
            obs, _ = env.reset(seed=k, options={"layout": LAYOUT6})
            ctrl.reset(obs, env.task)
    return out


def bench(steps: int, repeats: int, n_parts: int) -> None:
    task_kw = {"n_parts": n_parts, "noise": "medium"}
    layout = {k: v[:n_parts] if k != "robot" else v for k, v in LAYOUT6.items()}
    rows: dict[str, list[float]] = {}
    rng = np.random.default_rng(0)
    for _ in range(repeats):
        for kind in ("random", "straight", "controller"):
            if kind == "controller" and n_parts != 6:
                continue
            actions = _actions(kind, steps, rng)
            for version, physics in (("v1", PhysicsParams(free_flight=False)), ("", None)):
                env = PartsRearrangeEnv(**task_kw, physics=physics)
                env.reset(seed=0, options={"layout": layout})
                t0 = time.perf_counter()
                for k in range(steps):
                    _, _, term, trunc, _ = env.step(actions[k])
                    if term or trunc:
                        env.reset(seed=k, options={"layout": layout})
                label = f"env{'-' + version if version else ''} {kind}"
                rows.setdefault(label, []).append(steps / (time.perf_counter() - t0))
            task = env.unwrapped.task
            params = env.unwrapped.physics_params
            env.close()
            space, control = bare_world(
                task, np.asarray(layout["robot"]), np.asarray(layout["parts"]), params
            )
            dt = task.tau / params.substeps
            n_sub = params.substeps
            t0 = time.perf_counter()
            for k in range(steps):
                a = actions[k]
                control.velocity = (float(a[0]) * task.max_speed, float(a[1]) * task.max_speed)
                control.angular_velocity = float(a[2]) * task.max_turn_rate
                for _ in range(n_sub):
                    space.step(dt)
            rows.setdefault(f"bare {kind}", []).append(steps / (time.perf_counter() - t0))
            # the same bare world stepping chipmunk directly (as the env does after its first
            # substep): the floor that pymunk's per-call wrapper hides
            space, control = bare_world(
                task, np.asarray(layout["robot"]), np.asarray(layout["parts"]), params
            )
            cp_space = space._space
            cp_step = _cp_step if _cp_step is not None else _public_step
            t0 = time.perf_counter()
            for k in range(steps):
                a = actions[k]
                control.velocity = (float(a[0]) * task.max_speed, float(a[1]) * task.max_speed)
                control.angular_velocity = float(a[2]) * task.max_turn_rate
                space.step(dt)
                for _ in range(n_sub - 1):
                    cp_step(cp_space, dt)
            rows.setdefault(f"bare-C {kind}", []).append(steps / (time.perf_counter() - t0))
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"p={n_parts}, substeps={PhysicsParams().substeps}, {steps} steps x {repeats} repeats")
    for k, v in med.items():
        print(f"  {k:16s} {v:9.0f} steps/s   ({1e6 / v:7.1f} us/step)")
    print("  env step time / bare 100-substep world's (v2 target: at most 0.25):")
    for kind in ("random", "straight", "controller"):
        if f"env {kind}" not in med:
            continue
        bare, v2, v1 = med[f"bare {kind}"], med[f"env {kind}"], med[f"env-v1 {kind}"]
        print(
            f"    {kind:9s} v2 {bare / v2:.2f}   v1 {bare / v1:.2f}   v2 against v1 {v1 / v2:.2f}"
        )


def overlap_study(substeps: list[int], n_steps: int, seeds: int) -> None:
    def scenario(
        task: Task,
        robot: list[float],
        parts: list[list[float]],
        policy: Callable[[int, np.random.Generator], tuple[np.ndarray, float, bool]],
        n: int,
        params: PhysicsParams,
        rng: np.random.Generator,
    ) -> float:
        w = World(task, robot, parts, params)
        chol = np.linalg.cholesky(task.proc_cov)
        worst = [0.0]

        def probe() -> None:
            o = max_interpenetration(w)
            if o > worst[0]:
                worst[0] = o

        for k in range(n):
            v, om, g = policy(k, rng)
            w.step(v, om, chol @ rng.standard_normal(3), g, on_substep=probe)
        return worst[0] / float(min(task.radii.min(), task.robot_radius))

    def push(k: int, rng: np.random.Generator) -> tuple[np.ndarray, float, bool]:
        return np.array([6.0 if (k // 60) % 2 == 0 else -6.0, 0.0]), 0.0, False

    def walls(k: int, rng: np.random.Generator) -> tuple[np.ndarray, float, bool]:
        ang = (k // 25) * 2.3
        return 6 * np.array([np.cos(ang), np.sin(ang)]), 0.0, False

    def swing(k: int, rng: np.random.Generator) -> tuple[np.ndarray, float, bool]:
        if k < 2:
            return np.zeros(2), 0.0, True
        ang = (k // 30) * 1.7
        return 6 * np.array([np.cos(ang), np.sin(ang)]), 3.0 * (1 if (k // 15) % 2 else -1), True

    def rand(k: int, rng: np.random.Generator) -> tuple[np.ndarray, float, bool]:
        a = rng.uniform(-1, 1, 4)
        v = a[:2] / max(1.0, float(np.hypot(a[0], a[1])))
        return 6 * v, 3 * a[2], bool(a[3] > 0.3)

    t6, t3 = make_task(6, noise="medium"), make_task(3, noise="medium")
    row6 = [[7, 15], [10, 15], [13, 15.5], [16, 14.5], [19, 15], [22, 15]]
    corners = [[5, 5], [25, 25], [5, 25], [25, 5], [15, 5], [15, 25]]
    cluster = [[12, 15], [18, 15], [15, 12], [15, 18], [12, 12], [18, 18]]
    print("worst end-of-substep interpenetration, % of the smallest radius")
    print(f"{'substeps':>9s} {'push':>7s} {'walls':>7s} {'swing':>7s} {'random':>7s} {'worst':>7s}")
    for n in substeps:
        params = PhysicsParams(substeps=n)
        res = {"push": 0.0, "walls": 0.0, "swing": 0.0, "random": 0.0}
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            res["push"] = max(
                res["push"], scenario(t6, [4, 15, 0], row6, push, n_steps, params, rng)
            )
            res["walls"] = max(
                res["walls"], scenario(t6, [15, 15, 0], corners, walls, n_steps, params, rng)
            )
            res["swing"] = max(
                res["swing"],
                scenario(
                    t3, [15, 15, 0], [[17.3, 15], [20, 18], [11, 13]], swing, n_steps, params, rng
                ),
            )
            res["random"] = max(
                res["random"], scenario(t6, [15, 15, 0], cluster, rand, 3 * n_steps, params, rng)
            )
        vals = [100 * v for v in res.values()]
        print(f"{n:9d} " + " ".join(f"{v:7.2f}" for v in vals) + f" {max(vals):7.2f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="control steps per timing")
    ap.add_argument("--repeats", type=int, default=3, help="repeats (median reported)")
    ap.add_argument("--parts", type=int, default=6, help="number of parts")
    ap.add_argument("--overlap", action="store_true", help="run the substep study instead")
    ap.add_argument("--substeps", type=int, nargs="+", default=[20, 40, 60, 80, 100])
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds per scenario (--overlap)")
    ap.add_argument(
        "--substep-travel",
        type=float,
        default=None,
        help="a study of the v2 substep count: run with this largest closing motion per "
        "substep instead of physics.SUBSTEP_TRAVEL (changes the dynamics; measurement only)",
    )
    args = ap.parse_args()
    if args.substep_travel is not None:
        if not args.substep_travel > 0:
            ap.error(f"--substep-travel must be > 0, got {args.substep_travel}")
        physics_module.SUBSTEP_TRAVEL = args.substep_travel
    if args.overlap:
        overlap_study(args.substeps, 400, args.seeds)
    else:
        bench(args.steps, args.repeats, args.parts)


if __name__ == "__main__":
    main()
