"""Board statistics against closed forms and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from leaderboard.stats import (
    CI,
    bootstrap_ci,
    iqm,
    lower_is_better,
    paired_difference,
    probability_of_improvement,
    tie_groups,
)


def test_iqm_by_hand_and_against_scipy() -> None:
    assert float(iqm([1.0, 2.0, 3.0, 4.0])) == pytest.approx(2.5)  # cut 1 each end
    assert float(iqm([10.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0])) == pytest.approx(3.5)
    assert float(iqm([1.0, 2.0, 9.0])) == pytest.approx(4.0)  # n < 4: the mean
    rng = np.random.default_rng(0)
    for n in range(1, 30):
        x = rng.standard_cauchy(n)
        assert float(iqm(x)) == pytest.approx(sps.trim_mean(x, 0.25), rel=1e-12)
    xs = rng.normal(size=(5, 13))
    np.testing.assert_allclose(iqm(xs, axis=1), sps.trim_mean(xs, 0.25, axis=1))


def test_bootstrap_ci_of_a_normal_mean_is_close_to_the_t_interval() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, size=400)
    ci = bootstrap_ci(x, n_boot=4000, seed=0)
    lo, hi = sps.t.interval(0.95, df=x.size - 1, loc=x.mean(), scale=sps.sem(x))
    width = hi - lo
    assert ci.estimate == pytest.approx(x.mean())
    assert ci.low == pytest.approx(lo, abs=0.08 * width)
    assert ci.high == pytest.approx(hi, abs=0.08 * width)
    assert ci.n == 400 and ci.level == 0.95


def test_bootstrap_is_reproducible_and_seeded() -> None:
    x = np.random.default_rng(2).exponential(size=25)
    a = bootstrap_ci(x, "iqm", seed=5)
    assert a == bootstrap_ci(x, "iqm", seed=5)
    assert a != bootstrap_ci(x, "iqm", seed=6)
    assert a.low <= a.estimate <= a.high


def test_bootstrap_edge_cases() -> None:
    empty = bootstrap_ci([])
    assert empty.n == 0 and np.isnan(empty.estimate) and empty.fmt() == "–"
    one = bootstrap_ci([2.0, np.nan])
    assert (one.estimate, one.low, one.high, one.n) == (2.0, 2.0, 2.0, 1)
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci([1.0], level=1.5)
    with pytest.raises(ValueError, match="stat"):
        bootstrap_ci([1.0], stat="median")  # type: ignore[arg-type]


def test_paired_difference() -> None:
    rng = np.random.default_rng(3)
    y = rng.normal(size=50)
    exact = paired_difference(y + 1.0, y)
    assert (exact.estimate, exact.low, exact.high) == pytest.approx((1.0, 1.0, 1.0))
    # large common variation cancels in the paired interval
    base = rng.normal(scale=10.0, size=60)
    x = base + rng.normal(scale=0.1, size=60) + 0.5
    z = base + rng.normal(scale=0.1, size=60)
    ci = paired_difference(x, z)
    assert ci.low > 0.4 and ci.high < 0.6
    assert not bootstrap_ci(x).low - bootstrap_ci(z).high > 0  # unpaired CIs overlap
    with pytest.raises(ValueError, match="equal length"):
        paired_difference([1.0, 2.0], [1.0])


def test_probability_of_improvement_known_pairs() -> None:
    x = np.array([1.0, 2.0, 3.0])
    y = np.array([2.0, 2.0, 4.0])
    p = probability_of_improvement(x, y, lower_is_better=True)
    assert p.estimate == pytest.approx((1 + 0.5 + 1) / 3)
    q = probability_of_improvement(x, y, lower_is_better=False)
    assert q.estimate == pytest.approx(1 - p.estimate)
    always = probability_of_improvement(np.zeros(20), np.ones(20), lower_is_better=True)
    assert (always.estimate, always.low, always.high) == (1.0, 1.0, 1.0)
    tie = probability_of_improvement(np.ones(9), np.ones(9), lower_is_better=True)
    assert tie.estimate == 0.5 and tie.contains(0.5)


def test_unpaired_probability_of_improvement_is_mann_whitney() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(0.3, 1.0, size=30).round(1)  # rounding makes ties
    y = rng.normal(0.0, 1.0, size=25).round(1)
    u = sps.mannwhitneyu(x, y).statistic  # counts x > y, ties ½
    p = probability_of_improvement(x, y, lower_is_better=False, paired=False, n_boot=300)
    assert p.estimate == pytest.approx(u / (x.size * y.size))
    assert p.low <= p.estimate <= p.high and p.n == x.size * y.size


def test_tie_groups_share_ranks() -> None:
    rng = np.random.default_rng(5)
    base = rng.normal(scale=5.0, size=40)
    keys = range(40)
    samples = {
        "a": dict(zip(keys, base + 1.0, strict=True)),
        "b": dict(zip(keys, base + 1.0 + rng.normal(scale=0.05, size=40), strict=True)),
        "c": dict(zip(keys, base + 3.0, strict=True)),
        "d": dict(zip(keys, base + 3.0 + rng.normal(scale=0.05, size=40), strict=True)),
    }
    ranks = {e.label: e.rank for e in tie_groups(samples, lower_is_better=True)}
    assert ranks == {"a": 1, "b": 1, "c": 3, "d": 3}
    up = tie_groups(samples, lower_is_better=False)
    assert {e.label for e in up if e.rank == 1} == {"c", "d"}
    assert up[0].diff_to_leader is None
    assert up[1].diff_to_leader is not None and up[1].diff_to_leader.contains(0.0)
    assert [e.group for e in up] == [0, 0, 1, 1]


def test_tie_groups_without_shared_episodes_start_new_groups() -> None:
    out = tie_groups({"a": {0: 1.0}, "b": {1: 1.0}, "c": {}}, lower_is_better=True)
    assert [(e.label, e.rank) for e in out] == [("a", 1), ("b", 2)]


def test_directions() -> None:
    assert lower_is_better("dry") and lower_is_better("crlb_gap")
    assert not lower_is_better("success")
    with pytest.raises(ValueError, match="did you mean"):
        lower_is_better("dyr")


def test_ci_format() -> None:
    assert CI(1.23456, 1.0, 1.5, 3).fmt() == "1.23 [1, 1.5]"


def test_paired_ratio_against_a_direct_bootstrap():
    """The relative difference of paired means, resampled by pairs; checked against a loop
    over the same resample indices, and bounded below by -100 % for positive data."""
    from leaderboard.stats import paired_ratio

    rng = np.random.default_rng(4)
    y = rng.gamma(2.0, 1.0, size=60)
    x = 0.7 * y + rng.gamma(1.0, 0.05, size=60)
    ci = paired_ratio(x, y, n_boot=500, seed=3)
    idx = np.random.default_rng(3).integers(0, 60, size=(500, 60))
    boot = np.array([x[i].mean() / y[i].mean() - 1.0 for i in idx])
    assert ci.estimate == pytest.approx(x.mean() / y.mean() - 1.0)
    assert ci.low == pytest.approx(np.quantile(boot, 0.025))
    assert ci.high == pytest.approx(np.quantile(boot, 0.975))
    assert -1.0 < ci.low < ci.estimate < ci.high < 0.0
    tiny = paired_ratio(1e-9 * y, y, n_boot=200)
    assert tiny.low > -1.0
    assert paired_ratio([], []).n == 0


def test_unpaired_ratio_against_a_direct_bootstrap():
    """Two independent samples, each resampled on its own; checked against a loop over the
    same draws."""
    from leaderboard.stats import unpaired_ratio

    rng = np.random.default_rng(6)
    x, y = rng.gamma(2.0, 1.0, size=25), rng.gamma(2.0, 1.5, size=40)
    ci = unpaired_ratio(x, y, n_boot=400, seed=2)
    draws = np.random.default_rng(2)
    ix = draws.integers(0, 25, (400, 25))
    iy = draws.integers(0, 40, (400, 40))
    boot = np.array([x[i].mean() / y[j].mean() - 1.0 for i, j in zip(ix, iy, strict=True)])
    assert ci.estimate == pytest.approx(x.mean() / y.mean() - 1.0)
    assert ci.low == pytest.approx(np.quantile(boot, 0.025))
    assert ci.high == pytest.approx(np.quantile(boot, 0.975))
    assert ci.n == 25
    assert unpaired_ratio([], y).n == 0 and unpaired_ratio(x, [0.0, 0.0]).n == 0
