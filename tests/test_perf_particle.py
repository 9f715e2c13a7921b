"""The lean single-filter step (numba, B = 1) equals the general compiled step bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import ParticleFilter
from estimators.noise import PoseNoise
from parts_env.task import make_task

pytest.importorskip("numba")

TASK = make_task(6, noise="medium")


def _run(lean: bool, proposal: str, resampler: str, motion: str) -> list:
    pf = ParticleFilter(
        100, PoseNoise.from_task(TASK), proposal=proposal, resampler=resampler, motion=motion,
        backend="numba",
    )  # fmt: skip
    if motion == "closed-loop":
        pf.bind_closed_loop(lambda p: p + np.array([0.1, -0.05, 0.02]))
    rng = np.random.default_rng(7)
    pf.reset(np.array([[15.0, 15.0, 0.1]]), [np.random.default_rng(3)])
    assert pf._one
    pf._one = lean
    outs, copies = [], []
    truth = np.array([15.0, 15.0, 0.1])
    for k in range(60):
        delta = rng.uniform(-0.3, 0.3, 3) * [1, 1, 0.3]
        truth = truth + delta
        z = truth + rng.normal(size=3) * 0.5
        if k == 30:
            z = z + 1e6  # lost track: recovery around the reading
        r = pf.step(z[None].astype(np.float32 if k % 7 == 0 else float), delta[None])
        outs.append(r)
        copies.append([np.copy(a) for a in (r.mean, r.cov, r.particles, r.weights, r.ess,
                                            r.resampled, r.recovered)])  # fmt: skip
    # nothing returned earlier was overwritten later
    for r, c in zip(outs, copies, strict=True):
        for a, b in zip((r.mean, r.cov, r.particles, r.weights, r.ess, r.resampled, r.recovered),
                        c, strict=True):  # fmt: skip
            assert np.array_equal(a, b)
    assert any(bool(r.resampled[0]) for r in outs) and any(bool(r.recovered[0]) for r in outs)
    return [*copies, [pf.x.copy(), pf.logw.copy()]]


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
@pytest.mark.parametrize("resampler", ["systematic", "residual"])
@pytest.mark.parametrize("motion", ["control-input", "closed-loop"])
def test_lean_single_step_is_bit_identical(proposal: str, resampler: str, motion: str) -> None:
    a = _run(True, proposal, resampler, motion)
    b = _run(False, proposal, resampler, motion)
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(ra, rb, strict=True):
            assert x.dtype == y.dtype and np.array_equal(x, y)


def test_lean_path_still_validates() -> None:
    pf = ParticleFilter(50, PoseNoise.from_task(TASK), backend="numba")
    pf.reset(np.array([[15.0, 15.0, 0.0]]), [np.random.default_rng(0)])
    with pytest.raises(ValueError, match="finite"):
        pf.step(np.array([[np.nan, 15.0, 0.0]]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        pf.step(np.zeros((2, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="delta"):
        pf.step(np.zeros((1, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        pf.step(np.array([[np.inf, 15.0, 0.0]]), np.zeros((1, 3)))
