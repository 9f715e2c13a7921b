"""Estimate validation, the registry and spec strings, the raw estimator."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from estimators import (
    ESTIMATORS,
    Estimate,
    Estimator,
    KalmanEstimator,
    RawEstimator,
    make_estimator,
    validate_estimate,
)
from parts_env.task import make_task


def good_estimate(p=3, n=None):
    e = Estimate(np.zeros(3), np.eye(3), np.zeros((p, 2)), np.tile(np.eye(2), (p, 1, 1)))
    if n:
        e.particles, e.weights = np.zeros((n, 3)), np.full(n, 1 / n)
    return e


def test_valid_estimate_passes():
    assert good_estimate(3, 10).validate(3) is not None


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("parts_mean", np.zeros((5, 2)), r"parts_mean has shape \(5, 2\), expected \(6, 2\)"),
        ("robot_mean", np.zeros(2), r"robot_mean has shape \(2,\), expected \(3,\)"),
        ("robot_cov", np.eye(2), r"robot_cov has shape \(2, 2\), expected \(3, 3\)"),
        ("parts_cov", np.zeros((6, 2)), r"parts_cov has shape \(6, 2\), expected \(6, 2, 2\)"),
    ],
)
def test_wrong_shapes_name_the_shape(field, value, message):
    e = good_estimate(6)
    setattr(e, field, value)
    with pytest.raises(ValueError, match=message):
        e.validate(6)


def test_nan_and_particle_errors():
    e = good_estimate(2)
    e.robot_mean = np.array([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match=r"robot_mean has a non-finite entry at index \(1,\)"):
        e.validate(2)
    e = good_estimate(2, 4)
    e.weights = np.full(5, 0.2)
    with pytest.raises(ValueError, match=r"weights has shape \(5,\), expected \(4,\)"):
        e.validate(2)
    e = good_estimate(2, 4)
    e.particles = np.zeros((4, 2))
    with pytest.raises(ValueError, match=r"particles has shape \(4, 2\), expected \(N, 3\)"):
        e.validate(2)
    with pytest.raises(TypeError, match=r"must return estimators\.Estimate"):
        validate_estimate({"robot_mean": 0}, 2)


def _random_cov(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    """A random symmetric matrix whose smallest eigenvalue is clearly >= 0 (``psd``, rank
    deficient allowed) or clearly < 0 (``indefinite``), or an asymmetric one."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    lam = rng.uniform(0.1, 10.0, n) * 10.0 ** rng.integers(-4, 4)
    if kind == "psd":
        lam[rng.random(n) < 0.3] = 0.0
    elif kind == "indefinite":
        lam[0] = -lam[0] * rng.uniform(1e-3, 1.0)
    cov = (q * lam) @ q.T
    cov = 0.5 * (cov + cov.T)
    if kind == "asymmetric":
        cov[0, 1] += 1e-3 * np.max(np.abs(cov))
    return cov


@pytest.mark.parametrize("n", [2, 3])
def test_covariance_screen_agrees_with_the_eigen_decomposition(n: int) -> None:
    """The validation's minors test against numpy's eigenvalues on 3,000 random matrices
    (PSD incl. rank-deficient, indefinite, asymmetric): it accepts exactly the symmetric
    matrices whose smallest eigenvalue is >= 0 (none here is within the tolerance)."""
    rng = np.random.default_rng(11)
    for trial in range(3000):
        kind = ("psd", "indefinite", "asymmetric")[trial % 3]
        cov = _random_cov(rng, n, kind)
        symmetric = np.array_equal(cov, cov.T)
        reference = symmetric and np.linalg.eigvalsh(cov)[0] >= -1e-12 * np.max(np.abs(cov))
        e = good_estimate(2)
        if n == 3:
            e.robot_cov = cov
        else:
            e.parts_cov = np.stack([np.eye(2), cov])
        try:
            e.validate(2)
            accepted = True
        except ValueError as exc:
            accepted = False
            assert ("not symmetric" in str(exc)) != symmetric, str(exc)
        assert accepted == reference, (kind, cov)


def test_covariance_errors_name_the_matrix_and_eigenvalue() -> None:
    e = good_estimate(3)
    e.parts_cov = e.parts_cov.copy()
    e.parts_cov[2] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(ValueError, match=r"parts_cov\[2\] is not positive semi-definite: "
                       r"smallest eigenvalue -1"):  # fmt: skip
        e.validate(3)
    e = good_estimate(3)
    e.robot_cov = np.diag([1.0, 1.0, -0.5])
    with pytest.raises(ValueError, match=r"robot_cov is not positive semi-definite"):
        e.validate(3)
    e.robot_cov = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"robot_cov is not symmetric: \|C - C\^T\| = 0.2"):
        e.validate(3)
    e = good_estimate(40)  # many parts
    e.parts_cov = e.parts_cov.copy()
    e.parts_cov[33, 1, 1] = -1e-3
    with pytest.raises(ValueError, match=r"parts_cov\[33\] is not positive"):
        e.validate(40)
    e.parts_cov[33, 1, 1] = 0.0
    assert e.validate(40) is e


THIRD_PARTY = textwrap.dedent(
    """
    import numpy as np
    from estimators import Estimate

    class Broken:
        def __init__(self, n_out=5):
            self.n_out = n_out
        def reset(self, obs, task, *, rng):
            return self._est()
        def step(self, action, obs):
            return self._est()
        def _est(self):
            n = self.n_out
            return Estimate(np.zeros(3), np.eye(3), np.zeros((n, 2)), np.zeros((n, 2, 2)))

    class NotAnEstimator:
        pass
    """
)


def test_file_spec_and_third_party_shape_error(tmp_path):
    path = tmp_path / "my_filter.py"
    path.write_text(THIRD_PARTY)
    est = make_estimator(f"{path}:Broken", n_out=5)
    assert isinstance(est, Estimator)
    e = est.reset({}, make_task(6), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"parts_mean has shape \(5, 2\), expected \(6, 2\)"):
        validate_estimate(e, 6)
    with pytest.raises(TypeError, match="lacks reset"):
        make_estimator(f"{path}:NotAnEstimator")
    with pytest.raises(ValueError, match="did you mean"):
        make_estimator(f"{path}:Brokn")


def test_module_spec_and_builtins():
    for name in ESTIMATORS:
        assert isinstance(make_estimator(name), Estimator)
    assert isinstance(make_estimator("estimators.raw:RawEstimator"), RawEstimator)
    est = make_estimator("opt-pf", n_particles=7, resampler="residual")
    assert est.n_particles == 7


@pytest.mark.parametrize(
    ("bad", "hint"), [("opt_pf", "opt-pf"), ("kalmann", "kalman"), ("sir", "sir-pf")]
)
def test_unknown_name_did_you_mean(bad, hint):
    with pytest.raises(ValueError, match=f"did you mean '{hint}'"):
        make_estimator(bad)


def test_unimportable_module():
    with pytest.raises(ValueError, match="cannot import module"):
        make_estimator("no_such_pkg.mod:Cls")


def test_raw_estimator_reports_the_reading():
    task = make_task(2, noise="high")
    vec = np.array([1, 2, 3.5, 0, 0, 0, 5, 6, 7, 8], np.float32)
    obs = {"observation": vec, "achieved_goal": vec[6:], "desired_goal": vec[6:]}
    est = RawEstimator()
    e = est.reset(obs, task, rng=np.random.default_rng(0)).validate(2)
    np.testing.assert_allclose(e.robot_mean, [1, 2, 3.5 - 2 * np.pi], rtol=1e-6)
    np.testing.assert_allclose(e.parts_mean, [[5, 6], [7, 8]])
    np.testing.assert_allclose(e.robot_cov, task.meas_cov)
    e = est.step(np.zeros(4), obs)
    np.testing.assert_allclose(e.parts_cov[1], task.part_meas_cov)


class _Absorbing(KalmanEstimator):
    """Keeps its keywords (no forwarding): any keyword is valid."""

    def __init__(self, **options: object) -> None:
        super().__init__()
        self.options = options


class _Forwarding(KalmanEstimator):
    def __init__(self, inflate: float = 2.0, **kwargs: object) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.inflate = inflate


def test_unknown_keywords_name_what_the_class_takes():
    with pytest.raises(TypeError, match=r"takes no keyword\(s\) \['n_particles'\]; it takes "
                       r"\['carry_model', 'grasp_update', 'motion', 'part_model', "
                       r"'part_process_var'\]"):  # fmt: skip
        make_estimator("kalman", n_particles=100)
    # a constructor with **kwargs may keep them (no keyword can be called unknown) or
    # forward them (then the base class's own TypeError names the keyword)
    assert make_estimator(f"{__name__}:_Absorbing", anything=1).options == {"anything": 1}
    assert make_estimator(f"{__name__}:_Forwarding", inflate=3.0).inflate == 3.0
    with pytest.raises(TypeError, match="n_particles"):
        make_estimator(f"{__name__}:_Forwarding", n_particles=100)
