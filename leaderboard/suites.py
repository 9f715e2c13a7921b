"""Benchmark suites: versioned TOML files in ``leaderboard/suites/`` and their episodes.

A suite file (read with :mod:`tomllib`) has

.. code-block:: toml

    name = "paper-v3"
    version = 1
    description = "..."
    truth = "env"            # "env" (pymunk environment) | "eq9" (the seed's CRLB truth)
    bound = "env"            # crlb_gap bound: "env" (F = I), "closed-loop" (eq. 11), "none"
    command = "given"        # the estimator gets the commanded action, or None ("withheld");
                             # default "given" for truth "env", "withheld" (the only value
                             # allowed) for truth "eq9"
    per_step = true          # eq9 only: false drops the per-step series from the records
    time_budget_s = 300.0    # per (method, episode); default DEFAULT_TIME_BUDGET_S
    metrics = ["dry_ratio", "kh_ratio", ...]   # what the board shows, in order

    [task]                   # fixed make_task settings of every episode
    n_parts = 6
    noise_model = "gaussian"

    [grid]                   # Cartesian product, in this order: one cell per combination
    difficulty = ["easy", "medium", "hard"]
    noise = ["low", "medium", "high"]

    [episodes]
    arrangements = 10        # arrangements per cell
    replicates = 1           # noise replicates per arrangement (Monte-Carlo runs)
    seed_axes = ["difficulty"]   # grid axes that change the seeds (see below)

    [estimator_defaults]     # to the estimators that take them, unless the method sets them
    n_particles = 100

    [policy_defaults]        # to the policies that take them, unless the method sets them
    placement = "belief"     # the analytic controller's placement rule ("belief" | "literal")

    [reference]              # optional: one noise-free run per arrangement
    noise = "none"
    policy = "nav"
    estimator = "raw"

    [quick.episodes]         # the --quick subset: fewer arrangements / replicates,
    arrangements = 2         # and optionally [quick.grid] (a subset of each axis' values)

**Seeds** (docs/MODEL.md §9; docs/DESIGN.md "Seeds"). One ``numpy.random.SeedSequence``
per episode, ``SeedSequence(entropy, spawn_key=seed_key)``, with
``seed_key = (seed cell, arrangement, replicate)``. The *seed cell* counts only the
combinations of ``seed_axes``: the other axes (the noise level) share seeds, so every
noise level, and the noise-free reference, sees the same arrangement and the same
underlying random draws (common random numbers; paired across noise levels as well as
across methods). Its children ``spawn_key + (0,)``, ``(1,)``, ``(2,)`` give the env seed
(the env spawns its own ``layout``, ``sensor`` and ``actuation`` streams from
``SeedSequence(env_seed)``, children 0, 1, 2), the estimator's and the policy's
generators. ``arrangement_seed`` is the env seed of replicate 0: the layout comes from its
layout stream, the noise from ``env_seed`` (they differ only for ``replicates > 1``, the
``crlb-v3`` Monte-Carlo runs from one arrangement).

``entropy`` is derived from ``sha256("parts-rearrange/<name>/v<version>/dev")`` on the
``dev`` split; the ``test`` split needs entropy given at run time (never stored in the
repository), and records then store only its SHA-256 fingerprint.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from leaderboard.records import MethodSpec
from leaderboard.stats import lower_is_better
from parts_env.env import ENV_STREAMS as _ENV_STREAM_NAMES

__all__ = [
    "DEFAULT_TIME_BUDGET_S",
    "ENV_STREAMS",
    "ROLES",
    "SPLITS",
    "SUITES_DIR",
    "TEST_ENTROPY_ENV",
    "EpisodeSpec",
    "Suite",
    "dev_entropy",
    "list_suites",
    "load_suite",
    "parse_entropy",
    "suite_sha256",
]

SUITES_DIR: Path = Path(__file__).with_name("suites")
#: Environment variable read for the test split's entropy when none is passed.
TEST_ENTROPY_ENV: str = "PARTS_BENCH_TEST_ENTROPY"
#: Per-(method, episode) wall-clock budget when a suite does not set ``time_budget_s``.
DEFAULT_TIME_BUDGET_S: float = 300.0
SPLITS: tuple[str, ...] = ("dev", "test")
#: Child index of each role under an episode's ``SeedSequence``.
ROLES: dict[str, int] = {"env": 0, "estimator": 1, "policy": 2}
#: Spawn keys of the env's own streams under ``SeedSequence(env_seed)`` (docs/MODEL.md §9),
#: in :data:`parts_env.env.ENV_STREAMS`' order: ``{"layout": [0], "sensor": [1], ...}``.
ENV_STREAMS: dict[str, list[int]] = {name: [i] for i, name in enumerate(_ENV_STREAM_NAMES)}

_TOP_KEYS = {
    "name",
    "version",
    "description",
    "truth",
    "bound",
    "command",
    "per_step",
    "time_budget_s",
    "metrics",
    "task",
    "grid",
    "episodes",
    "estimator_defaults",
    "policy_defaults",
    "reference",
    "quick",
}
_EPISODE_KEYS = {"arrangements", "replicates", "seed_axes"}
_REFERENCE_KEYS = {"noise", "policy", "estimator", "estimator_kwargs"}
_TRUTHS = ("env", "eq9")
_BOUNDS = ("env", "closed-loop", "none")
#: Whether the estimator is handed the step's commanded action, or ``None``.
COMMANDS = ("given", "withheld")


def _fail_keys(where: str, keys: set[str], allowed: set[str]) -> None:
    bad = sorted(keys - allowed)
    if bad:
        hints = {k: difflib.get_close_matches(k, sorted(allowed), n=1) for k in bad}
        txt = ", ".join(
            f"{k!r}" + (f" (did you mean {h[0]!r}?)" if h else "") for k, h in hints.items()
        )
        raise ValueError(f"{where}: unknown key(s) {txt}; allowed: {sorted(allowed)}")


def dev_entropy(name: str, version: int, split: str = "dev") -> int:
    """The 128-bit entropy of a public split: ``sha256("parts-rearrange/NAME/vV/SPLIT")``."""
    digest = hashlib.sha256(f"parts-rearrange/{name}/v{version}/{split}".encode()).digest()
    return int.from_bytes(digest[:16], "big")


def parse_entropy(value: int | str) -> int:
    """Entropy given at run time: an int, a decimal string or a ``0x`` hex string (>= 0)."""
    if isinstance(value, str):
        s = value.strip()
        try:
            out = int(s, 16) if s.lower().startswith("0x") else int(s)
        except ValueError:
            raise ValueError(
                f"entropy must be a non-negative int (decimal or 0x-hex), got {value!r}; "
                "make one with: python -c 'import secrets; print(secrets.randbits(128))'"
            ) from None
    else:
        out = int(value)
    if out < 0:
        raise ValueError(f"entropy must be >= 0, got {out}")
    return out


def _fingerprint(entropy: int) -> str:
    return hashlib.sha256(str(entropy).encode()).hexdigest()


def _child_seed(entropy: int, key: tuple[int, ...]) -> int:
    ss = np.random.SeedSequence(entropy, spawn_key=key)
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))  # 63-bit, JSON-safe in Python


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything an episode function needs about one episode (picklable).

    Attributes
    ----------
    suite, suite_version, split : str, int, str
        Where it comes from.
    index : int
        Episode index within the suite (unique per split; the resume key with the label).
    cell : dict
        Task settings: the suite's ``[task]`` plus this cell's grid values (``n_parts``,
        ``difficulty``, ``noise``, ``noise_model`` ...), for ``make_task``/``gym.make``.
    arrangement, replicate : int
        Arrangement within the cell and noise replicate within the arrangement.
    reference : bool
        A noise-free reference run (its ``cell["noise"]`` is the reference noise).
    seed_key : tuple of int
        Spawn key of the episode's ``SeedSequence``; equal keys mean the same arrangement.
    entropy : int
        Root entropy (the test split's is never written to records).
    env_seed : int
        ``env.reset(seed=env_seed)``.
    arrangement_seed : int
        The env seed whose layout stream gives the arrangement (== ``env_seed`` unless
        ``replicates > 1``).
    truth, bound : str
        The suite's truth process (``env`` | ``eq9``) and ``crlb_gap`` bound
        (``env`` | ``closed-loop`` | ``none``).
    command : str
        ``given``: ``estimator.step(action, obs)`` receives the action the policy computed
        from the estimator's own estimate (``truth = "env"`` only); ``withheld``: it receives
        ``None`` (``truth = "eq9"`` only, where the command is the law at the true state).
    per_step : bool
        Whether an eq. 9 record keeps its per-step series (``leaderboard.eq9.PER_STEP_KEYS``).
    estimator_defaults : dict
        Suite defaults for the estimator (e.g. ``n_particles``), overridden by the method.
    policy_defaults : dict
        Suite defaults for the policy (e.g. the analytic controller's ``placement`` rule),
        passed to a policy class that takes them, overridden by the method.
    time_budget_s : float
        Wall-clock budget of this episode.
    deadline : float or None
        ``time.monotonic()`` deadline set by the runner in the worker; an episode loop may
        check it (the runner also interrupts the episode with ``SIGALRM`` where it can).
    """

    suite: str
    suite_version: int
    split: str
    index: int
    cell: dict[str, Any]
    arrangement: int
    replicate: int
    reference: bool
    seed_key: tuple[int, ...]
    entropy: int = field(repr=False)
    env_seed: int
    arrangement_seed: int
    truth: str = "env"
    bound: str = "env"
    command: str = "given"
    per_step: bool = True
    estimator_defaults: dict[str, Any] = field(default_factory=dict)
    policy_defaults: dict[str, Any] = field(default_factory=dict)
    time_budget_s: float = DEFAULT_TIME_BUDGET_S
    deadline: float | None = None
    suite_sha256: str = ""

    def __hash__(self) -> int:
        return hash((self.suite, self.suite_version, self.split, self.index, self.seed_key))

    def seed_sequence(self, role: str) -> np.random.SeedSequence:
        """The ``SeedSequence`` of a role (``env``, ``estimator``, ``policy``)."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {sorted(ROLES)}, got {role!r}")
        return np.random.SeedSequence(self.entropy, spawn_key=(*self.seed_key, ROLES[role]))

    def rng(self, role: str) -> np.random.Generator:
        """An independent ``Generator`` for ``estimator`` or ``policy``."""
        return np.random.default_rng(self.seed_sequence(role))

    def estimator_kwargs(self, method: MethodSpec) -> dict[str, Any]:
        """Suite defaults updated by the method's own keyword arguments.

        Only defaults the method does not set are added; an estimator that does not take a
        default (e.g. ``raw`` has no ``n_particles``) should be handled by the episode
        function (for instance by dropping defaults the class does not accept).
        """
        return {**self.estimator_defaults, **dict(method.estimator_kwargs)}

    def record_fields(self) -> dict[str, Any]:
        """The record's ``episode`` entry."""
        return {
            "index": self.index,
            "cell": dict(self.cell),
            "arrangement": self.arrangement,
            "replicate": self.replicate,
            "reference": self.reference,
            "seed_key": list(self.seed_key),
        }

    def record_seeds(self) -> dict[str, Any]:
        """The record's ``seeds`` entry (no entropy on the test split, only its SHA-256)."""
        key = list(self.seed_key)
        return {
            "entropy": str(self.entropy) if self.split != "test" else None,
            "entropy_sha256": _fingerprint(self.entropy),
            "spawn_key": key,
            "env_seed": self.env_seed,
            "arrangement_seed": self.arrangement_seed,
            "env_streams": ENV_STREAMS,
            "estimator": [*key, ROLES["estimator"]],
            "policy": [*key, ROLES["policy"]],
        }


@dataclass(frozen=True)
class Suite:
    """A parsed suite file (see the module docstring).

    Use :func:`load_suite`; :meth:`episodes` lists the episodes of a split and
    :meth:`tasks` the (method, episode) pairs of a run.
    """

    name: str
    version: int
    description: str
    truth: str
    bound: str
    time_budget_s: float
    metrics: tuple[str, ...]
    command: str
    task: dict[str, Any]
    grid: dict[str, list[Any]]
    arrangements: int
    replicates: int
    seed_axes: tuple[str, ...]
    estimator_defaults: dict[str, Any]
    reference: dict[str, Any] | None
    quick_overrides: dict[str, Any]
    is_quick: bool = False
    policy_defaults: dict[str, Any] = field(default_factory=dict)
    per_step: bool = True
    source: str | None = None
    #: SHA-256 of the suite's definition (:func:`suite_sha256`; quick and full runs share it)
    sha256: str = ""

    @property
    def run_name(self) -> str:
        """The suite name written to records (a quick run's records are a subset of the full
        run's, under the same name and episode indices)."""
        return self.name

    @property
    def reference_method(self) -> MethodSpec | None:
        """The method of the noise-free reference runs, if the suite has them."""
        if self.reference is None:
            return None
        return MethodSpec(
            policy=self.reference.get("policy", "nav"),
            estimator=self.reference.get("estimator", "raw"),
            estimator_kwargs=self.reference.get("estimator_kwargs", {}),
        )

    def n_episodes(self, split: str = "dev") -> int:
        """Number of episodes of a split (reference runs included)."""
        if self.is_quick:
            return len(self.episodes(split, entropy=0 if split == "test" else None))
        n = len(self.cells()) * self.arrangements * self.replicates
        if self.reference is not None:
            n_seed = 1
            for a in self.seed_axes:
                n_seed *= len(self.grid[a])
            n += n_seed * self.arrangements
        return n

    def cells(self) -> list[dict[str, Any]]:
        """Task settings of every cell: ``[task]`` plus one grid combination, grid order."""
        axes = list(self.grid)
        out = []
        for combo in itertools.product(*(self.grid[a] for a in axes)):
            out.append({**self.task, **dict(zip(axes, combo, strict=True))})
        return out

    def quick(self) -> Suite:
        """The ``[quick]`` subset: the full suite's episodes whose arrangement and replicate
        are below ``[quick.episodes]`` and whose cell lies in ``[quick.grid]``, with their
        seeds and indices (so quick records are full records and sit next to them)."""
        if self.is_quick:
            return self
        return dataclasses.replace(self, is_quick=True)

    def _in_quick(self, e: EpisodeSpec) -> bool:
        q = self.quick_overrides
        ep = q.get("episodes", {})
        if e.arrangement >= ep.get("arrangements", self.arrangements):
            return False
        if e.replicate >= ep.get("replicates", self.replicates):
            return False
        for axis, values in q.get("grid", {}).items():
            if e.reference and axis == "noise":
                continue
            if e.cell.get(axis) not in values:
                return False
        return True

    def _entropy(self, split: str, entropy: int | str | None) -> int:
        """The root entropy of a split: given (or ``$PARTS_BENCH_TEST_ENTROPY``) for
        ``test``; for ``dev`` the public :func:`dev_entropy` (another one is refused: records
        of the dev split must pair across methods and runs)."""
        if split == "test":
            if entropy is None:
                entropy = os.environ.get(TEST_ENTROPY_ENV) or None
            if entropy is None:
                raise ValueError(
                    "the test split needs entropy given at run time (--entropy or "
                    "$PARTS_BENCH_TEST_ENTROPY); it is never stored in the repository"
                )
            return parse_entropy(entropy)
        public = dev_entropy(self.name, self.version, split)
        if entropy is not None and parse_entropy(entropy) != public:
            raise ValueError(
                f"the {split} split's entropy is fixed (sha256 of "
                f"'parts-rearrange/{self.name}/v{self.version}/{split}'), got entropy "
                f"{entropy!r}; other arrangements are the test split's: --split test --entropy N"
            )
        return public

    def _slots(self) -> list[tuple[dict[str, Any], int, int, int, bool]]:
        """``(cell, seed cell, arrangement, replicate, reference)`` of every episode, in
        index order: cells × arrangements × replicates, then the reference runs (one per
        seed cell and arrangement; the arrangements of a seed cell share one cell dict)."""
        seed_axes = [a for a in self.grid if a in self.seed_axes]
        seed_cells = list(itertools.product(*(self.grid[a] for a in seed_axes)))
        out: list[tuple[dict[str, Any], int, int, int, bool]] = []
        for cell in self.cells():
            sc = seed_cells.index(tuple(cell[a] for a in seed_axes))
            for a in range(self.arrangements):
                for r in range(self.replicates):
                    out.append((dict(cell), sc, a, r, False))
        if self.reference is not None:
            ref_noise = self.reference.get("noise", "none")
            for sc, values in enumerate(seed_cells):
                base = self.cells()[0]
                cell = {**base, **dict(zip(seed_axes, values, strict=True)), "noise": ref_noise}
                cell.pop("noise_model", None)
                cell["noise_model"] = "gaussian"
                for a in range(self.arrangements):
                    out.append((cell, sc, a, 0, True))
        return out

    def episodes(self, split: str = "dev", entropy: int | str | None = None) -> list[EpisodeSpec]:
        """All episodes of a split: cells × arrangements × replicates, then references.

        Parameters
        ----------
        split : {"dev", "test"}
        entropy : int or str, optional
            Required for ``test`` (given at run time, else read from
            ``$PARTS_BENCH_TEST_ENTROPY``); for ``dev`` it replaces the public entropy if
            given (a private dev run).

        Returns
        -------
        list of EpisodeSpec
            Indices ``0 .. n-1`` in a fixed order; reference runs (one per seed cell and
            arrangement, replicate 0) come last.
        """
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        ent = self._entropy(split, entropy)
        common: dict[str, Any] = {
            "suite": self.run_name,
            "suite_version": self.version,
            "split": split,
            "entropy": ent,
            "truth": self.truth,
            "bound": self.bound,
            "command": self.command,
            "per_step": self.per_step,
            "estimator_defaults": dict(self.estimator_defaults),
            "policy_defaults": dict(self.policy_defaults),
            "time_budget_s": self.time_budget_s,
            "suite_sha256": self.sha256,
        }
        # the env stream varies with the replicate; the arrangement is shared by them
        out = [
            EpisodeSpec(
                index=i,
                cell=cell,
                arrangement=a,
                replicate=r,
                reference=reference,
                seed_key=(sc, a, r),
                env_seed=_child_seed(ent, (sc, a, r, ROLES["env"])),
                arrangement_seed=_child_seed(ent, (sc, a, 0, ROLES["env"])),
                **common,
            )
            for i, (cell, sc, a, r, reference) in enumerate(self._slots())
        ]
        if self.is_quick:
            out = [e for e in out if self._in_quick(e)]
        return out

    def tasks(
        self,
        methods: list[MethodSpec],
        split: str = "dev",
        entropy: int | str | None = None,
    ) -> list[tuple[MethodSpec, EpisodeSpec]]:
        """The (method, episode) pairs of a run: every method on every non-reference
        episode, and the suite's reference method on the reference episodes."""
        eps = self.episodes(split, entropy)
        out = [(m, e) for m in methods for e in eps if not e.reference]
        ref = self.reference_method
        if ref is not None:
            out += [(ref, e) for e in eps if e.reference]
        return out


def _check_identity(raw: Mapping[str, Any], where: str) -> tuple[str, int]:
    """The suite's ``name`` and ``version``, checked.

    Returns
    -------
    name : str
        Non-empty.
    version : int
        At least 1.
    """
    for key in ("name", "version"):
        if key not in raw:
            raise ValueError(f"{where}: missing required key {key!r}")
    name = raw["name"]
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}: name must be a non-empty string, got {name!r}")
    version = raw["version"]
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"{where}: version must be an int >= 1, got {version!r}")
    return name, version


class _Process(NamedTuple):
    """A suite's truth process and what its episodes record and hand the estimator."""

    truth: str
    bound: str
    command: str
    per_step: bool
    time_budget_s: float


def _check_process(raw: Mapping[str, Any], where: str) -> _Process:
    """``truth``, ``bound``, ``command``, ``per_step`` and ``time_budget_s``, checked
    alone and against each other (``withheld`` and ``per_step = false`` need eq. 9).

    Returns
    -------
    _Process
    """
    truth = raw.get("truth", "env")
    if truth not in _TRUTHS:
        raise ValueError(f"{where}: truth must be one of {_TRUTHS}, got {truth!r}")
    bound = raw.get("bound", "env")
    if bound not in _BOUNDS:
        raise ValueError(f"{where}: bound must be one of {_BOUNDS}, got {bound!r}")
    command = raw.get("command", "withheld" if truth == "eq9" else "given")
    if command not in COMMANDS:
        raise ValueError(f"{where}: command must be one of {COMMANDS}, got {command!r}")
    if command == "withheld" and truth != "eq9":
        raise ValueError(
            f"{where}: command = 'withheld' needs truth = 'eq9' (the environment's episodes "
            f"hand the estimator the action the policy took), got truth = {truth!r}"
        )
    if command == "given" and truth == "eq9":
        raise ValueError(
            f"{where}: truth = 'eq9' needs command = 'withheld' (or no command key), got "
            "command = 'given': the eq. 9 command is the control law at the true state, so "
            "handing it to the estimator would feed it the truth"
        )
    per_step = raw.get("per_step", True)
    if not isinstance(per_step, bool):
        raise ValueError(f"{where}: per_step must be true or false, got {per_step!r}")
    if not per_step and truth != "eq9":
        raise ValueError(
            f"{where}: per_step = false needs truth = 'eq9' (only eq. 9 records carry "
            f"per-step series), got truth = {truth!r}; remove the key"
        )
    budget = float(raw.get("time_budget_s", DEFAULT_TIME_BUDGET_S))
    if not budget > 0:
        raise ValueError(f"{where}: time_budget_s must be > 0, got {budget!r}")
    return _Process(truth, bound, command, per_step, budget)


def _check_grid(raw: Mapping[str, Any], where: str) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """The ``[grid]`` (non-empty lists without duplicates) and the fixed ``[task]`` settings
    (no key in both).

    Returns
    -------
    grid : dict
        Axis -> values.
    task : dict
        The settings of every episode.
    """
    grid = dict(raw.get("grid", {}))
    for axis, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}: grid.{axis} must be a non-empty list, got {values!r}")
        if len(set(map(repr, values))) != len(values):
            raise ValueError(f"{where}: grid.{axis} has duplicates: {values!r}")
    task = dict(raw.get("task", {}))
    clash = sorted(set(task) & set(grid))
    if clash:
        raise ValueError(f"{where}: {clash} set in both [task] and [grid]")
    return grid, task


def _check_episodes(
    raw: Mapping[str, Any], where: str, grid: Mapping[str, Any]
) -> tuple[int, int, tuple[str, ...]]:
    """The ``[episodes]`` table, checked.

    Returns
    -------
    arrangements, replicates : int
        At least 1 (default 1).
    seed_axes : tuple of str
        Grid axes (default: all of them).
    """
    ep = dict(raw.get("episodes", {}))
    _fail_keys(f"{where} [episodes]", set(ep), _EPISODE_KEYS)
    arrangements = ep.get("arrangements", 1)
    replicates = ep.get("replicates", 1)
    for label, v in (("arrangements", arrangements), ("replicates", replicates)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{where}: episodes.{label} must be an int >= 1, got {v!r}")
    seed_axes = tuple(ep.get("seed_axes", list(grid)))
    unknown_axes = sorted(set(seed_axes) - set(grid))
    if unknown_axes:
        raise ValueError(
            f"{where}: episodes.seed_axes {unknown_axes} are not grid axes {list(grid)}"
        )
    return arrangements, replicates, seed_axes


def _check_reference(
    raw: Mapping[str, Any], where: str, grid: Mapping[str, Any], task: Mapping[str, Any]
) -> dict[str, Any] | None:
    """The ``[reference]`` table (a copy), or None; it needs a noise setting to replace."""
    reference = raw.get("reference")
    if reference is None:
        return None
    _fail_keys(f"{where} [reference]", set(reference), _REFERENCE_KEYS)
    if "noise" not in grid and "noise" not in task:
        raise ValueError(f"{where}: a [reference] needs a noise setting to replace")
    return dict(reference)


def _check_quick(
    raw: Mapping[str, Any],
    where: str,
    grid: Mapping[str, list[Any]],
    arrangements: int,
    replicates: int,
) -> dict[str, Any]:
    """The ``[quick]`` table, checked to be a subset of the full run.

    Returns
    -------
    dict
        The table as given (``episodes`` and ``grid`` overrides).
    """
    quick = dict(raw.get("quick", {}))
    _fail_keys(f"{where} [quick]", set(quick), {"episodes", "grid"})
    q_ep = dict(quick.get("episodes", {}))
    _fail_keys(f"{where} [quick.episodes]", set(q_ep), {"arrangements", "replicates"})
    for label, full in (("arrangements", arrangements), ("replicates", replicates)):
        v = q_ep.get(label, full)
        if not isinstance(v, int) or not 1 <= v <= full:
            raise ValueError(
                f"{where}: quick.episodes.{label} must be an int in [1, {full}] (a subset of "
                f"the full run), got {v!r}"
            )
    for axis, values in dict(quick.get("grid", {})).items():
        full_values = grid.get(axis)
        if full_values is None or not isinstance(values, list) or not values:
            raise ValueError(
                f"{where}: quick.grid.{axis} must be a non-empty list of values of grid.{axis} "
                f"(the grid axes are {list(grid)}), got {values!r}"
            )
        extra = [v for v in values if v not in full_values]
        if extra:
            raise ValueError(
                f"{where}: quick.grid.{axis} values {extra} are not in grid.{axis} "
                f"{full_values} (the quick run is a subset of the full one)"
            )
    return quick


def _check_metrics(raw: Mapping[str, Any], where: str) -> tuple[str, ...]:
    """The board's ``metrics``, each one :func:`leaderboard.stats.lower_is_better` knows."""
    metrics = tuple(raw.get("metrics", ("dry", "kh", "collisions", "success")))
    for m in metrics:
        try:
            lower_is_better(m)
        except ValueError as exc:
            raise ValueError(f"{where}: metrics: {exc}") from None
    return metrics


def _build(raw: Mapping[str, Any], *, source: str | None, is_quick: bool = False) -> Suite:
    """Check a parsed suite file and build its :class:`Suite`.

    Raises
    ------
    ValueError
        Naming the file (``source``) and the first problem found, in the order: unknown
        keys, name/version, the truth process, grid/task, episodes, reference, quick,
        metrics.
    """
    where = source or "suite"
    _fail_keys(where, set(raw), _TOP_KEYS)
    name, version = _check_identity(raw, where)
    proc = _check_process(raw, where)
    grid, task = _check_grid(raw, where)
    arrangements, replicates, seed_axes = _check_episodes(raw, where, grid)
    reference = _check_reference(raw, where, grid, task)
    quick = _check_quick(raw, where, grid, arrangements, replicates)
    metrics = _check_metrics(raw, where)
    return Suite(
        name=name,
        version=version,
        description=str(raw.get("description", "")),
        truth=proc.truth,
        bound=proc.bound,
        time_budget_s=proc.time_budget_s,
        metrics=metrics,
        command=proc.command,
        per_step=proc.per_step,
        task=task,
        grid=grid,
        arrangements=arrangements,
        replicates=replicates,
        seed_axes=seed_axes,
        estimator_defaults=dict(raw.get("estimator_defaults", {})),
        policy_defaults=dict(raw.get("policy_defaults", {})),
        reference=reference,
        quick_overrides=quick,
        is_quick=is_quick,
        source=source,
        sha256=suite_sha256(raw),
    )


def suite_sha256(raw: Mapping[str, Any]) -> str:
    """SHA-256 of a parsed suite file as canonical JSON (sorted keys): comments and layout
    do not count, any value that changes the episodes or their scoring does."""
    text = json.dumps(raw, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def list_suites() -> list[str]:
    """Names of the suites shipped in ``leaderboard/suites/``."""
    return sorted(p.stem for p in SUITES_DIR.glob("*.toml"))


def load_suite(name_or_path: str | os.PathLike[str], *, quick: bool = False) -> Suite:
    """Load a shipped suite by name (``"paper-v3"``) or a TOML file by path.

    Parameters
    ----------
    name_or_path : str or path-like
    quick : bool
        Apply the suite's ``[quick]`` reduction.

    Raises
    ------
    ValueError
        Unknown name (with a did-you-mean hint) or an invalid file.

    Examples
    --------
    >>> s = load_suite("paper-v3")
    >>> s.n_episodes("dev")
    120
    """
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        names = list_suites()
        if str(name_or_path) not in names:
            hint = difflib.get_close_matches(str(name_or_path), names, n=2)
            extra = f"; did you mean {hint[0]!r}?" if hint else ""
            raise ValueError(f"unknown suite {str(name_or_path)!r}{extra} Shipped: {names}")
        p = SUITES_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        raise ValueError(f"suite file {str(p)!r} does not exist")
    with open(p, "rb") as fh:
        try:
            raw = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{p}: invalid TOML: {exc}") from exc
    suite = _build(raw, source=str(p))
    return suite.quick() if quick else suite
