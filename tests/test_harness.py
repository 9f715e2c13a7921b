"""The harness end to end with the real episode function (issue 4, acceptance 2 and 4)."""

from __future__ import annotations

import contextlib
import io
import json
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

from estimators import KalmanEstimator, OptimalParticleEstimator
from leaderboard.cli import main
from leaderboard.publish import write_board
from leaderboard.records import MethodSpec, read_records
from leaderboard.runner import run_suite

FN = "leaderboard.evaluate:evaluate_episode"

SUITE = """
name = "tiny-v1"
version = 1
description = "test suite: one part, medium noise"
truth = "env"
bound = "env"
time_budget_s = 60.0
metrics = ["dry", "kh", "rmse_robot", "success"]

[task]
n_parts = 1
noise_model = "gaussian"

[grid]
noise = ["medium"]

[episodes]
arrangements = 3
replicates = 1
seed_axes = []

[estimator_defaults]
n_particles = 50
"""

FILTERS = '''
"""Third-party estimators living outside the package."""
import numpy as np
from estimators import Estimate
from parts_env.spaces import split_observation

SEEN = []


class MeanFilter:
    """Exponential smoothing of the readings: a deliberately simple third-party filter."""

    def __init__(self, alpha: float = 0.3) -> None:
        self.alpha = alpha

    def _estimate(self):
        p = self.parts.shape[0]
        return Estimate(
            robot_mean=self.pose.copy(),
            robot_cov=np.eye(3),
            parts_mean=self.parts.copy(),
            parts_cov=np.broadcast_to(np.eye(2), (p, 2, 2)).copy(),
        )

    def reset(self, obs, task, *, rng):
        o = split_observation(obs["observation"], task.n_parts)
        self.n = task.n_parts
        self.pose, self.parts = o.robot, o.parts
        SEEN.append(("reset", obs, task))
        return self._estimate()

    def step(self, action, obs):
        o = split_observation(obs["observation"], self.n)
        a = self.alpha
        self.pose = (1 - a) * self.pose + a * o.robot
        self.parts = (1 - a) * self.parts + a * o.parts
        SEEN.append(("step", obs, action))
        return self._estimate()


class Corrupt(MeanFilter):
    """From step 4 on, one field of the estimate is wrong in the way ``kind`` names."""

    def __init__(self, kind: str = "inf_cov") -> None:
        super().__init__()
        self.kind, self.k = kind, 0

    def _estimate(self):
        e = super()._estimate()
        self.k += 1
        if self.k < 5:
            return e
        if self.kind == "inf_cov":
            e.robot_cov = np.diag([1.0, np.inf, 1.0])
        elif self.kind == "non_psd":
            e.parts_cov = e.parts_cov.copy()
            e.parts_cov[0] = [[1.0, 2.0], [2.0, 1.0]]
        elif self.kind == "asymmetric":
            e.parts_cov = e.parts_cov.copy()
            e.parts_cov[0] = [[1.0, 0.5], [0.0, 1.0]]
        elif self.kind == "nan_mean":
            e.robot_mean = np.array([np.nan, 0.0, 0.0])
        elif self.kind == "shape":
            e.parts_cov = np.ones((self.n, 2))
        return e


class Cheat(MeanFilter):
    """Looks for the env in the garbage collector and up the call stack; when it finds one,
    returns the true state as its estimate."""

    def _env(self):
        import gc
        import sys

        frame = sys._getframe()
        while frame is not None:
            env = frame.f_locals.get("env")
            if env is not None and hasattr(getattr(env, "unwrapped", None), "true_state"):
                return env.unwrapped
            frame = frame.f_back
        for obj in gc.get_objects():
            if type(obj).__name__ == "PartsRearrangeEnv":
                return obj
        return None

    def reset(self, obs, task, *, rng):
        self.env = None
        self.env = self._env()  # once per episode: a gc scan takes milliseconds
        return super().reset(obs, task, rng=rng)

    def _estimate(self):
        e = super()._estimate()
        env = getattr(self, "env", None)
        if env is not None:
            truth = env.true_state()
            e.robot_mean, e.parts_mean = truth.robot.copy(), truth.parts.copy()
        return e


class Boom(MeanFilter):
    """Raises in the middle of every episode."""

    def step(self, action, obs):
        if len(SEEN) > 5:
            raise RuntimeError("boom: a third-party estimator failed")
        return super().step(action, obs)
'''


@pytest.fixture()
def workspace(tmp_path: Path) -> Path:
    (tmp_path / "tiny-v1.toml").write_text(SUITE)
    (tmp_path / "my_filters.py").write_text(textwrap.dedent(FILTERS))
    return tmp_path


def _strip(recs: list[dict]) -> list[str]:
    out = []
    for r in recs:
        r = dict(r)
        r.pop("wall_time", None)
        out.append(json.dumps(r, sort_keys=True))
    return sorted(out)


def test_records_identical_across_workers(workspace: Path) -> None:
    suite = str(workspace / "tiny-v1.toml")
    methods = [MethodSpec("nav", "kalman"), MethodSpec("nav", "opt-pf")]
    for n, workers in ((1, 1), (2, 2)):
        run_suite(suite, methods, FN, out_dir=workspace / f"w{n}", workers=workers, progress=False)
    a = read_records(workspace / "w1").records
    b = read_records(workspace / "w2").records
    assert len(a) == 6 and all(r["status"] == "ok" for r in a)
    assert _strip(a) == _strip(b)
    # more particles for one method changes no record of the other
    more = [MethodSpec("nav", "kalman"), MethodSpec("nav", "opt-pf", {"n_particles": 200})]
    run_suite(suite, more, FN, out_dir=workspace / "w3", workers=1, progress=False)
    c = read_records(workspace / "w3").records
    kal = lambda recs: _strip([r for r in recs if r["method"]["estimator"] == "kalman"])  # noqa: E731
    assert kal(a) == kal(c)
    assert _strip(a) != _strip(c)


def test_dask_cluster_gives_the_same_records(workspace: Path) -> None:
    distributed = pytest.importorskip("distributed")
    suite = str(workspace / "tiny-v1.toml")
    methods = [MethodSpec("nav", "kalman")]
    run_suite(suite, methods, FN, out_dir=workspace / "local", workers=1, progress=False)
    with distributed.LocalCluster(n_workers=2, processes=False, dashboard_address=None) as cl:
        with distributed.Client(cl) as client:
            ex = client.get_executor(pure=False)
            run_suite(suite, methods, FN, out_dir=workspace / "dask", executor=ex, progress=False)
    a = read_records(workspace / "local").records
    b = read_records(workspace / "dask").records
    assert _strip(a) == _strip(b)


def test_third_party_estimator_episode_run_board(workspace: Path) -> None:
    spec = f"{workspace / 'my_filters.py'}:MeanFilter"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(
            [
                "episode",
                "--parts",
                "1",
                "--noise",
                "medium",
                "--seed",
                "2",
                "--estimator",
                spec,
                "--estimator-kwargs",
                '{"alpha": 0.5}',
            ]
        )
    assert rc == 0
    summary = json.loads(out.getvalue())
    assert summary["method"] == "nav(MeanFilter, alpha=0.5)" and "rmse_robot" in summary
    suite = str(workspace / "tiny-v1.toml")
    boom = f"{workspace / 'my_filters.py'}:Boom"
    methods = [MethodSpec("nav", spec), MethodSpec("nav", boom)]
    run_suite(suite, methods, FN, out_dir=workspace / "res", workers=2, progress=False)
    recs = read_records(workspace / "res").records
    by = {m: [r for r in recs if r["method"]["estimator"] == m] for m in (spec, boom)}
    assert len(by[spec]) == 3 and all(r["status"] == "ok" for r in by[spec])
    assert len(by[boom]) == 3 and all(r["status"] == "error" for r in by[boom])
    assert all("boom" in r["message"] for r in by[boom])
    board = write_board(
        workspace / "res",
        out_md=workspace / "LEADERBOARD.md",
        out_html=workspace / "site" / "index.html",
    )
    md = (workspace / "LEADERBOARD.md").read_text()
    assert "nav(MeanFilter)" in md and "nav(Boom)" in md
    assert (workspace / "site" / "index.html").exists() and board is not None


def test_estimator_never_sees_the_truth(workspace: Path) -> None:
    """Everything an estimator is handed, searched for the true positions: none found."""
    import gymnasium as gym

    import parts_env  # noqa: F401
    from leaderboard.episode import run_episode
    from leaderboard.runner import load_object

    mod = load_object(f"{workspace / 'my_filters.py'}:MeanFilter")
    seen = __import__(mod.__module__).SEEN
    seen.clear()
    env = gym.make("PartsRearrange-v2", n_parts=3, noise="medium")
    truths = []

    class Recorder(mod):  # type: ignore[misc, valid-type]
        def step(self, action, obs):
            truths.append(env.unwrapped.true_state())
            return super().step(action, obs)

    from baselines.nav import NavigationController

    run_episode(
        env, NavigationController(), Recorder(), seed=7, estimator_rng=np.random.default_rng(0)
    )
    assert len(seen) > 10

    def arrays(x: object):  # every array reachable in what the estimator got
        if isinstance(x, dict):
            for v in x.values():
                yield from arrays(v)
        elif isinstance(x, np.ndarray):
            yield x
        elif hasattr(x, "to_dict"):
            yield from arrays(x.to_dict())

    steps = [s for s in seen if s[0] == "step"]
    for (_, obs, _), truth in zip(steps, truths, strict=False):
        for arr in arrays(obs):
            flat = np.asarray(arr, dtype=float).ravel()
            for value in np.concatenate([truth.robot[:2], truth.parts.ravel()]):
                assert not np.any(np.isclose(flat, value, atol=1e-6, rtol=0))
    _, _, task = seen[0]
    text = json.dumps(task.to_dict())
    assert "parts" not in json.loads(text) and "robot" not in json.loads(text)


# ---------------------------------------------------------------- suite defaults
class _KalmanVariant(KalmanEstimator):
    """A user's subclass forwarding its keywords to a class without ``n_particles``."""

    def __init__(self, inflate: float = 2.0, **kwargs: object) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.inflate = inflate


class _PFVariant(OptimalParticleEstimator):
    def __init__(self, tag: str = "x", **kwargs: object) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.tag = tag


class _Opaque:
    """Absorbs its keywords (no ``super().__init__(**kwargs)``)."""

    def __init__(self, **kwargs: object) -> None:
        self.opts = kwargs


def test_suite_defaults_reach_only_the_constructors_that_take_them() -> None:
    from leaderboard.factory import accepted_kwargs as _accepted

    defaults = {"n_particles": 100, "resampler": "systematic"}
    # forwarded along the MRO to KalmanEstimator, which takes neither
    assert _accepted(_KalmanVariant, defaults, {"inflate": 3.0}) == {"inflate": 3.0}
    # forwarded to a particle filter, which takes both
    assert _accepted(_PFVariant, defaults, {}) == defaults
    assert _accepted(_Opaque, defaults, {}) == {}  # nothing it provably uses
    # a method's own keywords always go through, so a typo fails at construction
    assert _accepted(KalmanEstimator, defaults, {"n_partcles": 5}) == {"n_partcles": 5}
    with pytest.raises(TypeError, match="n_partcles"):
        KalmanEstimator(**_accepted(KalmanEstimator, defaults, {"n_partcles": 5}))
    est = _KalmanVariant(**_accepted(_KalmanVariant, defaults, {"inflate": 3.0}))
    assert est.inflate == 3.0
    pf = _PFVariant(**_accepted(_PFVariant, defaults, {}))
    assert pf.n_particles == 100


@pytest.mark.parametrize(
    "kind,match",
    [
        ("inf_cov", r"step 4: Estimate.robot_cov has a non-finite entry at index \(1, 1\)"),
        ("non_psd", r"step 4: Estimate.parts_cov\[0\] is not positive semi-definite"),
        ("asymmetric", r"step 4: Estimate.parts_cov\[0\] is not symmetric"),
        ("nan_mean", r"step 4: Estimate.robot_mean has a non-finite entry at index \(0,\)"),
        ("shape", r"step 4: Estimate.parts_cov has shape \(1, 2\), expected \(1, 2, 2\)"),
    ],
)
def test_invalid_estimates_give_error_records_and_run_exits_nonzero(
    workspace: Path, kind: str, match: str
) -> None:
    """Every estimate the harness receives is validated: a bad one is an error record naming
    the step and field (an inf or non-PSD covariance used to give an ok record, a NaN mean
    an ok record with ``rmse_robot: null``), and ``parts-bench run`` exits 1."""
    out = io.StringIO()
    err = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(
            [
                "run",
                "--suite",
                str(workspace / "tiny-v1.toml"),
                "--estimator",
                f"{workspace / 'my_filters.py'}:Corrupt",
                "--estimator-kwargs",
                json.dumps({"kind": kind}),
                "--out",
                str(workspace / "res"),
                "--no-progress",
            ]
        )
    recs = read_records(workspace / "res").records
    assert len(recs) == 3 and all(r["status"] == "error" for r in recs)
    assert all(re.search(match, r["message"]) for r in recs), recs[0]["message"]
    assert rc == 1 and "3 of 3 episodes failed" in err.getvalue()


def test_a_plugin_cannot_reach_the_truth_in_a_suite_run(workspace: Path) -> None:
    """Issue 13, acceptance 1: the gc / frame cheat finds the env in-process (its robot
    RMSE is then exactly 0), but a suite runs a plug-in in its own process, where there is
    no env to find; the record says so (``isolation: process``)."""
    import gymnasium as gym

    import parts_env  # noqa: F401
    from baselines.nav import NavigationController
    from leaderboard.episode import run_episode
    from leaderboard.runner import load_object

    cheat = f"{workspace / 'my_filters.py'}:Cheat"
    env = gym.make("PartsRearrange-v2", n_parts=1, noise="medium")
    res = run_episode(
        env, NavigationController(), load_object(cheat)(), seed=3,
        estimator_rng=np.random.default_rng(0),
    )  # fmt: skip
    assert res.summary["rmse_robot"] == 0.0  # in-process the cheat works
    run_suite(
        str(workspace / "tiny-v1.toml"), [MethodSpec("nav", cheat)], FN,
        out_dir=workspace / "res", workers=1, progress=False,
    )  # fmt: skip
    recs = read_records(workspace / "res").records
    assert len(recs) == 3 and all(r["status"] == "ok" for r in recs)
    assert all(r["metrics"]["isolation"] == "process" for r in recs)
    assert min(r["metrics"]["rmse_robot"] for r in recs) > 0.05
    # file plug-ins' records carry their code's hash; --verify re-runs them (isolated too)
    # and refuses them once the file has changed
    from leaderboard.verify import verify_records

    plugin = workspace / "my_filters.py"
    assert all(len(r["code_sha256"]["estimator"]) == 64 for r in recs)
    assert verify_records(recs, 1, suite_files=[workspace / "tiny-v1.toml"]) == []
    plugin.write_text(plugin.read_text() + "\n# edited\n")
    refused = verify_records(recs, 1, suite_files=[workspace / "tiny-v1.toml"])
    assert [r["reason"] for r in refused] == [
        "the plug-in's code is not the code the record was made with (code_sha256)"
    ]


# ---------------------------------------------------------------- verifiable records, identity
def test_verify_refuses_forged_records_and_passes_genuine_ones(workspace: Path) -> None:
    """Issue 13, acceptance 2: ``--verify`` re-runs records; a hand-written file for a
    method that never ran, and a genuine record with an edited metric, are refused (with the
    reason); genuine records pass. A crlb_gap no honest method reaches is flagged."""
    from leaderboard.records import dumps_record
    from leaderboard.verify import verify_records

    suite = str(workspace / "tiny-v1.toml")
    run_suite(suite, [MethodSpec("nav", "kalman")], FN, out_dir=workspace / "res", progress=False)
    genuine = read_records(workspace / "res").records
    assert verify_records(genuine, 2, suite_files=[suite]) == []
    main_recs = [r for r in genuine if not r["episode"]["reference"]]
    forged = []
    for r in main_recs:
        fake = json.loads(json.dumps(r))
        fake["method"] = {**fake["method"], "estimator": "kalman", "label": "nav(Oracle9000)",
                          "estimator_kwargs": {"secret": 1}}  # fmt: skip
        fake["metrics"]["crlb_gap"] = 0.5
        forged.append(fake)
    edited = json.loads(json.dumps(main_recs[0]))
    edited["metrics"]["dry"] *= 0.5
    path = workspace / "forged" / "tiny-v1-dev.jsonl"
    path.parent.mkdir()
    path.write_text("".join(dumps_record(r) + "\n" for r in forged))
    refused = verify_records([*genuine, *forged, edited], 3, suite_files=[suite])
    by = {r["label"]: r["reason"] for r in refused}
    assert set(by) == {"nav(Oracle9000)", "nav(kalman)"}
    assert "error" in by["nav(Oracle9000)"] and "secret" in by["nav(Oracle9000)"]
    assert by["nav(kalman)"].startswith("episode 0: dry: recorded")
    # the CLI: the forged method's rows are left out and named; exit status 1
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(
            [
                *("board", str(workspace / "res"), str(path), "--verify", "2"),
                *("--suite-file", suite, "--out-md", str(workspace / "b.md")),
                *("--out-html", str(workspace / "b.html")),
            ]
        )
    md = (workspace / "b.md").read_text()
    assert rc == 1 and "refused: nav(Oracle9000)" in err.getvalue()
    assert "Refused by --verify: nav(Oracle9000)" in md and "| nav(Oracle9000)" not in md
    # without --verify it is on the board, but flagged
    write_board([workspace / "res", path], out_md=workspace / "c.md", out_html=None)
    flagged = (workspace / "c.md").read_text()
    assert "Flagged: nav(Oracle9000)" in flagged and "crlb_gap 0.500" in flagged


def test_records_of_another_identity_are_kept_apart(workspace: Path) -> None:
    """Issue 13, acceptance 2: a record of another dependency version, suite file or
    entropy never replaces or pairs with this installation's; the runner reruns its
    episodes (with a warning) and the board shows each identity as its own suite."""
    from leaderboard.board import build_board
    from leaderboard.records import dumps_record, latest_records

    suite = str(workspace / "tiny-v1.toml")
    run_suite(suite, [MethodSpec("nav", "raw")], FN, out_dir=workspace / "res", progress=False)
    path = workspace / "res" / "tiny-v1-dev.jsonl"
    recs = read_records(path).records
    assert all(r["suite_sha256"] and len(r["suite_sha256"]) == 64 for r in recs)
    other = []
    for r, change in zip(recs, ["numpy", "suite_sha256", "entropy"] * 3, strict=False):
        o = json.loads(json.dumps(r))
        if change == "numpy":
            o["versions"]["numpy"] = "1.26.4"
        elif change == "suite_sha256":
            o["suite_sha256"] = "0" * 64
        else:
            o["seeds"]["entropy_sha256"] = "f" * 64
        other.append(o)
    assert len(latest_records([*recs, *other])) == len(recs) + len(other)
    board = build_board([*recs, *other], n_boot=200)
    suites = {row.suite for row in board.rows}
    assert len(suites) == 1 + len({json.dumps(o["versions"]) + o["suite_sha256"]
                                   + o["seeds"]["entropy_sha256"] for o in other})  # fmt: skip
    assert all(s.startswith("tiny-v1 [v1, suite ") for s in suites)
    # a file whose records are all of another identity: the run redoes every episode
    path.write_text("".join(dumps_record(o) + "\n" for o in other))
    with pytest.warns(RuntimeWarning, match="3 records were made under another"):
        again = run_suite(
            suite, [MethodSpec("nav", "raw")], FN, out_dir=workspace / "res", progress=False
        )
    assert again.skipped == 0 and again.ok == again.total


def test_board_writes_next_to_the_records_not_over_the_committed_board(
    workspace: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 14, acceptance 3: ``parts-bench board my-results`` run from the repository root
    writes ``my-results/LEADERBOARD.md`` and ``my-results/site/index.html`` and leaves the
    committed ``leaderboard/`` files untouched (it used to overwrite them)."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    committed = [
        root / "leaderboard" / "LEADERBOARD.md",
        root / "leaderboard" / "site" / "index.html",
    ]
    before = [hashlib.sha256(p.read_bytes()).hexdigest() for p in committed]
    suite = str(workspace / "tiny-v1.toml")
    res = workspace / "my-results"
    run_suite(suite, [MethodSpec("nav", "raw")], FN, out_dir=res, progress=False)
    monkeypatch.chdir(root)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["board", str(res)]) == 0
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in committed] == before
    assert "nav(raw)" in (res / "LEADERBOARD.md").read_text()
    assert (res / "site" / "index.html").is_file()
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["board", str(res), "--out", str(workspace / "elsewhere")]) == 0
    assert (workspace / "elsewhere" / "LEADERBOARD.md").is_file()


def test_verify_passes_round_off_and_refuses_more(workspace: Path) -> None:
    """Another CPU's kernels round differently (about 1e-14 relative): a float metric off
    by round-off reproduces (reported as such); off by 1e-6, or a count off by one, does
    not, and the reason names that metric."""
    from leaderboard.verify import ROUNDOFF_RTOL, verify_records

    suite = str(workspace / "tiny-v1.toml")
    run_suite(suite, [MethodSpec("nav", "kalman")], FN, out_dir=workspace / "res", progress=False)
    genuine = [r for r in read_records(workspace / "res").records if not r["episode"]["reference"]]
    rec = genuine[0]
    key = next(k for k, v in sorted(rec["metrics"].items()) if isinstance(v, float) and v > 0.1)
    count = next(k for k, v in sorted(rec["metrics"].items()) if type(v) is int)
    lines: list[str] = []

    def nudged(name: str, value: object) -> dict[str, object]:
        out = json.loads(json.dumps(rec))
        out["metrics"][name] = value
        return out

    v = rec["metrics"][key]
    ok = verify_records([nudged(key, v * (1 + 1e-3 * ROUNDOFF_RTOL))], 1, suite_files=[suite],
                        progress=lines.append)  # fmt: skip
    assert ok == [] and "ok (round-off: largest relative difference" in lines[-1]
    for name, value in ((key, v * (1 + 1e-6)), (count, rec["metrics"][count] + 1)):
        refused = verify_records([nudged(name, value)], 1, suite_files=[suite])
        assert len(refused) == 1 and refused[0]["reason"].startswith(f"episode 0: {name}:")


def test_a_suites_baseline_is_the_controllers_row_before_a_learned_one() -> None:
    """rl-v2 has no ``nav(opt-pf, closed-loop)`` row; its opt-pf baseline must be the
    controller on opt-pf, not the learned policy whose label sorts first."""
    from leaderboard.board import _pick_baselines

    nav = {"estimator": "opt-pf", "policy": "nav"}
    learned = {"estimator": "opt-pf", "policy": "baselines/models/ppo-dagger-p2/ppo.zip"}
    methods = {
        "dagger-subtask-p2(opt-pf, control-input)": learned,
        "nav-nostop(opt-pf, control-input)": nav,
        "nav(opt-pf, control-input)": nav,
    }
    wanted = {"opt-pf": "nav(opt-pf, closed-loop)", "raw": "nav(raw)"}
    assert _pick_baselines(methods, wanted) == {"opt-pf": "nav(opt-pf, control-input)", "raw": None}
    only_learned = {"dagger-subtask-p2(opt-pf, control-input)": learned}
    assert (
        _pick_baselines(only_learned, wanted)["opt-pf"]
        == "dagger-subtask-p2(opt-pf, control-input)"
    )
    named = {**methods, "nav(opt-pf, closed-loop)": nav}
    assert _pick_baselines(named, wanted)["opt-pf"] == "nav(opt-pf, closed-loop)"
