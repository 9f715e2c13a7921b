"""The reproduction's summary and figures (leaderboard.reproduce, leaderboard.figures).

Synthetic records with a known answer check the verdicts; one smoke test runs a tiny real
suite through the runner and summarizes it."""

from __future__ import annotations

import argparse
import json
import random
import re
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from leaderboard.figures import crlb_curves, first_switch
from leaderboard.records import MethodSpec, RecordWriter, make_record
from leaderboard.reproduce import (
    KALMAN,
    PF,
    PF_CI,
    RAW,
    add_reproduce_parser,
    summarize,
)

VERSIONS = {"package": "0", "numpy": "0", "gymnasium": "0", "pymunk": "0", "python": "3"}
NOISES = ("low", "medium", "high")
DIFFS = ("easy", "medium", "hard")


def _rec(
    suite: str,
    method: MethodSpec,
    index: int,
    cell: dict[str, Any],
    seed_key: list[int],
    metrics: dict[str, Any],
    *,
    reference: bool = False,
    status: str = "ok",
) -> dict[str, Any]:
    return make_record(
        suite=suite,
        suite_version=1,
        split="dev",
        method=method,
        episode={
            "index": index,
            "cell": cell,
            "arrangement": seed_key[1],
            "replicate": seed_key[2],
            "reference": reference,
            "seed_key": seed_key,
        },
        seeds={"spawn_key": seed_key},
        metrics=metrics if status == "ok" else None,
        status=status,
        message=None if status == "ok" else "boom",
        wall_time=0.5,
        versions_=VERSIONS,
    )


def paper_records(
    effect: dict[str, tuple[float, float]], n_arr: int = 6, seed: int = 1
) -> list[dict[str, Any]]:
    """paper-v3 records: ``effect[noise] = (raw factor, pf factor)`` on dry and kh (the
    reference has dry 1 and kh 0.1, below the 0.25 floor, so kh_ratio = kh / 0.25)."""
    rng = np.random.default_rng(seed)
    out: list[dict[str, Any]] = []
    index = 0
    cells = [(d, n) for d in DIFFS for n in NOISES]
    rmse = {"low": 0.4, "medium": 0.8, "high": 1.6}
    for d, noise in cells:
        sc = DIFFS.index(d)
        for a in range(n_arr):
            raw_f, pf_f = effect[noise]
            jit = rng.normal(0.0, 0.01, 4)
            vals = {
                RAW: (raw_f, rmse[noise] * 1.3, math_gap(noise) + 0.3),
                PF: (pf_f, rmse[noise] * 0.9, math_gap(noise)),
                KALMAN: (pf_f * 1.1, rmse[noise], 1.0),
                PF_CI: (pf_f * 1.05, rmse[noise] * 0.95, 1.02),
            }
            for j, (m, (f, r, g)) in enumerate(vals.items()):
                metrics: dict[str, Any] = {
                    "dry": f * (1.0 + jit[j]),
                    "kh": 0.25 * f * (1.0 + jit[j]),
                    "collisions": 10,
                    "success": False,
                    "steps": 100,
                    "rmse_robot": r * (1.0 + jit[j]),
                    "crlb_gap": g + jit[j],
                }
                if m.estimator == "opt-pf":
                    metrics["kurtosis_excess"] = 1.75 + 0.05 * jit[j]
                out.append(
                    _rec(
                        "paper-v3", m, index, {"difficulty": d, "noise": noise}, [sc, a, 0], metrics
                    )
                )
            index += 1
    for sc, d in enumerate(DIFFS):
        for a in range(n_arr):
            out.append(
                _rec(
                    "paper-v3",
                    RAW,
                    index,
                    {"difficulty": d, "noise": "none"},
                    [sc, a, 0],
                    {"dry": 1.0, "kh": 0.1, "collisions": 0, "success": True, "steps": 50},
                    reference=True,
                )
            )
            index += 1
    return out


def math_gap(noise: str) -> float:
    return {"low": 1.5, "medium": 1.3, "high": 1.1}[noise]


def crlb_records(n_runs: int = 12, length: int = 60, seed: int = 2) -> list[dict[str, Any]]:
    """crlb-v3 records: a smooth bound in engage, a jagged one in move; gap 1.5 at low
    noise, 1.1 at high."""
    rng = np.random.default_rng(seed)
    out = []
    index = 0
    for noise, s2 in (("low", 0.2), ("medium", 1.0), ("high", 5.0)):
        for r in range(n_runs):
            sw = 15 + int(rng.integers(0, 10))
            phase = ["engage" if k < sw else "move" for k in range(length)]
            full = np.array(
                [s2 if k < sw else s2 * (1.0 + 0.5 * (k % 2)) for k in range(length)], float
            )
            gap = math_gap(noise)
            sq = full * gap**2 * rng.uniform(0.8, 1.2, length)
            valid = [k < sw + 10 for k in range(length)]
            seed_b = [float(full[k] * 0.5) if valid[k] else None for k in range(length)]
            metrics = {
                "sq_err": sq.tolist(),
                "bound_full_sq": full.tolist(),
                "bound_seed_sq": seed_b,
                "seed_valid": valid,
                "phase": phase,
                "rmse_robot": float(np.sqrt(sq.mean())),
                "crlb_gap": float(np.sqrt(sq.mean() / full.mean())),
            }
            out.append(
                _rec(
                    "crlb-v3", PF, index, {"difficulty": "hard", "noise": noise}, [0, 0, r], metrics
                )
            )
            index += 1
    return out


def write(path: Path, recs: list[dict[str, Any]]) -> None:
    with RecordWriter(path, fsync=False) as w:
        for r in recs:
            w.append(r)


def verdicts(md: str) -> dict[str, str]:
    return dict(re.findall(r"\| \(([a-e])\) [^|]*\| \*\*([a-z ]+)\*\* \|", md))


CLEAR = {"low": (1.10, 1.02), "medium": (3.0, 1.2), "high": (6.0, 2.0)}


def test_clear_pf_win_marks_claims_held_and_draws_figures(tmp_path: Path) -> None:
    write(tmp_path / "paper-v3-dev.jsonl", paper_records(CLEAR))
    write(tmp_path / "crlb-v3-dev.jsonl", crlb_records())
    path = summarize(tmp_path, tmp_path / "out")
    md = path.read_text()
    v = verdicts(md)
    assert v == {"a": "held", "b": "held", "c": "held", "d": "held", "e": "held"}, v
    assert "**Yes**" in md  # closed-loop PF beats Kalman on rmse_robot at every level
    assert "EXCESS kurtosis" in md and "**appear**" in md
    figs = tmp_path / "out" / "figures"
    for i in range(1, 7):
        png = figs / f"fig{i}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for i in range(4, 7):
        assert (figs / f"fig{i}.csv").read_text().startswith("axis,x,runs")


def test_no_pf_effect_marks_claims_not_held(tmp_path: Path) -> None:
    same = {n: (2.0, 2.0) for n in NOISES}
    recs = paper_records(same)
    for r in recs:  # the PF's kurtosis Gaussian, and worse than Kalman on rmse
        if r["method"]["label"] == PF.label:
            r["metrics"]["kurtosis_excess"] = 0.0 + 0.01 * (r["episode"]["index"] % 3)
            r["metrics"]["rmse_robot"] *= 2.0
    write(tmp_path / "paper-v3-dev.jsonl", recs)
    md = summarize(tmp_path).read_text()
    v = verdicts(md)
    assert v["b"] == "not held"
    assert v["a"] in ("inconclusive", "not held")
    assert v["e"] == "not held"
    assert v["d"] == "inconclusive"  # no crlb-v3 records: not measured
    assert "**No**" in md
    assert "Figs 4–6" in md and "Not drawn" in md
    assert (tmp_path / "figures" / "fig1.png").is_file()
    assert not (tmp_path / "figures" / "fig4.png").exists()


def test_summary_is_deterministic_and_order_free(tmp_path: Path) -> None:
    recs = paper_records(CLEAR, n_arr=3) + crlb_records(n_runs=4)
    recs.append(
        _rec(
            "paper-v3",
            MethodSpec("nav", "sir-pf"),
            0,
            {"difficulty": "easy", "noise": "low"},
            [0, 0, 0],
            {},
            status="error",
        )
    )
    a, b = tmp_path / "a", tmp_path / "b"
    write(a / "all.jsonl", recs)
    shuffled = list(recs)
    random.Random(0).shuffle(shuffled)
    write(b / "all.jsonl", shuffled)
    first = summarize(a, figures=False).read_bytes()
    assert summarize(a).read_bytes() == first  # drawing the figures changes nothing in it
    assert summarize(b, figures=False).read_bytes() == first
    assert b"1 error/timeout records" in first


def test_crlb_curves_align_and_combine_in_squared_domain() -> None:
    m1 = {
        "sq_err": [1.0, 4.0, 9.0],
        "bound_full_sq": [1.0, 1.0, 1.0],
        "bound_seed_sq": [1.0, None, 1.0],
        "seed_valid": [True, False, True],
        "phase": ["engage", "move", "move"],
    }
    m2 = {
        "sq_err": [3.0, 0.0, 1.0, 1.0],
        "bound_full_sq": [3.0, 3.0, 3.0, 3.0],
        "bound_seed_sq": [2.0, 2.0, 2.0, 2.0],
        "seed_valid": [True, True, True, True],
        "phase": ["engage", "engage", "move", "move"],
    }
    c = crlb_curves([m1, m2, {"rmse_robot": 1.0}], "low")
    assert c is not None and c.n_runs == 2 and c.n_aligned == 2
    np.testing.assert_allclose(c.rmse[:3], np.sqrt([2.0, 2.0, 5.0]))
    np.testing.assert_allclose(c.full[:4], np.sqrt([2.0, 2.0, 2.0, 3.0]))
    np.testing.assert_allclose(c.seed[:2], np.sqrt([1.5, 2.0]))  # only valid runs
    assert list(c.count) == [2, 2, 2, 1]
    # aligned at the first engage→move switch: m1 at k = 1, m2 at k = 2
    assert first_switch(m1["phase"]) == 1 and first_switch(m2["phase"]) == 2
    i0 = int(np.flatnonzero(c.aligned_t == 0)[0])
    np.testing.assert_allclose(c.aligned_rmse[i0], np.sqrt((4.0 + 1.0) / 2))
    assert c.aligned_move_frac[i0] == 1.0
    assert crlb_curves([{"sq_err": [1.0]}], "low") is None


TINY = textwrap.dedent(
    """
    name = "paper-v3"
    version = 1
    description = "tiny stand-in for paper-v3: p = 2, one cell, one arrangement"
    truth = "env"
    bound = "env"
    time_budget_s = 60.0
    metrics = ["dry_ratio", "kh_ratio", "dry", "kh", "collisions", "success", "rmse_robot"]

    [task]
    n_parts = 2
    noise_model = "gaussian"

    [grid]
    difficulty = ["easy"]
    noise = ["low"]

    [episodes]
    arrangements = 1
    replicates = 1
    seed_axes = ["difficulty"]

    [reference]
    noise = "none"
    policy = "nav"
    estimator = "raw"
    """
)


@pytest.fixture(scope="module")
def tiny_records(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from leaderboard.runner import run_suite

    d = tmp_path_factory.mktemp("tiny")
    suite = d / "tiny.toml"
    suite.write_text(TINY)
    s = run_suite(
        str(suite),
        [RAW],
        "leaderboard.evaluate:evaluate_episode",
        out_dir=d / "records",
        progress=False,
        fsync=False,
    )
    assert s.ok == 2, s
    return d / "records"


def test_summarize_real_records(tiny_records: Path, tmp_path: Path) -> None:
    path = summarize(tiny_records, tmp_path)
    md = path.read_text()
    assert "nav(raw)" in md and "easy (23)" in md
    assert (tmp_path / "figures" / "fig1.png").is_file()
    assert set(verdicts(md).values()) <= {"inconclusive", "held", "not held"}
    assert len(verdicts(md)) == 5
    assert summarize(tiny_records, tmp_path).read_text() == md


def test_cli_hook_summary_only(tiny_records: Path, tmp_path: Path) -> None:
    parser = argparse.ArgumentParser(prog="parts-bench")
    sub = parser.add_subparsers(dest="command", required=True)
    add_reproduce_parser(sub)
    out = tmp_path / "rep"
    out.mkdir()
    for f in tiny_records.glob("*.jsonl"):
        (out / f.name).write_bytes(f.read_bytes())
    args = parser.parse_args(["reproduce", "--summary-only", "--out", str(out)])
    assert args.func(args) == 0
    assert (out / "summary.md").is_file()
    args = parser.parse_args(["reproduce", "--quick", "--workers", "3"])
    assert args.quick and args.workers == 3 and args.out is None
    json.dumps(vars(args), default=str)


def test_crlb_records_without_per_step_keys_are_reported(tmp_path: Path) -> None:
    recs = crlb_records(n_runs=3)
    for r in recs:
        r["metrics"] = {"rmse_robot": 1.0, "crlb_gap": 1.0}
    write(tmp_path / "paper-v3-dev.jsonl", paper_records(CLEAR, n_arr=2))
    write(tmp_path / "crlb-v3-dev.jsonl", recs)
    md = summarize(tmp_path, figures=False).read_text()
    assert "lack the per-step keys" in md and "`sq_err`" in md
    assert verdicts(md)["d"] == "inconclusive"


def test_reproduce_orchestrates_both_suites_and_skips_crlb_when_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import leaderboard.reproduce as rp
    import leaderboard.runner as runner

    calls: list[tuple[str, list[str], bool]] = []
    data = {"paper-v3": paper_records(CLEAR, n_arr=2), "crlb-v3": crlb_records(n_runs=3)}

    def fake_run_suite(suite: str, methods: Any, fn: str, **kw: Any) -> runner.RunSummary:
        assert fn == rp.EPISODE_FN and kw["workers"] == 2
        calls.append((suite, [m.label for m in methods], kw["quick"]))
        path = Path(kw["out_dir"]) / f"{suite}-dev.jsonl"
        write(path, [{**r, "suite": suite} for r in data[suite]])
        return runner.RunSummary(path, len(data[suite]), 0, len(data[suite]), 0, 0, 0.1)

    monkeypatch.setattr(runner, "run_suite", fake_run_suite)
    monkeypatch.setattr(rp, "crlb_unavailable", lambda: None)
    path = rp.reproduce(tmp_path / "a", workers=2)
    assert [c[0] for c in calls] == ["paper-v3", "crlb-v3"]
    assert calls[0][1] == [RAW.label, PF.label, KALMAN.label, PF_CI.label]
    assert calls[1][1] == [PF.label]
    timing = json.loads((tmp_path / "a" / "timing.json").read_text())
    assert set(timing["suites"]) == {"paper-v3", "crlb-v3"}
    assert verdicts(path.read_text())["d"] == "held"
    assert "timing (wall" in capsys.readouterr().out

    calls.clear()
    monkeypatch.setattr(rp, "crlb_unavailable", lambda: "leaderboard.eq9 is not installed")
    path = rp.reproduce(tmp_path / "b", quick=True, progress=False)
    assert [c[0] for c in calls] == ["paper-v3"] and calls[0][2] is True
    assert "skipping crlb-v3" in capsys.readouterr().err
    md = path.read_text()
    assert "Not drawn" in md and verdicts(md)["d"] == "inconclusive"
    assert "`paper-v3 (dev)`" in md and "the quick subset" in md and verdicts(md)["b"] == "held"


def test_truncation_dominated_cells_are_marked_in_summary_and_figures(tmp_path: Path) -> None:
    """nav(raw) at low noise and easy difficulty ran to the step limit in all 6 episodes:
    the outcome table, claim (a)'s caveat and Fig 1 say so; nothing else is marked."""
    recs = paper_records(CLEAR)
    for r in recs:
        if r["episode"].get("reference"):
            continue  # old-style records: outcome derived from success (True) -> success
        c = r["episode"]["cell"]
        trunc = r["method"]["label"] == RAW.label and c == {"difficulty": "easy", "noise": "low"}
        r["metrics"]["outcome"] = "truncated" if trunc else "policy_stop"
        r["metrics"]["policy_done"] = not trunc
    write(tmp_path / "paper-v3-dev.jsonl", recs)
    md = summarize(tmp_path, figures=False).read_text()
    assert "| low | easy (23) | nav(raw) | 6 |" in md  # the Figs 1-3 table, unchanged
    assert (
        "| low | easy | nav(raw) | 6 | 0 % (0/6) | 0 % (0/6) | 0 % (0/6) | 100 % (6/6) † | 0 |"
        in md
    )
    assert (
        "| low | medium | nav(raw) | 6 | 0 % (0/6) | 100 % (6/6) | 0 % (0/6) | 0 % (0/6) | 0 |"
        in md
    )
    assert "| none | easy | nav(raw) [noise-free reference] | 6 | 100 % (6/6) |" in md
    a = md.split("### (a)")[1].split("### (b)")[0]
    assert (
        "**caveat**: rests on truncated episodes: 6 of 6 in cells `nav(raw)` noise low, "
        "easy (6/6) (in each" in a
    )
    b = md.split("### (b)")[1].split("### (c)")[0]
    assert "caveat" not in b
    assert re.search(r"\| \(a\) [^|]*\| \*\*[a-z ]+\*\* \| rests on truncated episodes", md)
    assert re.search(r"\| \(b\) [^|]*\| \*\*[a-z ]+\*\* \| – \|", md)
    assert "Caveat** (the dry and kh" not in md  # the question's methods are not truncated
    assert "episodes truncated: fig1 `nav(raw)` at easy." in md
    assert verdicts(md)["b"] == "held"  # the caveat changes no verdict


def test_task_figure_marks_truncated_points(tmp_path: Path) -> None:
    from matplotlib import rc_context

    from leaderboard.figures import TRUNCATED_CAPTION, TRUNCATED_MARK, plot_task_figure
    from leaderboard.stats import CI

    ci = CI(1.5, 1.2, 1.8, 6)
    series = {
        lbl: {m: {d: ci for d in DIFFS} for m in ("dry_ratio", "kh_ratio")}
        for lbl in (RAW.label, PF.label)
    }
    with rc_context({"svg.fonttype": "none"}):  # text stays text in the SVG
        marked = plot_task_figure(
            tmp_path / "marked.svg", "low", series, truncated={RAW.label: {"easy", "hard"}}
        ).read_text()
        plain = plot_task_figure(tmp_path / "plain.svg", "low", series).read_text()
    assert marked.count('id="truncated-mark') == 4  # two points on each of the two panels
    assert TRUNCATED_MARK in marked and TRUNCATED_CAPTION.split(":")[1].strip()[:20] in marked
    assert 'id="truncated-caption"' in marked
    assert "truncated-mark" not in plain and "truncated-caption" not in plain


def _withheld_records(rw_factor: float, ekf_factor: float, n: int = 12) -> list[dict[str, Any]]:
    """withheld-v2 records: the random-walk KF's and the EKF's RMSE as factors of the PF's,
    per run, with the per-phase summaries."""
    from leaderboard.reproduce import EKF, KALMAN_RW, SIR_CL

    rng = np.random.default_rng(2)
    out: list[dict[str, Any]] = []
    index = 0
    for noise in NOISES:
        for i in range(n):
            base = 0.5 + 0.1 * rng.random()
            for m, f in ((PF, 1.0), (SIR_CL, 1.0), (KALMAN_RW, rw_factor), (EKF, ekf_factor)):
                metrics = {
                    "rmse_robot": base * f,
                    "crlb_gap": f,
                    "nees_robot": 1.0,
                    "rmse_engage": base * f,
                    "rmse_move": base * f,
                    "bound_full_engage": 0.2,
                    "bound_full_move": 0.2,
                    "bound_seed_valid": 0.1,
                }
                key = [0, i % 4, i // 4]
                out.append(_rec("withheld-v2", m, index, {"noise": noise}, key, metrics))
            index += 1
    return out


def test_withheld_section_states_what_the_closed_loop_model_buys(tmp_path: Path) -> None:
    write(tmp_path / "paper-v3-dev.jsonl", paper_records(CLEAR, n_arr=2))
    md = summarize(tmp_path, figures=False).read_text()
    assert "## The central finding, in two parts" in md and "no withheld-v2 records" in md
    write(tmp_path / "withheld-v2-dev.jsonl", _withheld_records(1.5, 1.0))
    md = summarize(tmp_path, figures=False).read_text()
    assert "12 runs per noise level (4 arrangements × 3 noise replicates" in md
    assert "closed-loop PF is significantly better at every noise level" in md
    assert "+50.0 % [+50.0, +50.0] (PF lower)" in md
    assert "an EKF) does as well or better at every noise level: the gain is the motion" in md
    assert "| low | 0.2 [0.2, 0.2] | 0.2 [0.2, 0.2] | 0.1 [0.1, 0.1] |" in md
    write(tmp_path / "withheld-v2-dev.jsonl", _withheld_records(1.0, 1.2))
    md = summarize(tmp_path, figures=False).read_text()
    assert "closed-loop PF is not distinguishable from it at any noise level" in md
    assert "EKF on the same closed-loop map is worse" in md
    # the random walk wins: no gain is claimed for the closed-loop model
    write(tmp_path / "withheld-v2-dev.jsonl", _withheld_records(0.7, 0.9))
    md = summarize(tmp_path, figures=False).read_text()
    assert "closed-loop PF is significantly worse at every noise level" in md
    assert "does as well or better at every noise level (EKF relative" in md
    assert "the gain is the motion model's" not in md


def _verdicts_fh(md: str) -> dict[str, str]:
    return dict(re.findall(r"\| \(([f-h])\) [^|]*\| \*\*([a-z ]+)\*\* \|", md))


def test_the_three_claims_round_one_left_unchecked(tmp_path: Path) -> None:
    """(f) no change with difficulty at low noise, (g) the improvement does not fall with
    noise, (h) fewer collisions: decided from the records, each way."""
    recs = paper_records(CLEAR)
    write(tmp_path / "paper-v3-dev.jsonl", recs)
    v = _verdicts_fh(summarize(tmp_path, figures=False).read_text())
    # CLEAR: the PF's gain grows with noise; equal collisions; no difficulty effect
    assert v == {"f": "held", "g": "held", "h": "inconclusive"}, v
    for r in recs:
        m, cell = r["metrics"], r["episode"]["cell"]
        if r["method"]["label"] == PF.label and m:
            m["collisions"] = 4 + r["episode"]["index"] % 3
        if r["method"]["label"] in (PF.label, RAW.label) and m:
            if cell["noise"] == "low" and cell["difficulty"] == "hard":
                for key in ("dry", "kh"):  # harder is worse for both: the PF's gain is kept
                    m[key] *= 1.5
        if r["method"]["label"] == RAW.label and m and cell["noise"] == "high":
            for key in ("dry", "kh"):  # raw as good as the PF at high noise: the gain falls
                m[key] /= 3.0
    write(tmp_path / "paper-v3-dev.jsonl", recs)
    v = _verdicts_fh(summarize(tmp_path, figures=False).read_text())
    assert v == {"f": "not held", "g": "not held", "h": "held"}, v


def test_claims_c_and_d_are_restated_with_the_seed_bound_and_without_the_transient(
    tmp_path: Path,
) -> None:
    from leaderboard.reproduce import _seed_gap

    write(tmp_path / "paper-v3-dev.jsonl", paper_records(CLEAR, n_arr=2))
    write(tmp_path / "crlb-v3-dev.jsonl", crlb_records())
    md = summarize(tmp_path, figures=False).read_text()
    assert "against the seed's own (invalid) eq. 10 bound the claim is" in md
    assert "RMSE / bound low" in md
    assert "without the first 30 steps" in md
    # RMSE over the seed bound on its valid steps only
    m = {"sq_err": [4.0, 1.0, 9.0], "bound_seed_sq": [1.0, 1.0, 0.0], "seed_valid": [1, 1, 0]}
    assert _seed_gap(m) == pytest.approx(np.sqrt(2.5))
