"""Records, suites, the runner (workers, Dask, kill/resume, errors, timeouts) and the board,
with a fast toy episode function in place of the environment."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from leaderboard.board import build_board, render_markdown
from leaderboard.publish import write_board
from leaderboard.records import (
    SCHEMA_VERSION,
    MethodSpec,
    RecordWriter,
    done_keys,
    latest_records,
    make_record,
    method_label,
    read_records,
    record_key,
)
from leaderboard.runner import dask_executor, load_object, run_suite
from leaderboard.suites import dev_entropy, list_suites, load_suite

TOY_SUITE = """
name = "toy-v1"
version = 1
description = "toy grid for the runner tests"
time_budget_s = {budget}
metrics = ["dry_ratio", "kh_ratio", "dry", "kh", "collisions", "success"]

[task]
n_parts = 3

[grid]
difficulty = ["easy", "hard"]
noise = ["low", "high"]

[episodes]
arrangements = {arrangements}
seed_axes = ["difficulty"]

[estimator_defaults]
n_particles = 100

[reference]
noise = "none"

[quick]
[quick.episodes]
arrangements = 1
"""

NOISE = {"none": 0.0, "low": 0.2, "medium": 1.0, "high": 5.0}


def toy_episode(method: MethodSpec, episode: Any) -> dict[str, Any]:
    """A stand-in for the real episode: metrics from the episode's own streams."""
    kw = episode.estimator_kwargs(method)
    if episode.index in kw.get("fail_on", ()):
        raise RuntimeError(f"boom at episode {episode.index}")
    flag = kw.get("fail_if_exists")
    if flag and os.path.exists(flag):
        raise RuntimeError("transient failure")
    if kw.get("sleep"):
        time.sleep(float(kw["sleep"]))
    env = np.random.default_rng(episode.arrangement_seed)  # the arrangement
    noise = np.random.default_rng(episode.env_seed)  # the sensor stream
    est = episode.rng("estimator")
    sigma = np.sqrt(NOISE[episode.cell["noise"]])
    skill = float(kw.get("skill", 1.0))
    base = 1.0 + env.random()
    out = {
        "dry": base + sigma * skill * abs(noise.normal()) + 0.01 * est.random(),
        "kh": 0.1 + sigma * skill * abs(noise.normal()),
        "collisions": int(noise.poisson(sigma * skill)),
        "success": bool(noise.random() > 0.2 * sigma * skill),
        "n_particles": kw.get("n_particles"),
    }
    if method.policy.endswith(":Scaler"):
        out["dry"] *= load_object(method.policy)().factor
    return out


def _toy_suite(tmp_path: Path, budget: float = 10.0, arrangements: int = 3) -> Path:
    p = tmp_path / "toy-v1.toml"
    p.write_text(TOY_SUITE.format(budget=budget, arrangements=arrangements))
    return p


def _canon(path: Path) -> list[str]:
    out = []
    for rec in read_records(path).records:
        rec = dict(rec)
        rec.pop("wall_time")
        out.append(json.dumps(rec, sort_keys=True))
    return sorted(out)


METHODS = [
    MethodSpec("nav", "raw"),
    MethodSpec("nav", "opt-pf", {"motion": "closed-loop", "skill": 0.5}),
]


# ----------------------------------------------------------------------------- records
def test_method_labels() -> None:
    assert method_label("nav", "raw") == "nav(raw)"
    assert METHODS[1].label == "nav(opt-pf, closed-loop, skill=0.5)"
    assert MethodSpec("nav", "opt-pf", {"motion": "control-input"}).label == (
        "nav(opt-pf, control-input)"
    )
    assert MethodSpec("models/ppo.zip", "kalman").label == "ppo(kalman)"
    assert MethodSpec("nav", "pkg.mod:UKF", name="my-ukf").label == "my-ukf"
    spec = MethodSpec("nav", "opt-pf", {"motion": "closed-loop"}, name="seed")
    assert MethodSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="JSON"):
        MethodSpec("nav", "raw", {"x": object()})


def _rec(label_est: str, index: int, status: str = "ok", **metrics: Any) -> dict[str, Any]:
    return make_record(
        suite="s",
        suite_version=1,
        split="dev",
        method=MethodSpec("nav", label_est),
        episode={"index": index, "cell": {}, "seed_key": [0, index, 0], "reference": False},
        seeds={},
        metrics=metrics,
        status=status,
        message=None if status == "ok" else "failed",
        versions_={"package": "x"},
    )


def test_writer_is_atomic_and_repairs_a_truncated_tail(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    with RecordWriter(path, fsync=False) as w:
        w.append(_rec("raw", 0, dry=1.0))
        w.append(_rec("raw", 1, dry=np.float64(np.nan)))
    with open(path, "ab") as fh:  # a killed writer's partial line
        fh.write(b'{"schema": 1, "suite": "s", "met')
    res = read_records(path)
    assert len(res) == 2 and res.truncated == [f"{path}:3"]
    assert res.records[1]["metrics"]["dry"] is None  # NaN -> null
    with pytest.warns(RuntimeWarning, match="incomplete last line"):
        w2 = RecordWriter(path, fsync=False)
    w2.append(_rec("raw", 2, dry=3.0))
    w2.close()
    res = read_records(path)
    assert [r["episode"]["index"] for r in res] == [0, 1, 2] and not res.truncated
    assert all(line.startswith("{") for line in path.read_text().splitlines())
    path.write_text(path.read_text() + "garbage\n" + path.read_text())
    with pytest.raises(ValueError, match=r"r.jsonl:4"):
        read_records(path)
    newer = tmp_path / "n.jsonl"
    newer.write_text(json.dumps({**_rec("raw", 0), "schema": SCHEMA_VERSION + 1}) + "\n")
    with pytest.raises(ValueError, match="newer"):
        read_records(newer)


@pytest.mark.parametrize(
    "line,match",
    [
        ({"schema": 1}, r"x.jsonl:1: record of schema 1 lacks the key\(s\) \['suite'"),
        ({"schema": "1"}, r"'schema' must be an int >= 1, got '1'"),
        ({"schema": 1, "suite": 3}, r"lacks the key"),
        ("FULL:suite=3", r"'suite' must be str, got int 3"),
        ("FULL:status=fine", r"'status' must be one of \('ok', 'error', 'timeout'\), got 'fine'"),
        ("FULL:episode={}", r"'episode' needs an int 'index', got None"),
        ("FULL:method={}", r"'method' has no string 'label'"),
        ([1, 2], r"not a result record"),
    ],
)
def test_malformed_records_are_refused_with_file_line_and_problem(
    tmp_path: Path, line: object, match: str
) -> None:
    """A hand-made or damaged line is an error naming file, line and problem (the board
    used to print a KeyError traceback for ``{"schema": 1}``)."""
    if isinstance(line, str):
        key, value = line[len("FULL:") :].split("=")
        line = {**_rec("raw", 0), key: json.loads(value) if value[0] in "{[" else value}
        if key == "suite":
            line[key] = 3
    path = tmp_path / "x.jsonl"
    path.write_text(json.dumps(line) + "\n")
    with pytest.raises(ValueError, match=match):
        read_records(path)


def test_done_keys_and_retry_semantics() -> None:
    recs = [_rec("raw", 0), _rec("raw", 1, "error"), _rec("raw", 2, "timeout")]
    assert done_keys(recs) == {("nav(raw)", "dev", i) for i in range(3)}
    assert done_keys(recs, retry_errors=True) == {("nav(raw)", "dev", 0)}
    retried = [*recs, _rec("raw", 1, dry=2.0)]
    assert done_keys(retried, retry_errors=True) == {("nav(raw)", "dev", 0), ("nav(raw)", "dev", 1)}
    latest = {record_key(r): r["status"] for r in latest_records(retried)}
    assert latest[("s", "nav(raw)", "dev", 1)] == "ok"
    other_suite = [{**r, "suite": "t"} for r in recs]
    assert len(latest_records([*recs, *other_suite])) == 6
    with pytest.raises(ValueError, match="status"):
        _rec("raw", 0, "crashed")


# ----------------------------------------------------------------------------- suites
def test_shipped_suites() -> None:
    assert {"paper-v3", "crlb-v3", "robust-v3"} <= set(list_suites())
    paper = load_suite("paper-v3")
    eps = paper.episodes()
    assert paper.n_episodes() == len(eps) == 9 * 10 + 3 * 10
    assert {e.cell["n_parts"] for e in eps} == {6}
    assert paper.estimator_defaults == {"n_particles": 100}
    refs = [e for e in eps if e.reference]
    assert len(refs) == 30 and {e.cell["noise"] for e in refs} == {"none"}
    # the noise levels of a difficulty and its reference share the arrangement and seeds
    by_key: dict[tuple[int, ...], set[int]] = {}
    for e in eps:
        by_key.setdefault(e.seed_key, set()).add(e.env_seed)
        assert e.arrangement_seed == e.env_seed
    assert len(by_key) == 30 and all(len(v) == 1 for v in by_key.values())
    assert len({e.env_seed for e in eps}) == 30
    crlb = load_suite("crlb-v3")
    ceps = crlb.episodes()
    assert crlb.replicates >= 100 and crlb.task["n_parts"] == 3 and crlb.truth == "eq9"
    assert crlb.command == "withheld" and crlb.per_step  # Figs 4-6 need the per-step series
    assert load_suite("withheld-v2").per_step is False
    assert len({e.arrangement_seed for e in ceps}) == 1  # one arrangement
    assert len({e.env_seed for e in ceps}) == 100  # M noise replicates
    robust = load_suite("robust-v3")
    assert robust.bound == "none" and "crlb_gap" not in robust.metrics
    assert set(robust.grid["noise_model"]) == {"student_t", "outliers"}
    for name in list_suites():
        q, full = load_suite(name, quick=True), load_suite(name)
        assert q.run_name == name and q.n_episodes() < full.n_episodes()
        # the quick run is a subset of the full run: the same episodes, seeds and indices
        by_index = {e.index: e for e in full.episodes()}
        for e in q.episodes():
            assert by_index[e.index] == e


def test_quick_table_must_describe_a_subset(tmp_path: Path) -> None:
    lines = ['name = "s"', "version = 1", "[grid]", 'noise = ["low", "high"]', "[episodes]"]
    base = "\n".join([*lines, "arrangements = 3", ""])
    for bad, match in (
        ("[quick.episodes]\narrangements = 4\n", "arrangements must be an int in"),
        ('[quick.grid]\nnoise = ["medium"]\n', "not in grid.noise"),
        ('[quick.grid]\ndifficulty = ["hard"]\n', "grid axes"),
        ('[quick]\ntruth = "eq9"\n', "quick"),
    ):
        f = tmp_path / "s.toml"
        f.write_text(base + bad)
        with pytest.raises(ValueError, match=match):
            load_suite(f)
    f.write_text(base + '[quick.episodes]\narrangements = 1\n[quick.grid]\nnoise = ["high"]\n')
    q = load_suite(f, quick=True)
    assert [(e.index, e.cell["noise"], e.arrangement) for e in q.episodes()] == [(3, "high", 0)]


def test_seeds_are_deterministic_and_the_test_split_hides_its_entropy() -> None:
    paper = load_suite("paper-v3")
    a, b = paper.episodes()[5], load_suite("paper-v3").episodes()[5]
    assert a == b
    assert a.entropy == dev_entropy("paper-v3", 3)
    seeds = a.record_seeds()
    assert seeds["entropy"] == str(a.entropy) and seeds["spawn_key"] == list(a.seed_key)
    assert seeds["env_streams"] == {"layout": [0], "sensor": [1], "actuation": [2]}
    assert a.rng("estimator").random() == b.rng("estimator").random()
    assert a.rng("estimator").random() != a.rng("policy").random()
    with pytest.raises(ValueError, match="entropy"):
        paper.episodes("test")
    with pytest.raises(ValueError, match=r"dev split's entropy is fixed.*got entropy 424242"):
        paper.episodes("dev", entropy=424242)
    assert paper.episodes("dev", entropy=dev_entropy(paper.name, paper.version)) == (
        paper.episodes("dev")
    )
    t = paper.episodes("test", entropy="0x1234")[5]
    assert t.record_seeds()["entropy"] is None and t.record_seeds()["entropy_sha256"]
    assert t.env_seed != a.env_seed
    with pytest.raises(ValueError, match="split"):
        paper.episodes("train")


def test_test_entropy_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    paper = load_suite("paper-v3", quick=True)
    monkeypatch.setenv("PARTS_BENCH_TEST_ENTROPY", "12345")
    assert paper.episodes("test")[0].env_seed == paper.episodes("test", 12345)[0].env_seed
    assert len({MethodSpec("nav", "raw"), MethodSpec("nav", "raw")}) == 1  # hashable
    assert len(set(paper.episodes())) == paper.n_episodes()


def test_suite_validation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nversion = 1\narangements = 3\n')
    with pytest.raises(ValueError, match="unknown key"):
        load_suite(bad)
    bad.write_text('name = "x"\nversion = 1\nmetrics = ["dyr"]\n')
    with pytest.raises(ValueError, match="did you mean"):
        load_suite(bad)
    with pytest.raises(ValueError, match="did you mean 'paper-v3'"):
        load_suite("paper-v4")


# ----------------------------------------------------------------------------- runner
def test_same_records_with_one_and_two_workers(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path)
    s1 = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "w1", progress=False)
    assert (s1.total, s1.ok, s1.skipped) == (2 * 12 + 6, 30, 0)
    s2 = run_suite(
        str(suite), METHODS, toy_episode, out_dir=tmp_path / "w2", workers=2, progress=False
    )
    assert s2.ok == 30
    assert _canon(s1.path) == _canon(s2.path)
    rec = read_records(s1.path).records[0]
    assert rec["schema"] == SCHEMA_VERSION and rec["suite"] == "toy-v1"
    assert set(rec["versions"]) == {"package", "numpy", "gymnasium", "pymunk", "python", "env"}
    assert rec["versions"]["env"] == "PartsRearrange-v2"
    assert rec["metrics"]["n_particles"] == 100  # the suite's estimator default
    by_label = {r["method"]["label"]: r for r in read_records(s1.path).records}
    pf = by_label["nav(opt-pf, closed-loop, skill=0.5)"]["kwargs"]
    # the record says what the estimator was built with: its own kwargs and the suite's
    # n_particles (which the particle filter takes); raw takes none of the defaults
    assert pf["estimator"] == {"n_particles": 100, "motion": "closed-loop", "skill": 0.5}
    assert by_label["nav(raw)"]["kwargs"]["estimator"] == {}
    assert "placement" not in pf["policy"]  # the toy suite sets no policy defaults
    refs = [r for r in read_records(s1.path) if r["episode"]["reference"]]
    assert len(refs) == 6 and {r["method"]["label"] for r in refs} == {"nav(raw)"}
    # resume: nothing left to do
    again = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "w1", progress=False)
    assert (again.skipped, again.ok) == (30, 0)


def test_same_records_on_a_local_dask_cluster(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    suite = _toy_suite(tmp_path)
    ref = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "w1", progress=False)
    with distributed.Client(
        processes=False, n_workers=2, threads_per_worker=1, dashboard_address=None
    ) as client:
        out = run_suite(
            str(suite),
            METHODS,
            toy_episode,
            out_dir=tmp_path / "dask",
            executor=client.get_executor(pure=False),
            progress=False,
        )
    assert out.ok == 30
    assert _canon(ref.path) == _canon(out.path)


def test_dask_executor_from_an_address(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with pytest.raises(ValueError, match="dask://HOST:PORT"):
        with dask_executor("http://localhost:1"):
            pass
    suite = _toy_suite(tmp_path, arrangements=1)
    with distributed.LocalCluster(
        processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address
        if address.startswith("tcp://"):
            address = "dask://" + address.removeprefix("tcp://")
        with dask_executor(address) as ex:
            out = run_suite(
                str(suite), METHODS, toy_episode, out_dir=tmp_path, executor=ex, progress=False
            )
    assert out.ok == 2 * 4 + 2


def test_changing_one_method_changes_no_other_records(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path)
    a = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "a", progress=False)
    changed = [
        METHODS[0],
        MethodSpec("nav", "opt-pf", {**METHODS[1].estimator_kwargs, "n_particles": 1000}),
    ]
    b = run_suite(str(suite), changed, toy_episode, out_dir=tmp_path / "b", progress=False)

    def by_label(path: Path, label: str) -> list[str]:
        return [line for line in _canon(path) if json.loads(line)["method"]["label"] == label]

    assert by_label(a.path, "nav(raw)") == by_label(b.path, "nav(raw)")
    assert len(by_label(a.path, "nav(raw)")) == 18
    new = [json.loads(x) for x in by_label(b.path, changed[1].label)]
    assert {r["metrics"]["n_particles"] for r in new} == {1000}


def test_errors_and_timeouts_do_not_stop_the_run(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path, budget=0.3, arrangements=1)
    methods = [
        MethodSpec("nav", "raw"),
        MethodSpec("nav", "kalman", {"fail_on": [0, 2]}),
        MethodSpec("nav", "sir-pf", {"sleep": 5.0}),
    ]
    t0 = time.perf_counter()
    out = run_suite(str(suite), methods, toy_episode, out_dir=tmp_path, progress=False)
    assert time.perf_counter() - t0 < 5.0  # the sleeps were interrupted
    recs = read_records(out.path).records
    status = {(r["method"]["estimator"], r["episode"]["index"]): r for r in recs}
    assert status[("kalman", 0)]["status"] == "error"
    assert "boom at episode 0" in status[("kalman", 0)]["message"]
    assert status[("kalman", 0)]["metrics"] == {}
    assert status[("kalman", 1)]["status"] == "ok"
    assert {status[("sir-pf", i)]["status"] for i in range(4)} == {"timeout"}
    assert "time budget" in status[("sir-pf", 0)]["message"]
    assert (out.ok, out.error, out.timeout) == (4 + 2 + 2, 2, 4)


def test_resume_with_and_without_retry_errors(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path, arrangements=1)
    flag = tmp_path / "flag"
    flag.write_text("x")
    methods = [MethodSpec("nav", "kalman", {"fail_if_exists": str(flag)})]
    first = run_suite(str(suite), methods, toy_episode, out_dir=tmp_path / "o", progress=False)
    assert first.error == 4
    flag.unlink()
    plain = run_suite(str(suite), methods, toy_episode, out_dir=tmp_path / "o", progress=False)
    assert (plain.skipped, plain.ok, plain.error) == (6, 0, 0)
    retry = run_suite(
        str(suite), methods, toy_episode, out_dir=tmp_path / "o", retry_errors=True, progress=False
    )
    assert (retry.skipped, retry.ok) == (2, 4)
    latest = latest_records(read_records(retry.path).records)
    assert len(latest) == 6 and {r["status"] for r in latest} == {"ok"}
    with pytest.raises(ValueError, match="different method"):
        run_suite(
            str(suite),
            [MethodSpec("nav", "kalman", {"fail_if_exists": "other"}, name=methods[0].label)],
            toy_episode,
            out_dir=tmp_path / "o",
            progress=False,
        )


def test_third_party_method_from_a_file_runs_in_two_workers(tmp_path: Path) -> None:
    plugin = tmp_path / "elsewhere" / "my_policy.py"
    plugin.parent.mkdir()
    plugin.write_text("class Scaler:\n    factor = 10.0\n")
    suite = _toy_suite(tmp_path, arrangements=1)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        method = MethodSpec("elsewhere/my_policy.py:Scaler", "raw")
        out = run_suite(
            str(suite), [method], toy_episode, out_dir=tmp_path / "o", workers=2, progress=False
        )
    finally:
        os.chdir(cwd)
    recs = [r for r in read_records(out.path) if not r["episode"]["reference"]]
    assert out.error == 0 and len(recs) == 4
    assert all(r["metrics"]["dry"] > 10 for r in recs)
    assert recs[0]["method"]["label"] == "Scaler(raw)"
    assert recs[0]["method"]["policy"] == "elsewhere/my_policy.py:Scaler"  # as given
    with pytest.raises(ValueError, match="does not exist"):
        run_suite(
            str(suite),
            [MethodSpec("nowhere.py:X", "raw")],
            toy_episode,
            out_dir=tmp_path / "o2",
            progress=False,
        )


def test_a_run_killed_mid_suite_resumes_to_exactly_one_record_each(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path, arrangements=3)
    out = tmp_path / "killed"
    script = tmp_path / "run_toy.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys
            sys.path.insert(0, {str(Path(__file__).parent)!r})
            from test_runner import METHODS, toy_episode
            from leaderboard.records import MethodSpec
            from leaderboard.runner import run_suite

            if __name__ == "__main__":
                slow = [MethodSpec(m.policy, m.estimator, {{**m.estimator_kwargs, "sleep": 0.05}})
                        for m in METHODS]
                run_suite({str(suite)!r}, slow, toy_episode, out_dir={str(out)!r}, workers=2,
                          progress=False)
            """
        )
    )
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    path = out / "toy-v1-dev.jsonl"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if path.exists() and path.read_bytes().count(b"\n") >= 6:
                break
            if proc.poll() is not None:
                pytest.fail(f"the run ended early with code {proc.returncode}")
            time.sleep(0.02)
        else:
            pytest.fail("no records within 60 s")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the run and its pool workers
        proc.wait()
    n_before = len(read_records(path).records)
    assert 6 <= n_before < 30
    slow = [
        MethodSpec(m.policy, m.estimator, {**m.estimator_kwargs, "sleep": 0.05}) for m in METHODS
    ]
    resumed = run_suite(str(suite), slow, toy_episode, out_dir=out, progress=False)
    assert resumed.skipped == n_before and resumed.ok == 30 - n_before
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b""
    recs = [json.loads(line) for line in lines[:-1]]  # every line parses
    keys = [record_key(r) for r in recs]
    assert len(keys) == len(set(keys)) == 30


# ----------------------------------------------------------------------------- board
def test_board_from_records(tmp_path: Path) -> None:
    suite = _toy_suite(tmp_path, arrangements=6)
    methods = [
        MethodSpec("nav", "raw"),
        MethodSpec("nav", "opt-pf", {"motion": "closed-loop", "skill": 0.3}),
        MethodSpec("nav", "kalman", {"skill": 0.3, "fail_on": [3]}),
        MethodSpec("nav", "oracle", {"skill": 0.0}),
    ]
    out = run_suite(str(suite), methods, toy_episode, out_dir=tmp_path / "o", progress=False)
    fig = tmp_path / "fig1.png"
    fig.write_bytes(b"\x89PNG\r\n\x1a\nnot-really-a-png")
    board = write_board(
        tmp_path / "o",
        out_md=tmp_path / "LEADERBOARD.md",
        out_html=tmp_path / "site" / "index.html",
        figures=[fig],
        n_boot=500,
    )
    assert board.baselines["toy-v1"] == {
        "raw": "nav(raw)",
        "opt-pf": "nav(opt-pf, closed-loop, skill=0.3)",
    }
    assert board.metrics["toy-v1"][:2] == ["dry_ratio", "kh_ratio"]
    rows = [r for r in board.rows if r.metric == "dry" and r.cell == "difficulty=hard, noise=high"]
    by = {r.label: r for r in rows}
    assert by["nav(raw)"].n == 6 and by["nav(oracle, skill=0.0)"].oracle
    assert by["nav(oracle, skill=0.0)"].rank is None
    assert by["nav(opt-pf, closed-loop, skill=0.3)"].rank == 1
    assert by["nav(raw)"].rank == 3
    diff, pi = by["nav(opt-pf, closed-loop, skill=0.3)"].vs["raw"]  # type: ignore[misc]
    assert diff.high < 0 and pi.estimate == 1.0
    assert by["nav(raw)"].vs["raw"] is None
    # the failed episode (index 3: easy, low) is counted and left out
    kal = "nav(kalman, fail_on=[3], skill=0.3)"
    easy = {
        r.label: r
        for r in board.rows
        if r.metric == "dry" and r.cell == "difficulty=easy, noise=low"
    }
    assert easy[kal].failures == 1 and easy[kal].n == 5
    fails = {f["label"]: f for f in board.failures if not f["reference"]}
    assert fails[kal]["error"] == 1 and fails[kal]["ok"] == 23
    assert "boom at episode 3" in fails[kal]["example"]
    # ratios against the noise-free reference of the same arrangement
    recs = {
        r["episode"]["index"]: r
        for r in read_records(out.path)
        if r["method"]["estimator"] == "raw"
    }
    ratio = [r for r in board.rows if r.metric == "dry_ratio" and r.label == "nav(raw)"]
    assert ratio and all(r.mean.estimate >= 1.0 for r in ratio)
    assert recs  # raw ran everywhere
    md = (tmp_path / "LEADERBOARD.md").read_text()
    assert "(reference: true state)" in md and "| dev |" in md
    assert (
        "Noise-free reference runs" in md
        and "nav(raw) (noise-free reference) | dev | 12 | 12" in md
    )
    page = (tmp_path / "site" / "index.html").read_text()
    assert page.count('<table class="sortable">') >= 6 and "<script>" in page
    assert "data:image/png;base64," in page and "fig1.png" in page
    assert "http" not in page.replace("http-equiv", "")  # self-contained
    # reproducible: same records, same board
    again = build_board(read_records(out.path).records, n_boot=500)

    def body(text: str) -> list[str]:
        return [line for line in text.splitlines() if not line.startswith("Generated")]

    assert body(render_markdown(again)) == body(md)
    assert [r.mean for r in again.rows] == [r.mean for r in board.rows]


def test_command_key_is_validated(tmp_path) -> None:
    """eq. 9 suites withhold the command (the default; 'given' is refused: it is computed
    from the truth); env suites hand it over; ``per_step`` is a bool, false for eq9 only."""
    from leaderboard.suites import load_suite

    head = 'name = "x-v1"\nversion = 1\ntruth = "{truth}"\n'
    tail = '[task]\nn_parts = 2\n[grid]\nnoise = ["low"]\n[episodes]\narrangements = 1\n'
    for truth, extra, msg in (("eq9", 'command = "hidden"', "command must be one of"),
                              ("env", 'command = "withheld"', "needs truth = 'eq9'"),
                              ("eq9", 'command = "given"', "needs command = 'withheld'"),
                              ("eq9", "per_step = 0", "per_step must be true or false"),
                              ("env", "per_step = false", "per_step = false needs")):  # fmt: skip
        path = tmp_path / "bad.toml"
        path.write_text(head.format(truth=truth) + extra + "\n" + tail)
        with pytest.raises(ValueError, match=msg):
            load_suite(path)
    ok = tmp_path / "ok.toml"
    ok.write_text(head.format(truth="eq9") + tail)
    assert load_suite(ok).command == "withheld" and load_suite(ok).per_step
    ok.write_text(head.format(truth="eq9") + "per_step = false\n" + tail)
    assert load_suite(ok).episodes()[0].per_step is False
    ok.write_text(head.format(truth="env") + tail)
    assert load_suite(ok).command == "given"


# ----------------------------------------------------------------------------- hard limits
ROGUE = '''
import signal
import time


class Disarms:
    """Turns the harness's alarm off, then never returns."""

    def run(self):
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        while True:
            time.sleep(0.01)


class Swallows:
    """Catches the harness's timeout exception and carries on for ever."""

    def run(self):
        while True:
            try:
                time.sleep(0.05)
            except BaseException:
                pass
'''


def rogue_episode(method: MethodSpec, episode: Any) -> dict[str, Any]:
    """Runs the method's policy plug-in (``run()``) inside the episode, as a plug-in's code
    runs inside a real episode; a policy ``none`` finishes at once."""
    if method.policy != "nav":
        load_object(method.policy)().run()
    return {"dry": 1.0}


def test_a_plugin_that_disarms_or_swallows_the_timeout_is_killed(tmp_path: Path) -> None:
    """The alarm in the worker is advisory; the pool kills the worker past budget + grace,
    writes a timeout record and the run finishes (one worker: a plug-in still runs in the
    pool, not in the runner's process)."""
    (tmp_path / "rogue.py").write_text(ROGUE)
    suite = _toy_suite(tmp_path, budget=0.5, arrangements=1)
    methods = [
        MethodSpec(f"{tmp_path / 'rogue.py'}:Disarms", "raw"),
        MethodSpec(f"{tmp_path / 'rogue.py'}:Swallows", "raw"),
    ]
    t0 = time.monotonic()
    out = run_suite(
        str(suite), methods, rogue_episode, out_dir=tmp_path / "o", workers=1,
        progress=False, kill_grace_s=0.3,
    )  # fmt: skip
    assert time.monotonic() - t0 < 60
    recs = [r for r in read_records(out.path).records if not r["episode"]["reference"]]
    assert len(recs) == 8 and {r["status"] for r in recs} == {"timeout"}
    assert all("its worker was killed" in r["message"] for r in recs)
    assert all(r["wall_time"] >= 0.5 for r in recs)
    assert (out.timeout, out.ok) == (8, 2)  # the reference runs (built-in nav) finish


def _children(pid: int) -> list[int]:
    """Live (non-zombie) processes whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry))
    return out


def _cmd(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    """SIGKILL of a run with two workers busy in plug-in code leaves no worker alive 5 s
    later (they used to live on, 180 MB each, for over 50 s)."""
    (tmp_path / "rogue.py").write_text(ROGUE)
    suite = _toy_suite(tmp_path, budget=600.0, arrangements=1)
    script = tmp_path / "run_rogue.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys
            sys.path.insert(0, {str(Path(__file__).parent)!r})
            from test_runner import rogue_episode
            from leaderboard.records import MethodSpec
            from leaderboard.runner import run_suite

            if __name__ == "__main__":
                m = [MethodSpec({str(tmp_path / "rogue.py") + ":Swallows"!r}, "raw")]
                run_suite({str(suite)!r}, m, rogue_episode, out_dir={str(tmp_path / "o")!r},
                          workers=2, progress=False)
            """
        )
    )
    proc = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.2)
            workers = [c for c in _children(proc.pid) if b"resource_tracker" not in _cmd(c)]
        assert len(workers) == 2, "the two workers did not start"
        time.sleep(1.0)  # they are inside the plug-in now
        workers = _children(proc.pid)  # the workers and multiprocessing's resource tracker
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)


def test_a_run_restricted_to_cells_writes_the_full_runs_records_there(tmp_path: Path) -> None:
    """``cells`` (``parts-bench run --cell KEY=VALUE``) runs only those cells' episodes, and
    its records are the full run's records of them (a later full run adds the rest)."""
    suite = _toy_suite(tmp_path)
    full = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "full", progress=False)
    part = run_suite(
        str(suite), METHODS, toy_episode, out_dir=tmp_path / "part", progress=False,
        cells={"difficulty": "hard", "noise": "high"},
    )  # fmt: skip
    assert (part.total, part.ok) == (2 * 3, 6)  # one cell, no reference (its noise is none)
    recs = read_records(part.path).records
    assert {(r["episode"]["cell"]["difficulty"], r["episode"]["cell"]["noise"]) for r in recs} == {
        ("hard", "high")
    }
    mine = set(_canon(part.path))
    assert mine < set(_canon(full.path))
    # the reference episodes of a difficulty (noise "none") are a cell of their own
    ref = run_suite(
        str(suite), METHODS, toy_episode, out_dir=tmp_path / "ref", progress=False,
        cells={"noise": "none"},
    )  # fmt: skip
    assert ref.ok == 6 and all(r["episode"]["reference"] for r in read_records(ref.path))
    rest = run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "part", progress=False)
    assert (rest.skipped, rest.ok) == (6, 24)
    assert _canon(rest.path) == _canon(full.path)
    with pytest.raises(ValueError, match=r"have no key 'parts'; its keys are \["):
        run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "x", cells={"parts": 2})
    with pytest.raises(ValueError, match=r"no episode of toy-v1 has noise='loud'"):
        run_suite(str(suite), METHODS, toy_episode, out_dir=tmp_path / "x", cells={"noise": "loud"})
    assert run_suite(
        str(suite), METHODS, toy_episode, out_dir=tmp_path / "n", progress=False,
        cells={"n_parts": 3},  # an int matches the cell's value as text
    ).ok == 30  # fmt: skip
    import argparse

    from leaderboard.cli import _cell_value

    assert _cell_value("n_parts=2") == ("n_parts", "2")
    with pytest.raises(argparse.ArgumentTypeError, match=r"expected KEY=VALUE .* got 'n_parts'"):
        _cell_value("n_parts")
