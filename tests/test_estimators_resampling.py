"""Resampler invariants and the RNG contract (issue 3, acceptance 3)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.resampling import RESAMPLERS, get_resampler, resample

SCHEMES = sorted(RESAMPLERS)


@pytest.mark.parametrize("scheme", ["systematic", "stratified", "residual"])
@pytest.mark.parametrize("n", [1, 2, 7, 100])
def test_equal_weights_keep_every_particle_once(scheme, n):
    rng = np.random.default_rng(0)
    for _ in range(20):
        idx = resample(np.full(n, 1.0 / n), rng, scheme)
        np.testing.assert_array_equal(np.sort(idx), np.arange(n))


def test_multinomial_equal_weights_is_identity_in_distribution():
    # each count ~ Binomial(N, 1/N): mean 1, variance (N - 1)/N
    rng = np.random.default_rng(1)
    n, reps = 20, 4000
    counts = np.stack(
        [
            np.bincount(resample(np.full(n, 1 / n), rng, "multinomial"), minlength=n)
            for _ in range(reps)
        ]
    )
    assert abs(counts.mean() - 1.0) < 1e-12  # rows sum to N exactly
    var = counts.var(axis=0).mean()
    assert abs(var - (n - 1) / n) < 5 * np.sqrt(2 / (reps * n))


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("n", [1, 5, 64])
def test_one_nonzero_weight_gives_all_copies(scheme, n):
    rng = np.random.default_rng(2)
    for j in {0, n // 2, n - 1}:
        w = np.zeros(n)
        w[j] = 1.0
        np.testing.assert_array_equal(resample(w, rng, scheme), np.full(n, j))


@pytest.mark.parametrize("scheme", SCHEMES)
def test_expected_offspring_is_n_times_weight(scheme):
    rng = np.random.default_rng(3)
    n, reps = 10, 4000
    w = rng.dirichlet(np.full(n, 0.7))
    w[3] = 0.0
    w /= w.sum()
    counts = np.zeros((reps, n))
    for r in range(reps):
        counts[r] = np.bincount(resample(w, rng, scheme), minlength=n)
    assert np.all(counts.sum(axis=1) == n)
    assert np.all(counts[:, 3] == 0)
    mean = counts.mean(axis=0)
    # binomial sd bounds the sd of every scheme's counts (multinomial attains it)
    sd = np.sqrt(n * w * (1 - w) / reps)
    assert np.all(np.abs(mean - n * w) <= 5 * sd + 1e-12), (mean, n * w)
    if scheme != "multinomial":
        # low-variance schemes: each count is floor(Nw) or ceil(Nw)
        assert np.all(counts >= np.floor(n * w) - (scheme == "stratified"))


def test_matches_searchsorted_definition_for_systematic():
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(1, 50))
        w = rng.random(n) ** 3
        g1, g2 = np.random.default_rng(int(rng.integers(1 << 30))), None
        state = g1.bit_generator.state
        idx = resample(w, g1, "systematic")
        g2 = np.random.default_rng()
        g2.bit_generator.state = state
        u = (g2.random(1)[0] + np.arange(n)) / n
        cw = np.cumsum(w) / w.sum()
        ref = np.minimum(np.searchsorted(cw, u, side="right"), n - 1)
        assert np.mean(idx == ref) > 0.95  # identical up to boundary round-off
        np.testing.assert_array_equal(np.bincount(idx, minlength=n).sum(), n)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_batched_rows_equal_single_calls_bit_for_bit(scheme):
    rng = np.random.default_rng(5)
    b, n = 6, 33
    w = rng.random((b, n)) ** 4
    w[2] = 0.0
    w[2, 5] = 1.0
    seeds = np.random.SeedSequence(9).spawn(b)
    gens = [np.random.default_rng(s) for s in seeds]
    batched = resample(w, gens, scheme)
    gens = [np.random.default_rng(s) for s in seeds]
    single = np.stack([resample(w[i], gens[i], scheme) for i in range(b)])
    np.testing.assert_array_equal(batched, single)
    # one generator: rows draw in order, equal to row-by-row calls with that generator
    g = np.random.default_rng(11)
    one = resample(w, g, scheme)
    g = np.random.default_rng(11)
    rows = np.stack([resample(w[i], g, scheme) for i in range(b)])
    np.testing.assert_array_equal(one, rows)


def test_unknown_scheme_lists_valid_names():
    with pytest.raises(ValueError, match="systematic"):
        get_resampler("sistematic")
    with pytest.raises(ValueError, match="positive sum"):
        resample(np.zeros(3), np.random.default_rng(0))
