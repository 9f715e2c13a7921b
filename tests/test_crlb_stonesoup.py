"""The project's posterior CRLB against Stone Soup's ``PCRBMetric`` (an external reference).

``tests/fixtures/stonesoup_pcrb.json`` holds three static-sensor linear-Gaussian cases (a
constant-velocity model with unequal axes, a random walk with correlated ``R`` and ``P_0``,
a known-turn-rate model whose ``F`` couples the axes) and Stone Soup 1.9.1's per-step output
for each, written by ``benchmarks/stonesoup_pcrb_fixtures.py`` (rerun:
``pip install stonesoup==1.9.1 && python benchmarks/stonesoup_pcrb_fixtures.py``).

What is compared, per step ``k = 0 .. K`` (``K = 50``):

* Stone Soup's ``inverse_j[k]`` (``J_k⁻¹``, ``J_0 = P_0⁻¹``,
  ``J_k = (F J_{k-1}⁻¹ Fᵀ + Q)⁻¹ + Hᵀ R⁻¹ H``) with ``inv(J[k])`` of the project's
  :func:`leaderboard.crlb.posterior_crlb` ``(F, Q, R, J0=P_0⁻¹, H=H)``, and with
  :func:`leaderboard.crlb.tichavsky_general` on the ``D`` terms of
  :func:`leaderboard.crlb.tichavsky_terms` (the general ``D22 − D21 (J + D11)⁻¹ D12`` form);
* Stone Soup's ``position_RMSE`` / ``velocity_RMSE`` with the project's
  :func:`leaderboard.crlb.crlb_position` on the position / velocity axes.

The tolerance is relative: ``max |project − stonesoup| ≤ 1e-6 · max |stonesoup|`` over each
case's whole ``(K+1, d, d)`` stack (every entry of the bound is also within ``1e-6``
absolutely, the entries being O(1)). The CI path is numpy only; the live test (Stone Soup
importable) reruns the generator and checks the fixture has not drifted from Stone Soup.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from leaderboard.crlb import crlb_position, posterior_crlb, tichavsky_general, tichavsky_terms

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "stonesoup_pcrb.json"
GENERATOR = ROOT / "benchmarks" / "stonesoup_pcrb_fixtures.py"
RTOL = 1e-6


def _load() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(FIXTURE.read_text())
    return data


DATA = _load()
CASES = DATA["cases"]
IDS = [c["name"] for c in CASES]


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    """``max |a − ref| / max |ref|``."""
    assert a.shape == ref.shape, (a.shape, ref.shape)
    return float(np.max(np.abs(a - ref)) / np.max(np.abs(ref)))


def _project_bound(case: dict[str, Any]) -> np.ndarray:
    """The project's information ``J_0 .. J_K`` for the case (via ``posterior_crlb``)."""
    K = case["n_steps"]
    F = np.broadcast_to(np.asarray(case["F"]), (K, *np.shape(case["F"])))
    J0 = np.linalg.inv(np.asarray(case["P0"]))
    return posterior_crlb(F, case["Q"], case["R"], J0, H=case["H"])


def test_fixture_shape() -> None:
    assert DATA["stonesoup_version"] == "1.9.1"
    assert len(CASES) >= 3
    for case in CASES:
        d = np.shape(case["F"])[0]
        assert case["n_sensors"] == 1 and case["irf"] == 1.0
        assert np.shape(case["inverse_j"]) == (case["n_steps"] + 1, d, d)
        assert np.shape(case["position_RMSE"]) == (case["n_steps"] + 1,)
    # at least one non-identity F, one case with unequal axis variances
    assert any(not np.allclose(c["F"], np.eye(np.shape(c["F"])[0])) for c in CASES)
    assert any(len(set(np.diag(c["R"]))) > 1 for c in CASES)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_posterior_crlb_matches_stonesoup(case: dict[str, Any]) -> None:
    ref = np.asarray(case["inverse_j"])
    J = _project_bound(case)
    P = np.linalg.inv(J)
    assert _rel(P, ref) <= RTOL
    assert np.max(np.abs(P - ref)) <= 1e-6
    # and in the information domain (Stone Soup's J_k = inverse_j[k]⁻¹)
    assert _rel(J, np.linalg.inv(ref)) <= RTOL
    # Stone Soup's step 0 is the prior alone (no measurement at t_0): P_0 itself
    assert np.allclose(P[0], case["P0"], rtol=1e-12, atol=1e-12)
    if np.array_equal(case["H"], np.eye(J.shape[1])):  # the environment's own call, H = None
        J_env = posterior_crlb(
            np.broadcast_to(np.asarray(case["F"]), (case["n_steps"], *J.shape[1:])),
            case["Q"],
            case["R"],
            np.linalg.inv(np.asarray(case["P0"])),
        )
        assert _rel(np.linalg.inv(J_env), ref) <= RTOL


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_comparison_is_sensitive(case: dict[str, Any]) -> None:
    """A 1e-3 relative change of Q or R moves the bound well beyond the tolerance."""
    ref = np.asarray(case["inverse_j"])
    for key in ("Q", "R"):
        bumped = dict(case, **{key: (1 + 1e-3) * np.asarray(case[key])})
        assert _rel(np.linalg.inv(_project_bound(bumped)), ref) > 10 * RTOL, key


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_tichavsky_general_matches_stonesoup(case: dict[str, Any]) -> None:
    K = case["n_steps"]
    F = np.broadcast_to(np.asarray(case["F"]), (1, K, *np.shape(case["F"])))
    D11, D12, D22 = tichavsky_terms(F, case["Q"], case["R"], H=case["H"])
    J = tichavsky_general(D11, D12, D22, np.linalg.inv(np.asarray(case["P0"])))
    assert _rel(np.linalg.inv(J), np.asarray(case["inverse_j"])) <= RTOL


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_rmse_bounds_match_stonesoup(case: dict[str, Any]) -> None:
    J = _project_bound(case)
    pos = crlb_position(J, axes=tuple(case["position_mapping"]))
    assert _rel(pos, np.asarray(case["position_RMSE"])) <= RTOL
    if case["velocity_mapping"] is not None:
        vel = crlb_position(J, axes=tuple(case["velocity_mapping"]))
        assert _rel(vel, np.asarray(case["velocity_RMSE"])) <= RTOL


def test_fixture_matches_live_stonesoup() -> None:
    """Rerun the generator with Stone Soup installed; the committed fixture must not drift."""
    stonesoup = pytest.importorskip("stonesoup")
    spec = importlib.util.spec_from_file_location("stonesoup_pcrb_fixtures", GENERATOR)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    live = module.compute_fixture(n_steps=CASES[0]["n_steps"])
    assert live["stonesoup_version"] == stonesoup.__version__
    assert [c["name"] for c in live["cases"]] == IDS
    for new, old in zip(live["cases"], CASES, strict=True):
        for key in ("F", "Q", "H", "R", "P0", "inverse_j", "position_RMSE"):
            np.testing.assert_allclose(new[key], old[key], rtol=1e-9, atol=1e-12, err_msg=key)
        assert new.get("velocity_RMSE") is None or np.allclose(
            new["velocity_RMSE"], old["velocity_RMSE"], rtol=1e-9, atol=1e-12
        )
