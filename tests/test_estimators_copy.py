"""Copying and pickling an estimator mid-run: the copy continues exactly as the original
would, and independently of it (its own generators, never shared draws)."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from estimators import make_estimator
from estimators.particle import numba_available
from estimators.resampling import RESAMPLERS, get_resampler
from parts_env.task import make_task

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


def make_obs(robot, parts):
    parts = np.asarray(parts, dtype=float)
    p = len(parts)
    vec = np.concatenate([robot, [0.0], np.zeros(p), parts.ravel()])
    return {
        "observation": vec.astype(np.float32),
        "achieved_goal": parts.ravel().astype(np.float32),
        "desired_goal": np.zeros(2 * p, np.float32),
    }


def readings(steps, seed=0):
    rng = np.random.default_rng(seed)
    robot = np.array([10.0, 12.0, 0.3])
    parts = np.array([[5.0, 5.0], [20.0, 22.0]])
    out = []
    for _ in range(steps):
        robot = robot + np.array([0.3, 0.1, 0.02])
        noisy = robot + rng.normal(scale=0.5, size=3)
        out.append(make_obs(noisy, parts + rng.normal(scale=0.3, size=parts.shape)))
    return out


def as_arrays(est):
    return [np.asarray(getattr(est, f)) for f in ("robot_mean", "robot_cov", "parts_mean")]


CASES = [("raw", {}), ("kalman", {})] + [
    (name, {"n_particles": 64, "backend": be, **extra})
    for be in BACKENDS
    for name, extra in (("sir-pf", {}), ("opt-pf", {}), ("opt-pf", {"resampler": "residual"}))
]


@pytest.mark.parametrize(("name", "kwargs"), CASES)
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_continues_like_the_original(name, kwargs, how):
    task = make_task(2, noise="high")
    obs = readings(12)
    action = np.array([0.5, 0.2, 0.1, 0.0])
    est = make_estimator(name, **kwargs)
    est.reset(obs[0], task, rng=np.random.default_rng(5))
    for o in obs[1:4]:
        est.step(action, o)
    twin = copy.deepcopy(est) if how == "deepcopy" else pickle.loads(pickle.dumps(est))
    a = [as_arrays(est.step(action, o)) for o in obs[4:8]]
    # the original ran ahead: the twin reproduces its steps, from its own generators
    b = [as_arrays(twin.step(action, o)) for o in obs[4:8]]
    for x, y in zip(a, b, strict=True):
        for u, v in zip(x, y, strict=True):
            assert np.array_equal(u, v)
    if name.endswith("-pf"):
        assert twin.filter.rngs[0] is not est.filter.rngs[0]


def test_builtin_resamplers_pickle_by_name():
    for name, scheme in RESAMPLERS.items():
        assert pickle.loads(pickle.dumps(scheme)) is get_resampler(name)
        assert copy.deepcopy(scheme) is scheme
