"""Regenerate ``tests/fixtures/stonesoup_pcrb.json``: Stone Soup's PCRB on linear-Gaussian cases.

An external reference for ``leaderboard/crlb.py``: Stone Soup's
:class:`stonesoup.metricgenerator.pcrbmetric.PCRBMetric` (a Riccati recursion of Tichavský,
Muravchik and Nehorai 1998) run on static-sensor linear-Gaussian cases, with the matrices of
each case and Stone Soup's per-step output written to a JSON fixture. The CI test
``tests/test_crlb_stonesoup.py`` feeds the same matrices through the project's own bound and
compares it with the fixture using numpy only, so CI does not need Stone Soup. Rerun with::

    pip install stonesoup==1.9.1 && python benchmarks/stonesoup_pcrb_fixtures.py
    python benchmarks/stonesoup_pcrb_fixtures.py --check   # recompute, compare, write nothing

What PCRBMetric computes (``_compute_pcrb_single`` in Stone Soup 1.9.1), per ground-truth
path of ``K + 1`` states at times ``t_0 .. t_K``:

* ``J_0 = P_0⁻¹`` (the prior's covariance, no measurement at ``t_0``);
* ``J_k = (F_k J_{k-1}⁻¹ F_kᵀ + Q_k)⁻¹ + Σ_sensors irf · H_kᵀ R⁻¹ H_k`` for ``k = 1 .. K``,
  with ``F_k`` the transition model's Jacobian at the true state ``x_k`` over
  ``t_k − t_{k-1}``, ``Q_k`` its covariance and ``H_k`` the measurement model's Jacobian
  (``translation_offset`` set to the sensor location when the model has one);
* output ``inverse_j`` (``(K+1, d, d)``, the bound's covariance ``J_k⁻¹``),
  ``position_RMSE = sqrt(Σ_{i ∈ position_mapping} J_k⁻¹[i, i])`` and ``velocity_RMSE``
  likewise.

The cases use one static sensor, ``irf = 1``, a constant step ``dt`` and
:class:`~stonesoup.models.measurement.linear.LinearGaussian` (no ``translation_offset``, so
the sensor's location does not enter and ``H``, ``F`` and ``Q`` are constant): exactly the
project's :func:`leaderboard.crlb.posterior_crlb` with ``J0 = P_0⁻¹``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "stonesoup_pcrb.json"
#: The Stone Soup release the committed fixture was generated with.
STONESOUP_VERSION = "1.9.1"
#: Transitions per case (``K``); each path has ``K + 1`` states.
N_STEPS = 50
INSTALL_HINT = f"pip install stonesoup=={STONESOUP_VERSION}"


def _require_stonesoup() -> str:
    try:
        import stonesoup
    except ImportError as exc:  # pragma: no cover - exercised only without Stone Soup
        raise SystemExit(
            "stonesoup is not installed; it is needed only to regenerate the fixture "
            f"(CI uses the committed {FIXTURE.relative_to(ROOT)}). Install it with: "
            f"{INSTALL_HINT}"
        ) from exc
    return str(stonesoup.__version__)


def _case_specs() -> list[dict[str, Any]]:
    """The Stone Soup models of each case (built lazily: Stone Soup is imported here)."""
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import (
        CombinedLinearGaussianTransitionModel,
        ConstantVelocity,
        KnownTurnRate,
        RandomWalk,
    )

    return [
        {
            "name": "cv2d_unequal_axes",
            "description": (
                "2-D constant velocity (x, vx, y, vy), non-identity F = [[1, dt], [0, 1]] per "
                "axis, unequal process noise per axis (q = 0.05, 0.4), position-only "
                "measurement H (2x4) with unequal variances, diagonal P0, dt = 1 s"
            ),
            "transition": CombinedLinearGaussianTransitionModel(
                [ConstantVelocity(0.05), ConstantVelocity(0.4)]
            ),
            "measurement": LinearGaussian(
                ndim_state=4, mapping=(0, 2), noise_covar=np.diag([0.5, 2.0])
            ),
            "P0": np.diag([4.0, 1.0, 9.0, 0.25]),
            "dt": 1.0,
            "position_mapping": (0, 2),
            "velocity_mapping": (1, 3),
        },
        {
            "name": "rw2d_correlated",
            "description": (
                "2-D random walk (x, y), F = I, unequal process noise (q = 0.06, 0.3), "
                "identity H with a correlated R, correlated P0, dt = 1 s (the environment's "
                "own F = I, H = I shape)"
            ),
            "transition": CombinedLinearGaussianTransitionModel(
                [RandomWalk(0.06), RandomWalk(0.3)]
            ),
            "measurement": LinearGaussian(
                ndim_state=2, mapping=(0, 1), noise_covar=np.array([[0.2, 0.05], [0.05, 0.4]])
            ),
            "P0": np.array([[1.0, 0.3], [0.3, 2.0]]),
            "dt": 1.0,
            "position_mapping": (0, 1),
            "velocity_mapping": None,
        },
        {
            "name": "turn2d_coupled",
            "description": (
                "2-D known turn rate (omega = 0.2 rad/s): F couples the x and y axes, unequal "
                "turn noise (q = 0.1, 0.02), position-only H with a correlated R, a full "
                "correlated P0, dt = 0.5 s"
            ),
            "transition": KnownTurnRate(
                turn_noise_diff_coeffs=np.array([0.1, 0.02]), turn_rate=0.2
            ),
            "measurement": LinearGaussian(
                ndim_state=4, mapping=(0, 2), noise_covar=np.array([[1.0, -0.3], [-0.3, 0.6]])
            ),
            "P0": np.array(
                [
                    [5.0, 0.5, 1.0, 0.0],
                    [0.5, 2.0, 0.0, 0.2],
                    [1.0, 0.0, 3.0, -0.4],
                    [0.0, 0.2, -0.4, 1.5],
                ]
            ),
            "dt": 0.5,
            "position_mapping": (0, 2),
            "velocity_mapping": (1, 3),
        },
    ]


def _run_case(spec: dict[str, Any], n_steps: int) -> dict[str, Any]:
    """Run PCRBMetric through a MultiManager on one noiseless truth path of the case."""
    from stonesoup.metricgenerator.manager import MultiManager
    from stonesoup.metricgenerator.pcrbmetric import PCRBMetric
    from stonesoup.types.array import StateVector, StateVectors
    from stonesoup.types.groundtruth import GroundTruthPath, GroundTruthState
    from stonesoup.types.state import GaussianState

    transition = spec["transition"]
    measurement = spec["measurement"]
    d = transition.ndim_state
    dt = datetime.timedelta(seconds=spec["dt"])
    t0 = datetime.datetime(2024, 1, 1)
    x0 = StateVector(np.linspace(1.0, 2.0, d))
    # The truth only sets the linearisation point and the step times: the models are linear.
    truth = GroundTruthPath([GroundTruthState(x0, timestamp=t0)])
    for k in range(1, n_steps + 1):
        x = transition.function(truth[-1], noise=False, time_interval=dt)
        truth.append(GroundTruthState(x, timestamp=t0 + k * dt))
    prior = GaussianState(x0, spec["P0"], timestamp=t0)
    generator = PCRBMetric(
        prior=prior,
        transition_model=transition,
        measurement_model=measurement,
        sensor_locations=StateVectors([[0.0], [0.0]]),  # one static sensor at the origin
        position_mapping=spec["position_mapping"],
        velocity_mapping=spec["velocity_mapping"],
    )
    manager = MultiManager([generator])
    manager.add_data({"groundtruth_paths": [truth]})
    value = manager.generate_metrics()["pcrb_generator"]["PCRB Metrics"].value

    F = np.asarray(transition.matrix(time_interval=dt), dtype=float)
    Q = np.asarray(transition.covar(time_interval=dt), dtype=float)
    H = np.asarray(measurement.matrix(), dtype=float)
    R = np.asarray(measurement.covar(), dtype=float)
    out: dict[str, Any] = {
        "name": spec["name"],
        "description": spec["description"],
        "transition_model": type(transition).__name__,
        "dt": spec["dt"],
        "n_steps": n_steps,
        "n_sensors": 1,
        "irf": 1.0,
        "F": F.tolist(),
        "Q": Q.tolist(),
        "H": H.tolist(),
        "R": R.tolist(),
        "P0": np.asarray(spec["P0"], dtype=float).tolist(),
        "position_mapping": list(spec["position_mapping"]),
        "velocity_mapping": (
            None if spec["velocity_mapping"] is None else list(spec["velocity_mapping"])
        ),
        "inverse_j": np.asarray(value["inverse_j"], dtype=float).tolist(),
        "position_RMSE": np.asarray(value["position_RMSE"], dtype=float).tolist(),
    }
    if spec["velocity_mapping"] is not None:
        out["velocity_RMSE"] = np.asarray(value["velocity_RMSE"], dtype=float).tolist()
    return out


def compute_fixture(n_steps: int = N_STEPS) -> dict[str, Any]:
    """Run every case through Stone Soup's PCRBMetric; the fixture's content as a dict."""
    version = _require_stonesoup()
    return {
        "generator": "benchmarks/stonesoup_pcrb_fixtures.py",
        "rerun": f"{INSTALL_HINT} && python benchmarks/stonesoup_pcrb_fixtures.py",
        "stonesoup_version": version,
        "numpy_version": np.__version__,
        "quantity": (
            "PCRBMetric value per step k = 0..n_steps: inverse_j = J_k^-1 (J_0 = P0^-1, "
            "J_k = (F J_{k-1}^-1 F^T + Q)^-1 + H^T R^-1 H), position_RMSE, velocity_RMSE"
        ),
        "cases": [_run_case(spec, n_steps) for spec in _case_specs()],
    }


def _max_rel_diff(a: Any, b: Any) -> float:
    """``max |a − b| / max |b|`` (relative to the largest entry; ``inf`` on a shape change)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        return float("inf")
    return float(np.max(np.abs(x - y), initial=0.0) / max(float(np.max(np.abs(y))), 1e-300))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=FIXTURE, help="fixture path to write")
    parser.add_argument(
        "--check",
        action="store_true",
        help="recompute and compare with the existing fixture instead of writing it",
    )
    args = parser.parse_args(argv)
    data = compute_fixture()
    if data["stonesoup_version"] != STONESOUP_VERSION:
        print(
            f"warning: stonesoup {data['stonesoup_version']} installed, the fixture is pinned "
            f"to {STONESOUP_VERSION} ({INSTALL_HINT})",
            file=sys.stderr,
        )
    if args.check:
        old = json.loads(args.out.read_text())
        worst = 0.0
        for new_case, old_case in zip(data["cases"], old["cases"], strict=True):
            for key in ("F", "Q", "H", "R", "P0", "inverse_j", "position_RMSE"):
                worst = max(worst, _max_rel_diff(new_case[key], old_case[key]))
        print(f"max relative difference (to the largest entry) from {args.out}: {worst:.3e}")
        return 0 if worst <= 1e-9 else 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.out} ({len(data['cases'])} cases, stonesoup {data['stonesoup_version']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
