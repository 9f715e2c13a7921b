"""The closed loop's faster paths give the same bits as their references (issue 11).

* :func:`estimators.belief._ray_rows_loops` (numba) against the numpy reference
  :func:`~estimators.belief._ray_exponents_numpy`, and :func:`prob_within_disk` on both;
* :func:`estimators.belief.sd_at_most` against ``sqrt(max(eigvalsh(·))) <= threshold``;
* :func:`estimators.belief.prob_within_disk_and_sharp` (the compiled rows' bookkeeping)
  against the numpy path of :func:`~estimators.belief.prob_within_disk_and_eigvals` and
  :func:`~estimators.belief.sd_at_most`;
* :func:`parts_env.control.displacement_to_action`,
  :func:`parts_env.spaces.split_observation` / :func:`~parts_env.spaces.gripper_state` (on
  Python floats) and :func:`parts_env.geometry.heading_vector` of one angle against their
  former array code (references below);
* the parts tracker's ring-buffer lost-track windows against the list windows they replace
  (a reference subclass below, the former code).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import belief
from estimators import parts as parts_module
from estimators.parts import (
    LOST_NIS,
    LOST_NIS_WINDOW,
    MEDIAN_EFFICIENCY,
    PartsTracker,
    _mahalanobis2,
    _median_axis1,
)
from parts_env.control import ACTION_TOLERANCE, displacement_to_action
from parts_env.geometry import heading_vector, wrap_angle, wrap_angle_scalar
from parts_env.spaces import ObservationParts, gripper_state, split_observation
from parts_env.task import Task, make_task


def _beliefs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Means near a disk of radius 0.25 at the origin, covariances from isotropic to
    degenerate (rank one, zero), some not exactly symmetric."""
    a = rng.normal(size=(n, 2, 2)) * rng.choice([1e-4, 0.01, 0.1, 1.0], size=(n, 1, 1))
    cov = a @ np.swapaxes(a, 1, 2)
    cov[: n // 10] = 0.0
    cov[n // 10 : n // 5, 1] = 0.0
    cov[n // 10 : n // 5, :, 1] = 0.0
    cov += rng.normal(scale=1e-17, size=cov.shape)
    mean = rng.normal(scale=0.4, size=(n, 2))
    mean[: n // 20] = 0.0
    return mean, cov


def test_ray_exponents_compiled_bitwise_equal_to_numpy() -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(11)
    mean, cov = _beliefs(rng, 400)
    centre = rng.normal(scale=0.05, size=(400, 2))
    c = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    vals, vecs = np.linalg.eigh(c)
    vals = np.clip(vals, 0.0, None)
    kernels = belief._rows_kernel()
    assert kernels is not None  # the compiled path runs
    ray_kernel = kernels[1]
    nr = belief._RAYS.shape[1]
    # the batch sizes of the controller (numpy's einsum picks its loops by shape) and one big
    for lo, hi in [*((k, k + m) for m in range(1, 7) for k in range(0, 300, 10)), (0, 400)]:
        rows = np.arange(lo, hi, dtype=np.int64)
        ref = belief._ray_exponents_numpy(
            vecs[rows], np.sqrt(vals[rows]), belief._RAYS, mean[rows] - centre[rows], 0.25**2
        )
        exps = np.empty((2, len(rows), nr))
        hit = np.empty((len(rows), nr), dtype=np.bool_)
        ray_kernel(vecs, vals, mean, centre, belief._RAYS, 0.25**2, rows, exps, hit)
        for r, f in zip(ref, (exps[0], exps[1], hit), strict=True):
            assert r.dtype == f.dtype and r.shape == f.shape
            assert r.tobytes() == f.tobytes()


def test_prob_within_disk_same_bits_on_both_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(12)
    mean, cov = _beliefs(rng, 300)
    centre = rng.normal(scale=0.05, size=(300, 2))
    monkeypatch.setattr(belief, "SURE_SD", np.inf)  # every belief through the quadrature
    fast, vals = belief.prob_within_disk_and_eigvals(mean, cov, centre, 0.25)
    small = [belief.prob_within_disk(mean[k : k + 6], cov[k : k + 6], centre[k : k + 6], 0.25)
             for k in range(0, 300, 6)]  # fmt: skip
    monkeypatch.setattr(belief, "_rows_kernel", lambda: None)
    slow = belief.prob_within_disk(mean, cov, centre, 0.25)
    assert fast.tobytes() == slow.tobytes()
    for k, p in zip(range(0, 300, 6), small, strict=True):
        ref = belief.prob_within_disk(mean[k : k + 6], cov[k : k + 6], centre[k : k + 6], 0.25)
        assert p.tobytes() == ref.tobytes()
    np.testing.assert_array_equal(vals, np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))[0])
    # the rays are the array the function used to build on each call
    ang = (np.arange(belief.N_RAYS) + 0.5) * (2.0 * np.pi / belief.N_RAYS)
    assert belief._RAYS.tobytes() == np.stack([np.cos(ang), np.sin(ang)]).tobytes()


def _sd_reference(cov: np.ndarray, threshold: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return np.sqrt(np.max(np.linalg.eigvalsh(sym), 1)) <= threshold


def test_sd_at_most_decides_as_eigvalsh() -> None:
    rng = np.random.default_rng(13)
    threshold = 0.1
    _, cov = _beliefs(rng, 2000)
    # on the threshold to round-off: isotropic at sd = threshold, times 1 ± a few ulps
    near = threshold**2 * (1.0 + rng.integers(-8, 9, size=200) * np.finfo(float).eps)
    iso = near[:, None, None] * np.eye(2)
    rot = rng.uniform(-np.pi, np.pi, 200)
    r = np.stack([np.c_[np.cos(rot), -np.sin(rot)], np.c_[np.sin(rot), np.cos(rot)]], axis=1)
    diag = np.zeros((200, 2, 2))
    diag[:, 0, 0], diag[:, 1, 1] = near, 0.3 * near
    aniso = r @ diag @ np.swapaxes(r, 1, 2)
    bad = np.array([[[-1.0, 0.0], [0.0, 1e-4]], [[np.nan, 0.0], [0.0, 1.0]], -np.eye(2)])
    cov = np.concatenate([cov, iso, aniso, bad])
    vals = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))[0]
    want = _sd_reference(cov, threshold)
    with np.errstate(invalid="ignore"):
        assert np.array_equal(belief.sd_at_most(cov, threshold, vals), want)
        assert np.array_equal(belief.sd_at_most(cov, threshold), want)
    assert want.any() and not want.all()


@pytest.mark.parametrize("sure_sd", [9.0, np.inf, 0.0])
def test_prob_within_disk_and_sharp_same_bits_as_the_numpy_path(
    monkeypatch: pytest.MonkeyPatch, sure_sd: float
) -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(14)
    threshold = 0.1
    mean, cov = _beliefs(rng, 400)
    # sds on the threshold to round-off (sd_at_most's eigvalsh rows), point masses near the
    # boundary, an indefinite and a negative covariance
    near = threshold**2 * (1.0 + rng.integers(-8, 9, size=40) * np.finfo(float).eps)
    cov[200:240] = near[:, None, None] * np.eye(2)
    cov[240:250] = 1e-13 * np.eye(2)
    mean[240:250] = rng.normal(scale=1e-3, size=(10, 2)) + np.array([0.25, 0.0])
    cov[250], cov[251] = [[-1.0, 0.0], [0.0, 1e-4]], -np.eye(2)
    centre = rng.normal(scale=0.05, size=(400, 2))
    monkeypatch.setattr(belief, "SURE_SD", sure_sd)
    blocks = [(k, k + m) for m in (1, 2, 3, 6, 7) for k in range(0, 390, 13)] + [(0, 400)]
    with np.errstate(invalid="ignore"):  # sqrt of the negative covariance's λ_max
        fast = [
            belief.prob_within_disk_and_sharp(mean[a:b], cov[a:b], centre[a:b], 0.25, threshold)
            for a, b in blocks
        ]
    assert belief._rows_kernel() is not None  # the compiled path ran
    monkeypatch.setattr(belief, "_rows_kernel", lambda: None)  # the numpy path
    assert belief._rows_kernel() is None
    for (a, b), (prob, sharp) in zip(blocks, fast, strict=True):
        ref, vals = belief.prob_within_disk_and_eigvals(mean[a:b], cov[a:b], centre[a:b], 0.25)
        with np.errstate(invalid="ignore"):
            want = belief.sd_at_most(cov[a:b], threshold, vals)
        assert prob.dtype == ref.dtype and prob.tobytes() == ref.tobytes()
        assert sharp.dtype == want.dtype and sharp.tobytes() == want.tobytes()
    whole = fast[-1]
    assert whole[1].any() and not whole[1].all()
    assert np.any(whole[0] == 0.0)
    # the quadrature ran where the shortcut leaves rows (SURE_SD = 0 leaves none)
    assert np.any((whole[0] > 0.0) & (whole[0] < 1.0)) == (sure_sd > 0.0)


def _action_reference(delta: np.ndarray, task: Task, grip: bool) -> np.ndarray:
    """The former :func:`displacement_to_action` (numpy arrays and scalars)."""
    dl = np.asarray(delta, dtype=float)
    if dl.shape != (3,) or not np.all(np.isfinite(dl)):
        raise ValueError("delta")
    a = np.array([dl[0] / task.step_length, dl[1] / task.step_length, dl[2] / task.max_turn])
    planar = math.hypot(a[0], a[1])
    if max(planar, abs(a[2])) - 1.0 > ACTION_TOLERANCE:
        raise ValueError("excess")
    if planar > 1.0:
        a[:2] /= planar
    a[2] = min(max(a[2], -1.0), 1.0)
    out = np.empty(4, dtype=np.float32)
    out[:3] = a
    out[3] = 1.0 if grip else -1.0
    return np.clip(out, np.float32(-1.0), np.float32(1.0))


def test_displacement_to_action_has_the_array_codes_bits() -> None:
    task = make_task(6, noise="medium")
    lim = np.array([task.step_length, task.step_length, task.max_turn])
    rng = np.random.default_rng(15)
    n = 4000
    ang = rng.uniform(-np.pi, np.pi, n)
    # on the limits to a few ulps and within / beyond ACTION_TOLERANCE
    r = 1.0 + rng.integers(-4, 5, n) * 1e-16 + rng.choice([0.0, 5e-7, 2e-6], n)
    edge = np.c_[r * np.cos(ang), r * np.sin(ang), rng.choice([-1.0, 1.0], n) * r] * lim
    tiny = rng.choice([0.0, -0.0, 1e-40, -1e-45, 3e-39, 1e-300], (n, 3)) * lim
    deltas = np.concatenate([rng.uniform(-1.2, 1.2, (n, 3)) * lim, edge, tiny])
    deltas = np.concatenate([deltas, [[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0]]])
    for k, d in enumerate(deltas):
        try:
            want = _action_reference(d, task, bool(k % 2))
        except ValueError:
            with pytest.raises(ValueError):
                displacement_to_action(d, task, bool(k % 2))
            continue
        got = displacement_to_action(d, task, bool(k % 2))
        assert got.dtype == want.dtype and got.shape == want.shape
        assert got.tobytes() == want.tobytes()


def test_split_observation_has_the_array_codes_fields() -> None:
    rng = np.random.default_rng(16)
    special = [0.0, 1.0, 0.5, 0.50001, np.nan, np.inf, -np.inf, -0.0, 2.0, -1.0]
    weights = [0.5, 0.2, 0.05, 0.05, 0.04, 0.04, 0.04, 0.04, 0.02, 0.02]
    for k in range(3000):
        p = int(rng.integers(0, 7))
        v = rng.normal(size=4 + 3 * p).astype(np.float32)
        v[4 : 4 + p] = rng.choice(special, size=p, p=weights)
        if k % 3 == 0 and p:
            v[4 : 4 + p] = 0.0
            v[4 + rng.integers(0, p)] = 1.0
        o = np.asarray(v, dtype=float)
        onehot = o[4 : 4 + p]  # the former code
        held = int(np.argmax(onehot)) if onehot.max(initial=0.0) > 0.5 else None
        got = split_observation(v, p)
        assert got.held == held and type(got.held) is type(held)
        assert got.gripper_closed == bool(o[3] > 0.5)
        assert gripper_state(v, p) == (got.gripper_closed, got.held)  # on the float32 vector
        assert got.robot.tobytes() == o[0:3].tobytes()
        assert got.parts.tobytes() == o[4 + p :].reshape(p, 2).tobytes()


def test_heading_vector_of_one_angle_has_the_stacked_bits() -> None:
    rng = np.random.default_rng(17)
    angles = np.concatenate([rng.uniform(-10.0, 10.0, 2000), [0.0, -0.0, np.pi, -np.pi]])
    for a in angles:
        t = np.asarray(a)
        want = np.stack([np.cos(t), np.sin(t)], axis=-1)  # the former code
        for theta in (a, float(a), t):
            got = heading_vector(theta)
            assert got.dtype == want.dtype and got.shape == want.shape == (2,)
            assert got.tobytes() == want.tobytes()
    many = heading_vector(angles)
    assert many.tobytes() == np.stack([np.cos(angles), np.sin(angles)], axis=-1).tobytes()


class _ListWindows(PartsTracker):
    """The lost-track rule on per-part lists of readings (the former implementation)."""

    def reset(self, obs, robot_mean, robot_cov):  # type: ignore[no-untyped-def]
        out = super().reset(obs, robot_mean, robot_cov)
        self._lists: list[list[np.ndarray]] = [[] for _ in range(len(self.mean))]
        return out

    def _lost_track(self, z: np.ndarray) -> None:
        window = self.lost_after + 2
        full = []
        for j in range(len(z)):
            hist = self._lists[j]
            hist.append(z[j].copy())
            if len(hist) > window:
                hist.pop(0)
            if len(hist) == window:
                full.append(j)
        if not full:
            return
        idx = np.array(full)
        med_all = _median_axis1(np.array([self._lists[j] for j in full]))
        cov_all = MEDIAN_EFFICIENCY * self.r / window + self.cov[idx]
        d2_all = _mahalanobis2(med_all - self.mean[idx], cov_all)
        for j in idx[d2_all > LOST_NIS_WINDOW * (1.0 - 1e-9)]:
            readings = np.array(self._lists[j])
            med = np.median(readings, axis=0)
            cov = MEDIAN_EFFICIENCY * self.r / window + self.cov[j]
            d = med - self.mean[j]
            if float(d @ np.linalg.solve(cov, d)) <= LOST_NIS_WINDOW:
                continue
            near = readings[_mahalanobis2(readings - med, self.r) <= LOST_NIS]
            if len(near) < self.lost_after:
                continue
            d = near.mean(axis=0) - self.mean[j]
            if float(d @ np.linalg.solve(self.r / len(near) + self.cov[j], d)) <= LOST_NIS_WINDOW:
                continue
            self.mean[j] = med
            self.cov[j] = MEDIAN_EFFICIENCY * self.r / self.lost_after
            self._lists[j] = []


@pytest.mark.parametrize("noise_model", ["gaussian", "outliers"])
@pytest.mark.parametrize("lost_after", [1, 3, 4])
def test_ring_buffer_windows_match_list_windows(noise_model: str, lost_after: int) -> None:
    """Parts that jump (re-initialisations at different steps, so the windows restart out of
    phase with the ring) and outlier readings: the same means and covariances, bit for bit."""
    task = make_task(4, noise="medium", noise_model=noise_model)
    rng = np.random.default_rng(lost_after)
    truth = rng.uniform(5.0, 25.0, size=(4, 2))
    sd = float(np.sqrt(task.part_meas_cov[0, 0]))
    robot, rcov = np.array([1.0, 1.0, 0.0]), 1e-4 * np.eye(3)

    def obs() -> ObservationParts:
        z = truth + rng.normal(scale=sd, size=truth.shape)
        wild = rng.random(len(z)) < 0.05
        z[wild] = rng.uniform(0.0, 30.0, size=(int(wild.sum()), 2))
        return ObservationParts(robot=robot, parts=z, gripper_closed=False, held=None)

    first = obs()
    new = PartsTracker(task, lost_after=lost_after)
    ref = _ListWindows(task, lost_after=lost_after)
    new.reset(first, robot, rcov)
    ref.reset(first, robot, rcov)
    reinits = 0
    for k in range(300):
        if k % 37 == 5:
            truth[k % 4] += rng.normal(scale=2.0, size=2)  # an unmodelled jump
        o = obs()
        m1, c1 = new.step(o, robot, rcov)
        m2, c2 = ref.step(o, robot, rcov)
        assert m1.tobytes() == m2.tobytes() and c1.tobytes() == c2.tobytes()
        reinits += int(np.any(new._lost_count == 0))
    assert reinits >= 3


class _LoopPushes(PartsTracker):
    """The push stage's per-part loop (the former implementation)."""

    def _apply_pushes(self, idx, n, shift, var_n, prob):  # type: ignore[no-untyped-def]
        for k, j in enumerate(idx):
            nk = n[k]
            t = np.array([-nk[1], nk[0]])
            basis = np.stack([nk, t])  # rows n, t
            c_nt = basis @ self.cov[j] @ basis.T
            pnt = c_nt[0, 1] * (1.0 - prob[k])
            bound = math.sqrt(max(var_n[k] * c_nt[1, 1], 0.0))
            pnt = max(-bound, min(bound, pnt))
            slip = prob[k] * self.task.proc_var
            new = np.array([[var_n[k] + slip, pnt], [pnt, c_nt[1, 1] + slip]])
            self.mean[j] = self.mean[j] + shift[k] * nk
            c = basis.T @ new @ basis
            self.cov[j] = 0.5 * (c + c.T)
            self.push_prob[j] = max(self.push_prob[j], float(prob[k]))


class _NumpyTerms(PartsTracker):
    """The push stage's terms by the numpy reference, never the compiled kernels."""

    def _push_terms_compiled(self, kernels, x, cov_x, radius, idx):  # type: ignore[no-untyped-def]
        return self._push_terms_numpy(x, cov_x, radius, idx)


@pytest.mark.parametrize("carry", [False, True])
@pytest.mark.parametrize("reference", [_LoopPushes, _NumpyTerms])
def test_batched_pushes_match_the_per_part_loop(carry: bool, reference: type) -> None:
    """A robot (carrying part 0 or not) driven through a cluster of parts, with sharp and
    wide beliefs: the same means, covariances and push probabilities, bit for bit, as the
    former per-part loop and as the numpy reference of the compiled push terms."""
    pytest.importorskip("numba")
    task = make_task(6, noise="high")
    rng = np.random.default_rng(21 + carry)
    parts = np.array([[10.0, 15.0], [13.0, 15.2], [14.1, 15.9], [14.0, 14.1], [16.0, 15.0],
                      [20.0, 20.0]])  # fmt: skip
    held = 0 if carry else None
    robot = np.array([8.0, 15.0, 0.0])
    first = ObservationParts(robot=robot, parts=parts, gripper_closed=carry, held=held)
    trackers = [PartsTracker(task), reference(task)]
    for tr in trackers:
        tr.reset(first, robot, 1e-3 * np.eye(3))
    pushes = 0
    for k in range(120):
        robot = robot + np.array([0.1, 0.01 * np.sin(k), 0.02])
        rcov = rng.choice([1e-4, 1e-2, 0.2]) * np.eye(3)
        z = parts + rng.normal(scale=0.3, size=parts.shape)
        o = ObservationParts(robot=robot, parts=z, gripper_closed=carry, held=held)
        delta = np.array([0.1, 0.0, 0.02])
        outs = [tr.step(o, robot, rcov, delta) for tr in trackers]
        for a, b in zip(outs[0], outs[1], strict=True):
            assert a.tobytes() == b.tobytes()
        assert trackers[0].push_prob.tobytes() == trackers[1].push_prob.tobytes()
        pushes += int(np.count_nonzero(trackers[0].push_prob > 1e-3))
    assert pushes > 20
    assert parts_module._push_kernels() is not None  # the compiled path ran


def _wrap_inputs() -> np.ndarray:
    rng = np.random.default_rng(31)
    pi = np.pi
    return np.concatenate(
        [
            rng.uniform(-50.0, 50.0, 20000),
            rng.normal(scale=1e-3, size=2000) + rng.integers(-9, 10, 2000) * pi,
            np.array([0.0, -0.0, pi, -pi, 2 * pi, -2 * pi, 3 * pi, 1e-300, -1e-300, 1e6, -1e6]),
            np.nextafter(pi, [0.0, 10.0]),
            np.nextafter(-pi, [0.0, -10.0]),
        ]
    )


def test_wrap_angle_scalar_has_wrap_angles_bits() -> None:
    """``PartsRearrangeEnv.true_state`` wraps the heading with the scalar formula."""
    theta = _wrap_inputs()
    ref = wrap_angle(theta)
    fast = np.array([wrap_angle_scalar(float(t)) for t in theta])
    assert ref.tobytes() == fast.tobytes()
    # the same angle (to round-off) as the input
    # in [-π, π]: -π only by round-off (mod(π − θ, 2π) rounded up to 2π)
    assert np.all(ref >= -np.pi) and np.all(ref <= np.pi)
    small = np.abs(theta) < 1e3
    assert np.allclose(np.cos(ref[small]), np.cos(theta[small]), atol=1e-9)
    assert np.allclose(np.sin(ref[small]), np.sin(theta[small]), atol=1e-9)


def test_wrap_angle_in_place_and_the_particle_kernel_have_its_bits() -> None:
    """The particle filters wrap in place (``out=``, also on strided columns) and in their
    numba kernel: both are ``wrap_angle``'s formula, bit for bit."""
    theta = _wrap_inputs()
    ref = wrap_angle(theta)
    cols = np.zeros((theta.size, 3))
    cols[:, 2] = theta
    got = wrap_angle(cols[:, 2], out=cols[:, 2])
    assert got is not None and cols[:, 2].tobytes() == ref.tobytes()
    pytest.importorskip("numba")
    from numba import njit

    from estimators._kernels import _wrap

    @njit(cache=False)
    def wrap_all(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = _wrap(x[i])
        return out

    assert wrap_all(theta).tobytes() == ref.tobytes()


def test_push_terms_compiled_equal_numpy_on_random_states() -> None:
    """Random clusters (parts overlapping the pusher, on its centre, far away), random
    beliefs from sharp to wide: the compiled terms are the numpy reference's, bit for bit."""
    pytest.importorskip("numba")
    task = make_task(6, noise="high")
    tr = PartsTracker(task)
    rng = np.random.default_rng(41)
    kernels = parts_module._push_kernels()
    assert kernels is not None
    moved = 0
    for trial in range(3000):
        x = rng.uniform(5.0, 25.0, 2)
        tr.mean = x + rng.normal(scale=rng.choice([0.5, 1.5, 4.0]), size=(6, 2))
        if trial % 50 == 0:
            tr.mean[0] = x  # on the pusher's centre
        a = rng.normal(size=(6, 2, 2)) * rng.choice([1e-3, 0.05, 0.5], size=(6, 1, 1))
        tr.cov = a @ np.swapaxes(a, 1, 2)
        b = rng.normal(size=(2, 2)) * rng.choice([1e-3, 0.1])
        cov_x = b @ b.T
        idx = np.flatnonzero(rng.random(6) < 0.8)
        if not idx.size:
            continue
        ref = tr._push_terms_numpy(x, cov_x, 0.7, idx)
        fast = tr._push_terms_compiled(kernels, x, cov_x, 0.7, idx)
        assert (ref is None) == (fast is None)
        if ref is not None and fast is not None:
            moved += 1
            for r, f in zip(ref, fast, strict=True):
                assert r.dtype == f.dtype and r.tobytes() == f.tobytes()
    assert moved > 500


def test_out_of_reach_only_skips_pushes_that_would_do_nothing() -> None:
    """The push stage's shortcut: wherever :meth:`PartsTracker._out_of_reach` says every part
    is out of reach, the near test itself finds none (the reference returns None), on random
    states that put parts just outside and just inside 6 sds of contact; the shortcut fires
    often enough to matter, and the compiled bound decides as its Python source does."""
    task = make_task(6, noise="high")
    tr = PartsTracker(task)
    rng = np.random.default_rng(43)
    kernels = parts_module._reach_kernel()
    skipped = near_misses = 0
    for _ in range(4000):
        x = rng.uniform(5.0, 25.0, 2)
        a = rng.normal(size=(6, 2, 2)) * rng.choice([1e-4, 0.05, 0.5], size=(6, 1, 1))
        tr.cov = a @ np.swapaxes(a, 1, 2)
        b = rng.normal(size=(2, 2)) * rng.choice([1e-4, 0.1])
        cov_x = b @ b.T
        # distances around the reach: contact + 6 sd along a random direction, scaled
        sd = np.sqrt(np.linalg.eigvalsh(tr.cov)[:, 1] + np.linalg.eigvalsh(cov_x)[1])
        ang = rng.uniform(0, 2 * np.pi, 6)
        reach = 0.7 + tr.radii + 6.0 * sd * rng.uniform(0.9, 1.6, 6)
        tr.mean = x + reach[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        idx = np.flatnonzero(rng.random(6) < 0.8)
        if not idx.size:
            continue
        out = tr._out_of_reach(x, cov_x, 0.7, idx)
        src = parts_module._out_of_reach_loops(
            tr.mean, tr.cov, idx, x, cov_x, 0.7, tr.radii, tr.variance_floor
        )
        assert out == src
        if kernels is not None:
            fast = kernels[0](tr.mean, tr.cov, idx, x, cov_x, 0.7, tr.radii, tr.variance_floor)
            assert bool(fast) == src
        ref = tr._push_terms_numpy(x, cov_x, 0.7, idx)
        if out:
            skipped += 1
            assert ref is None
        elif ref is None:
            near_misses += 1  # the bound is conservative: the full test runs and finds none
    assert skipped > 300 and near_misses > 100
    # a NaN belief is never skipped (the full test decides)
    tr.mean[0] = np.nan
    assert not tr._out_of_reach(np.zeros(2), np.eye(2), 0.7, np.arange(6))


def test_medians_explained_only_skips_windows_the_exact_test_passes() -> None:
    """The lost-track shortcut: wherever :func:`_medians_explained_loops` says every full
    window's median is explained, the batched test of :meth:`PartsTracker._lost_track`
    flags no part, on random windows whose medians sit just inside and just outside the
    threshold (and strongly correlated beliefs); the compiled kernel decides as its Python
    source does, and the shortcut fires often."""
    task = make_task(6, noise="medium")
    tr = PartsTracker(task)
    rng = np.random.default_rng(47)
    kernels = parts_module._explained_kernel()
    w = tr.lost_after + 2
    scale = parts_module.MEDIAN_EFFICIENCY * tr.r / w
    thr = parts_module.LOST_NIS_WINDOW
    skipped = flagged = 0
    for trial in range(3000):
        a = rng.normal(size=(6, 2, 2)) * rng.choice([1e-3, 0.05, 0.5], size=(6, 1, 1))
        cov = a @ np.swapaxes(a, 1, 2)
        if trial % 10 == 0:  # nearly singular beliefs
            v = rng.normal(size=(6, 2, 1))
            cov = v @ np.swapaxes(v, 1, 2) + 1e-12 * np.eye(2)
        mean = rng.uniform(5.0, 25.0, (6, 2))
        # windows centred so that the median's NIS is near the threshold
        c = scale + cov
        dirs = rng.normal(size=(6, 2))
        q = np.einsum("ni,nij,nj->n", dirs, np.linalg.inv(c), dirs)
        shift = dirs * np.sqrt(thr * rng.uniform(0.6, 1.1, 6) / q)[:, None]
        buf = mean[:, None, :] + shift[:, None, :] + rng.normal(scale=1e-3, size=(6, w, 2))
        idx = np.flatnonzero(rng.random(6) < 0.8)
        if not idx.size:
            continue
        src = parts_module._medians_explained_loops(buf, idx, mean, cov, scale, thr)
        if kernels is not None:
            assert bool(kernels[0](buf, idx, mean, cov, scale, thr)) == src
        med = parts_module._median_axis1(buf[idx])
        d2 = parts_module._mahalanobis2(med - mean[idx], scale + cov[idx])
        exact_flags = bool(np.any(d2 > thr * (1.0 - 1e-9)))
        if src:
            skipped += 1
            assert not exact_flags
        flagged += exact_flags
    assert skipped > 200 and flagged > 200
    nan_buf = np.full((6, w, 2), np.nan)
    assert not parts_module._medians_explained_loops(
        nan_buf, np.arange(6), np.zeros((6, 2)), np.broadcast_to(np.eye(2), (6, 2, 2)), scale, thr
    )
