"""A single filter (numba, B = 1: the cheapest Python path of each stage) equals its row of a
batched run bit for bit, and nothing a step returns is overwritten by a later step."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import ParticleFilter
from estimators.noise import PoseNoise
from parts_env.task import make_task

pytest.importorskip("numba")

TASK = make_task(6, noise="medium")
FIELDS = ("mean", "cov", "particles", "weights", "ess", "resampled", "recovered")


def _run(b: int, proposal: str, resampler: str, motion: str) -> list:
    """``b`` filters; row 0 sees the same readings, commands, map and generator whatever
    ``b`` is (the other rows their own)."""
    pf = ParticleFilter(
        100, PoseNoise.from_task(TASK), proposal=proposal, resampler=resampler, motion=motion,
        backend="numba",
    )  # fmt: skip
    if motion == "closed-loop":
        pf.bind_closed_loop(
            [lambda p, i=i: p + np.array([0.1, -0.05, 0.02]) * (1 + i) for i in range(b)]
        )
    rng = np.random.default_rng(7)
    gens = [np.random.default_rng(3)] + [np.random.default_rng(40 + i) for i in range(b - 1)]
    pf.reset(np.tile([15.0, 15.0, 0.1], (b, 1)), gens)
    outs, copies = [], []
    truth = np.array([15.0, 15.0, 0.1])
    for k in range(60):
        delta = rng.uniform(-0.3, 0.3, 3) * [1, 1, 0.3]
        truth = truth + delta
        z = truth + rng.normal(size=3) * 0.5
        if k == 30:
            z = z + 1e6  # lost track: recovery around the reading (row 0 only)
        zs = np.vstack([z] + [z + 0.3 * (i + 1) for i in range(b - 1)])
        ds = np.vstack([delta] * b)
        r = pf.step(zs.astype(np.float32 if k % 7 == 0 else float), ds)
        outs.append(r)
        copies.append([np.copy(getattr(r, f)) for f in FIELDS])
    # nothing returned earlier was overwritten later
    for r, c in zip(outs, copies, strict=True):
        for f, a in zip(FIELDS, c, strict=True):
            assert np.array_equal(getattr(r, f), a)
    assert any(bool(r.resampled[0]) for r in outs) and any(bool(r.recovered[0]) for r in outs)
    return [*copies, [pf.x.copy(), pf.logw.copy()]]


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
@pytest.mark.parametrize("resampler", ["systematic", "residual"])
@pytest.mark.parametrize("motion", ["control-input", "closed-loop"])
def test_single_filter_equals_its_row_of_a_batch(
    proposal: str, resampler: str, motion: str
) -> None:
    one = _run(1, proposal, resampler, motion)
    batch = _run(3, proposal, resampler, motion)
    for ra, rb in zip(one, batch, strict=True):
        for x, y in zip(ra, rb, strict=True):
            assert x.dtype == y.dtype and np.array_equal(x[0], y[0])


def test_single_filter_step_still_validates() -> None:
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
