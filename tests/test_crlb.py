"""Cramér–Rao bounds against independent references: a Kalman recursion, the dense joint
Fisher information, the Woodbury identity, the Q → 0 limit and docs/MODEL.md §6.5."""

from __future__ import annotations

import numpy as np
import pytest

from leaderboard.crlb import (
    crlb_gap,
    crlb_position,
    floor_covariance,
    posterior_crlb,
    seed_crlb,
    tichavsky_general,
    tichavsky_terms,
)


def _spd(rng: np.random.Generator, d: int, scale: float = 1.0) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.2 * np.eye(d))


def _kalman_covariances(F: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Posterior covariances of a Kalman filter with z = x + ν, started from P_0 = R."""
    d = Q.shape[0]
    P = R.copy()
    out = [P]
    for Fk in F:
        Pm = Fk @ P @ Fk.T + Q
        K = Pm @ np.linalg.inv(Pm + R)
        P = (np.eye(d) - K) @ Pm
        P = 0.5 * (P + P.T)
        out.append(P)
    return np.array(out)


def _dense_bound(F: np.ndarray, Q: np.ndarray, R: np.ndarray, k: int) -> np.ndarray:
    """Information of x_k from the joint Fisher information of x_0..x_k given z_0..z_k."""
    d = Q.shape[0]
    n = (k + 1) * d
    Qi, Ri = np.linalg.inv(Q), np.linalg.inv(R)
    big = np.zeros((n, n))

    def blk(i: int, j: int) -> tuple[slice, slice]:
        return slice(i * d, (i + 1) * d), slice(j * d, (j + 1) * d)

    for i in range(k + 1):
        big[blk(i, i)] += Ri  # z_i = x_i + ν_i (z_0 is the prior J_0 = R⁻¹)
    for i in range(k):
        Fi = F[i]
        big[blk(i, i)] += Fi.T @ Qi @ Fi
        big[blk(i + 1, i + 1)] += Qi
        big[blk(i, i + 1)] += -Fi.T @ Qi
        big[blk(i + 1, i)] += -Qi @ Fi
    cov = np.linalg.inv(big)
    return np.linalg.inv(cov[blk(k, k)])


def _relclose(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> None:
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * float(np.max(np.abs(b))))


@pytest.mark.parametrize("d", [1, 2, 3])
def test_full_bound_with_identity_F_is_the_kalman_covariance(d: int) -> None:
    rng = np.random.default_rng(d)
    Q, R = _spd(rng, d, 0.1), _spd(rng, d, 2.0)
    F = np.broadcast_to(np.eye(d), (60, d, d))
    J = posterior_crlb(F, Q, R)
    P = _kalman_covariances(F, Q, R)
    assert J.shape == (61, d, d)
    _relclose(np.linalg.inv(J), P)


def test_full_bound_with_random_F_matches_kalman_and_dense_joint_information() -> None:
    rng = np.random.default_rng(7)
    d, K = 3, 8
    Q, R = _spd(rng, d, 0.3), _spd(rng, d, 1.5)
    F = np.eye(d) + 0.4 * rng.normal(size=(K, d, d))
    J = posterior_crlb(F, Q, R)
    _relclose(np.linalg.inv(J), _kalman_covariances(F, Q, R))
    for k in range(K + 1):
        _relclose(J[k], _dense_bound(F, Q, R, k))


def test_general_form_equals_riccati_form_for_one_trajectory() -> None:
    rng = np.random.default_rng(3)
    d, K = 3, 25
    Q, R = _spd(rng, d, 0.2), _spd(rng, d, 1.0)
    F = np.eye(d) + 0.3 * rng.normal(size=(K, d, d))
    D11, D12, D22 = tichavsky_terms(F[None], Q, R)
    Jg = tichavsky_general(D11, D12, D22, np.linalg.inv(R))
    _relclose(Jg, posterior_crlb(F, Q, R))
    # identical Monte-Carlo runs give the same terms as one run
    D11m, D12m, D22m = tichavsky_terms(np.repeat(F[None], 5, axis=0), Q, R)
    _relclose(D11m, D11)
    _relclose(D12m, D12)
    _relclose(D22m, D22)


def test_seed_form_is_the_full_form_without_process_noise() -> None:
    rng = np.random.default_rng(11)
    d, K = 3, 40
    R = _spd(rng, d, 1.0)
    F = np.eye(d) + 0.2 * rng.normal(size=(K, d, d))
    seed = seed_crlb(F, R)
    assert seed.valid.all() and seed.breaks.size == 0
    full_zero = posterior_crlb(F, np.zeros((d, d)), R)  # Q = 0 is floored (VAR_FLOOR)
    _relclose(full_zero, seed.J, 1e-6)
    full_tiny = posterior_crlb(F, 1e-10 * np.eye(d), R)
    _relclose(full_tiny, seed.J, 1e-4)
    # and the full bound is larger (tighter covariance bound is smaller information)
    full = posterior_crlb(F, 0.06 * np.eye(d), R)
    assert np.all(crlb_position(full) >= crlb_position(seed.J) - 1e-12)


def test_seed_form_flags_singular_and_ill_conditioned_F() -> None:
    d, K = 2, 10
    F = np.broadcast_to(0.9 * np.eye(d), (K, d, d)).copy()
    F[3] = np.diag([0.9, 0.0])  # the cross-track eigenvalue reaches 0 before a goal
    F[6] = np.diag([1.0, 1e-14])  # ill-conditioned
    out = seed_crlb(F, np.eye(d))
    assert out.valid.tolist() == [k not in (4, 7) for k in range(K + 1)]
    assert out.breaks.tolist() == [4, 7]
    assert np.all(np.isfinite(out.J))
    # the null direction restarts from the measurement alone
    assert out.J[4, 1, 1] == pytest.approx(1.0)
    assert np.all(np.linalg.eigvalsh(out.J) > 0)


# docs/MODEL.md §6.5: 1 axis, J_0 = 1/R, Q = 0.06, constant F; sqrt(2/J) at k = 200,
# "no-Q / full" (the printed digits).
_TABLE_E = {
    (0.2, 1.0): (0.045, 0.41),
    (0.2, 0.98): (0.002, 0.41),
    (0.2, 0.9): (2e-10, 0.39),
    (1.0, 1.0): (0.10, 0.66),
    (1.0, 0.98): (0.005, 0.64),
    (1.0, 0.9): (4e-10, 0.56),
    (5.0, 1.0): (0.22, 1.02),
    (5.0, 0.98): (0.011, 0.94),
    (5.0, 0.9): (1e-9, 0.70),
}


def _matches_printed(value: float, printed: float) -> bool:
    """``value`` is within one unit of the last printed digit of ``printed``."""
    text = f"{printed:.2g}" if printed < 1e-3 else repr(printed)
    if "e" in text:
        ulp = 10.0 ** int(text.split("e")[1])
    else:
        decimals = len(text.split(".")[1]) if "." in text else 0
        ulp = 10.0**-decimals
    return abs(value - printed) <= ulp * (1 + 1e-9)


@pytest.mark.parametrize(("key", "expected"), sorted(_TABLE_E.items()))
def test_paper_notes_table_e(key: tuple[float, float], expected: tuple[float, float]) -> None:
    R, f = key
    F = np.full((200, 1, 1), f)
    no_q = np.sqrt(2.0 / seed_crlb(F, [[R]]).J[-1, 0, 0])
    full = np.sqrt(2.0 / posterior_crlb(F, [[0.06]], [[R]])[-1, 0, 0])
    assert _matches_printed(no_q, expected[0]), (no_q, expected[0])
    assert _matches_printed(full, expected[1]), (full, expected[1])


def test_full_bound_steady_state_is_the_kalman_closed_form() -> None:
    q = 0.06
    for r in (0.2, 1.0, 5.0):
        J = posterior_crlb(np.ones((400, 1, 1)), [[q]], [[r]])
        p_inf = (-q + np.sqrt(q * q + 4 * q * r)) / 2  # docs/MODEL.md §5.5
        assert 1 / J[-1, 0, 0] == pytest.approx(p_inf, rel=1e-12)


def test_noise_none_uses_the_floor_and_stays_finite() -> None:
    F = np.broadcast_to(np.eye(3), (20, 3, 3))
    J = posterior_crlb(F, np.zeros((3, 3)), np.zeros((3, 3)))
    assert np.all(np.isfinite(J))
    assert np.all(crlb_position(J) < 1e-5)
    np.testing.assert_allclose(floor_covariance(np.zeros((2, 2)), 1e-6), 1e-6 * np.eye(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        floor_covariance(np.diag([1.0, -1.0]))


def test_crlb_position_and_gap() -> None:
    J = np.stack([np.diag([4.0, 4.0, 1.0]), np.diag([1.0, 4.0, 9.0])])
    np.testing.assert_allclose(crlb_position(J), [np.sqrt(0.5), np.sqrt(1.25)])
    b = np.array([1.0, 2.0, 2.0])
    err = np.array([[1.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    assert crlb_gap(err, b) == pytest.approx(1.0)
    assert crlb_gap(2 * err, b) == pytest.approx(2.0)
    assert crlb_gap(np.linalg.norm(err, axis=1), b) == pytest.approx(1.0)
    assert crlb_gap(err, b, mask=[True, False, False]) == pytest.approx(1.0)
    assert crlb_gap(err, np.zeros(3)) == np.inf
    assert np.isnan(crlb_gap(np.zeros((3, 2)), np.zeros(3)))
    with pytest.raises(ValueError, match="shape"):
        crlb_gap(np.zeros((4, 2)), b)


def test_kalman_filter_is_efficient_in_monte_carlo() -> None:
    """A Kalman filter on the F = I model reaches the full bound: crlb_gap ≈ 1."""
    rng = np.random.default_rng(0)
    M, K, q, r = 400, 60, 0.06, 1.0
    x = np.zeros((M, 2))
    xhat = x + rng.normal(scale=np.sqrt(r), size=(M, 2))  # estimate from z_0
    P = r
    errs = [xhat - x]
    for _ in range(K):
        x = x + rng.normal(scale=np.sqrt(q), size=(M, 2))
        z = x + rng.normal(scale=np.sqrt(r), size=(M, 2))
        Pm = P + q
        k = Pm / (Pm + r)
        xhat = xhat + k * (z - xhat)
        P = (1 - k) * Pm
        errs.append(xhat - x)
    err = np.array(errs)  # (K+1, M, 2)
    bound = crlb_position(
        posterior_crlb(np.ones((K, 2, 2)) * np.eye(2), q * np.eye(2), r * np.eye(2))
    )
    gap = crlb_gap(np.sqrt(np.mean(np.sum(err**2, axis=2), axis=1)), bound)
    assert gap == pytest.approx(1.0, abs=0.03)


def test_ensemble_bound_equals_the_per_trajectory_bound_for_identical_runs() -> None:
    """One trajectory repeated: the expectation form is the per-trajectory bound (Woodbury)."""
    from leaderboard.crlb import ensemble_crlb

    rng = np.random.default_rng(7)
    f = np.eye(3) + 0.1 * rng.normal(size=(40, 3, 3))
    q, r = np.diag([0.06, 0.06, 0.01]), np.diag([1.0, 1.0, 0.2])
    want = posterior_crlb(f, q, r)
    got = ensemble_crlb([f, f.copy(), f.copy()], q, r)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    # runs of different lengths are cut to the shortest
    assert len(ensemble_crlb([f, f[:25]], q, r)) == 26


def test_ensemble_bound_of_a_scalar_mixture_in_closed_form() -> None:
    """Scalar x' = a x + w with a = a1 or a2 (half the runs each): the D terms are
    E[a²]/q, −E[a]/q, 1/q + 1/r, and one step of J' = D22 − D12² / (J + D11) by hand."""
    from leaderboard.crlb import ensemble_crlb

    a1, a2, q, r = 0.5, 1.5, 0.2, 0.7
    runs = [np.full((1, 1, 1), a1), np.full((1, 1, 1), a2)]
    j0 = 1.0 / r
    d11, d12, d22 = (a1**2 + a2**2) / 2 / q, -(a1 + a2) / 2 / q, 1 / q + 1 / r
    want = d22 - d12**2 / (j0 + d11)
    got = ensemble_crlb(runs, [[q]], [[r]])
    assert got[0, 0, 0] == pytest.approx(j0)
    assert got[1, 0, 0] == pytest.approx(want, rel=1e-12)
    # Jensen: the ensemble's information differs from the mean of the per-run bounds
    per_run = np.mean([posterior_crlb(f, [[q]], [[r]])[1, 0, 0] for f in runs])
    assert got[1, 0, 0] != pytest.approx(per_run, rel=1e-6)
