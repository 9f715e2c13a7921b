"""Result records: one JSON line per (method, episode) under a versioned schema (docs/MODEL.md §9).

Schema version 1 (:data:`SCHEMA_VERSION`); every line is one JSON object with the keys

===============  ========================================================================
``schema``       ``1``
``suite``        suite name, e.g. ``"paper-v3"``
``suite_version`` int, the suite file's ``version``
``suite_sha256`` SHA-256 of the suite's definition (:func:`leaderboard.suites.suite_sha256`)
``kwargs``       ``{"estimator", "policy"}``: the keyword arguments each was built with (the
                 method's own and the suite defaults it takes, e.g. ``n_particles``)
``code_sha256``  only for file plug-ins: ``{"policy", "estimator"}`` SHA-256 of their files
``split``        ``"dev"`` or ``"test"``
``method``       ``{"policy", "estimator", "estimator_kwargs", "policy_kwargs", "label"}``
``episode``      ``{"index", "cell", "arrangement", "replicate", "reference", "seed_key"}``;
                 ``cell`` holds the task settings (``n_parts``, ``difficulty``, ``noise``,
                 ``noise_model``, ...), ``reference`` marks a noise-free reference run
``seeds``        ``{"entropy", "entropy_sha256", "spawn_key", "env_seed",
                 "arrangement_seed", "env_streams", "estimator", "policy"}`` (see
                 :mod:`leaderboard.suites`); ``entropy`` is ``null`` on the ``test`` split
``metrics``      dict of JSON values returned by the episode function (``{}`` unless ok)
``versions``     ``{"package", "numpy", "gymnasium", "pymunk", "python", "env"}`` (``env``: the
                 environment id whose dynamics ran, e.g. ``PartsRearrange-v2``)
``wall_time``    seconds spent on the episode in the worker
``status``       ``"ok"``, ``"error"`` or ``"timeout"``
``message``      ``null`` when ok, else the error text
===============  ========================================================================

Lines are written with ``sort_keys`` and compact separators and no ``NaN`` (non-finite
floats become ``null``), so a record is byte-for-byte reproducible apart from
``wall_time``. :class:`RecordWriter` appends each line with one ``write()`` on an
``O_APPEND`` descriptor followed by ``fsync``; :func:`read_records` skips (and reports) a
truncated last line left by a killed run, and a writer reopening the file cuts it off.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.labels import method_label
from parts_env.provenance import versions

__all__ = [
    "SCHEMA_VERSION",
    "STATUSES",
    "MethodSpec",
    "ReadResult",
    "RecordWriter",
    "done_keys",
    "dumps_record",
    "jsonable",
    "latest_records",
    "make_record",
    "method_label",
    "read_records",
    "record_key",
    "record_problem",
    "records_path",
    "versions",
]

SCHEMA_VERSION: int = 1
STATUSES: tuple[str, ...] = ("ok", "error", "timeout")


@dataclass(frozen=True)
class MethodSpec:
    """A method: a policy fed by an estimator (docs/MODEL.md §9).

    Parameters
    ----------
    policy : str
        ``"nav"`` (the analytic controller), ``"module:Class"``, ``"path/file.py:Class"``
        or the path of a saved SB3 model.
    estimator : str
        ``"raw" | "kalman" | "sir-pf" | "opt-pf" | "oracle"`` or a third-party spec.
    estimator_kwargs, policy_kwargs : mapping
        Keyword arguments (JSON values), e.g. ``{"motion": "closed-loop"}``.
    name : str, optional
        Explicit board label (``--name``); default :func:`method_label`.
    """

    policy: str = "nav"
    estimator: str = "raw"
    estimator_kwargs: Mapping[str, Any] = field(default_factory=dict)
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    name: str | None = None

    def __post_init__(self) -> None:
        for attr in ("policy", "estimator"):
            v = getattr(self, attr)
            if not isinstance(v, str) or not v:
                raise ValueError(f"MethodSpec.{attr} must be a non-empty string, got {v!r}")
        for attr in ("estimator_kwargs", "policy_kwargs"):
            v = getattr(self, attr)
            if not isinstance(v, Mapping):
                raise ValueError(f"MethodSpec.{attr} must be a mapping, got {type(v).__name__}")
            try:
                json.dumps(dict(v), allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"MethodSpec.{attr} must hold JSON values: {exc}") from exc
            object.__setattr__(self, attr, dict(v))

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    @property
    def label(self) -> str:
        """The board label (``name`` if given)."""
        if self.name:
            return self.name
        return method_label(self.policy, self.estimator, self.estimator_kwargs)

    def to_dict(self) -> dict[str, Any]:
        """The record's ``method`` entry."""
        return {
            "policy": self.policy,
            "estimator": self.estimator,
            "estimator_kwargs": dict(self.estimator_kwargs),
            "policy_kwargs": dict(self.policy_kwargs),
            "label": self.label,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MethodSpec:
        """Inverse of :meth:`to_dict` (a stored label different from the default is kept)."""
        spec = cls(
            policy=data.get("policy", "nav"),
            estimator=data.get("estimator", "raw"),
            estimator_kwargs=data.get("estimator_kwargs") or {},
            policy_kwargs=data.get("policy_kwargs") or {},
        )
        label = data.get("label")
        if label and label != spec.label:
            spec = cls(
                spec.policy, spec.estimator, spec.estimator_kwargs, spec.policy_kwargs, label
            )
        return spec


def jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and non-finite floats to plain JSON values.

    Non-finite floats become ``None`` (JSON has no ``NaN``). Raises ``TypeError`` for
    anything else that JSON cannot hold.
    """
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if value is None or isinstance(value, str):
        return value
    raise TypeError(
        f"metric values must be JSON values (numbers, strings, bools, lists, dicts), got "
        f"{type(value).__name__}: {value!r}"
    )


def make_record(
    *,
    suite: str,
    suite_version: int,
    split: str,
    method: MethodSpec,
    episode: Mapping[str, Any],
    seeds: Mapping[str, Any],
    metrics: Mapping[str, Any] | None,
    status: str,
    message: str | None = None,
    wall_time: float = 0.0,
    versions_: Mapping[str, Any] | None = None,
    suite_sha256: str | None = None,
) -> dict[str, Any]:
    """Assemble and validate one record (see the module docstring for the schema)."""
    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
    if status == "ok" and message is not None:
        raise ValueError("an ok record has message=None")
    if status != "ok" and not message:
        raise ValueError(f"a {status!r} record needs a message")
    return {
        "schema": SCHEMA_VERSION,
        "suite": suite,
        "suite_version": int(suite_version),
        "suite_sha256": suite_sha256,
        "split": split,
        "method": method.to_dict(),
        "episode": jsonable(dict(episode)),
        "seeds": jsonable(dict(seeds)),
        "metrics": jsonable(dict(metrics or {})) if status == "ok" else {},
        "versions": dict(versions_ if versions_ is not None else versions()),
        "wall_time": float(wall_time),
        "status": status,
        "message": message,
    }


def dumps_record(record: Mapping[str, Any]) -> str:
    """One canonical JSON line (sorted keys, compact, no NaN), without the newline."""
    return json.dumps(jsonable(record), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _minor(version: Any) -> str | None:
    """``"2.4.6"`` → ``"2.4"`` (None stays None)."""
    return None if version is None else ".".join(str(version).split(".")[:2])


def identity(record: Mapping[str, Any]) -> tuple[Any, ...]:
    """What must agree for two records to be paired or ranked together.

    ``(suite version, suite SHA-256, package version, numpy and pymunk major.minor, the
    split entropy's SHA-256)``: a change to any can change the episodes or their numbers.
    Other versions (Python, gymnasium) are recorded, not identity.
    """
    v = record.get("versions", {})
    return (
        record.get("suite_version"),
        record.get("suite_sha256"),
        v.get("package"),
        _minor(v.get("numpy")),
        _minor(v.get("pymunk")),
        record.get("seeds", {}).get("entropy_sha256"),
    )


def identity_label(ident: tuple[Any, ...]) -> str:
    """A short human-readable form of :func:`identity` for the board."""
    version, sha, package, numpy, pymunk, entropy = ident
    return (
        f"v{version}, suite {str(sha)[:8]}, package {package}, numpy {numpy}, pymunk {pymunk}, "
        f"entropy {str(entropy)[:8]}"
    )


def record_key(record: Mapping[str, Any]) -> tuple[str, str, str, int]:
    """``(suite, method label, split, episode index)``: the unit of de-duplication."""
    return (
        record["suite"],
        record["method"]["label"],
        record["split"],
        int(record["episode"]["index"]),
    )


def records_path(out_dir: str | os.PathLike[str], suite: str, split: str) -> Path:
    """``OUT_DIR/SUITE-SPLIT.jsonl`` (a ``--quick`` run writes the same file: its episodes are
    a subset of the full run's)."""
    return Path(out_dir) / f"{suite}-{split}.jsonl"


class RecordWriter:
    """Append records atomically to a JSON-lines file.

    Each record is serialised to one complete line and written with a single ``write()``
    on an ``O_APPEND`` descriptor, then ``fsync``-ed, so a killed run leaves at most one
    truncated last line. Opening a file whose last line is incomplete cuts it off (with a
    warning) before anything is appended.

    Parameters
    ----------
    path : path-like
        The ``.jsonl`` file (created with its parent directories).
    fsync : bool
        ``fsync`` after each line (default True; False only for tests and scratch runs).
    """

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        self.repaired = _repair_tail(self.path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, record: Mapping[str, Any]) -> None:
        """Write one record as one line."""
        if self._fd is None:
            raise ValueError(f"RecordWriter for {self.path} is closed")
        data = (dumps_record(record) + "\n").encode("utf-8")
        n = os.write(self._fd, data)
        while n < len(data):  # only on exotic file systems; regular files write in full
            n += os.write(self._fd, data[n:])
        if self._fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _repair_tail(path: Path) -> bool:
    """Cut an incomplete last line off ``path``; return whether anything was cut."""
    if not path.exists():
        return False
    size = path.stat().st_size
    if size == 0:
        return False
    with open(path, "rb+") as fh:
        fh.seek(size - 1)
        if fh.read(1) == b"\n":
            return False
        # find the last newline
        pos = size
        chunk = 1 << 16
        cut = 0
        while pos > 0:
            start = max(0, pos - chunk)
            fh.seek(start)
            buf = fh.read(pos - start)
            i = buf.rfind(b"\n")
            if i >= 0:
                cut = start + i + 1
                break
            pos = start
        fh.truncate(cut)
        fh.flush()
        os.fsync(fh.fileno())
    warnings.warn(
        f"{path}: removed an incomplete last line ({size - cut} bytes) left by an interrupted "
        "run; that episode will be run again",
        RuntimeWarning,
        stacklevel=3,
    )
    return True


@dataclass
class ReadResult:
    """Records read from one or more files.

    Attributes
    ----------
    records : list of dict
        Valid records in file order.
    truncated : list of str
        ``"path:line"`` of each skipped incomplete last line.
    """

    records: list[dict[str, Any]]
    truncated: list[str]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.records)

    def __len__(self) -> int:
        return len(self.records)


#: The keys of a record and the JSON types their values must have (schema 1).
_RECORD_TYPES: dict[str, tuple[type, ...]] = {
    "suite": (str,),
    "suite_version": (int,),
    "split": (str,),
    "method": (dict,),
    "episode": (dict,),
    "seeds": (dict,),
    "metrics": (dict,),
    "versions": (dict,),
    "wall_time": (int, float),
    "status": (str,),
    "message": (str, type(None)),
}


def record_problem(rec: Any) -> str | None:
    """What makes ``rec`` not a readable record of this package's schema, or None.

    Checks the ``schema`` version, every top-level key and its JSON type, the method's
    ``label`` and the episode's ``index`` (the de-duplication key) and the status.
    """
    if not isinstance(rec, dict) or "schema" not in rec:
        return "not a result record (no 'schema' key)"
    schema = rec["schema"]
    if not isinstance(schema, int) or isinstance(schema, bool) or schema < 1:
        return f"'schema' must be an int >= 1, got {schema!r}"
    if schema > SCHEMA_VERSION:
        return (
            f"record schema {schema} is newer than this package's {SCHEMA_VERSION}; upgrade "
            "parts-rearrange to read it"
        )
    missing = [k for k in _RECORD_TYPES if k not in rec]
    if missing:
        return f"record of schema {schema} lacks the key(s) {missing}"
    for key, types in _RECORD_TYPES.items():
        value = rec[key]
        if not isinstance(value, types) or isinstance(value, bool):
            want = " or ".join(t.__name__ for t in types)
            return f"'{key}' must be {want}, got {type(value).__name__} {value!r:.60}"
    if not isinstance(rec["method"].get("label"), str):
        return "'method' has no string 'label'"
    index = rec["episode"].get("index")
    if not isinstance(index, int) or isinstance(index, bool):
        return f"'episode' needs an int 'index', got {index!r}"
    if rec["status"] not in STATUSES:
        return f"'status' must be one of {STATUSES}, got {rec['status']!r}"
    return None


def read_records(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> ReadResult:
    """Read JSON-lines record files (a directory means every ``*.jsonl`` in it).

    A last line without its newline that does not parse (a killed writer) is skipped and
    reported in ``truncated``; any other unparsable line, a record of a newer schema or one
    that :func:`record_problem` rejects (a missing key, a value of the wrong type) raises
    ``ValueError`` naming the file, the line and the problem.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files: list[Path] = []
    for p in paths:
        q = Path(p)
        files.extend(sorted(q.glob("*.jsonl")) if q.is_dir() else [q])
    records: list[dict[str, Any]] = []
    truncated: list[str] = []
    for f in files:
        data = f.read_bytes()
        lines = data.split(b"\n")
        complete = data.endswith(b"\n") or not data
        for n, raw in enumerate(lines, start=1):
            if not raw.strip():
                continue
            last = n == len(lines)
            try:
                rec = json.loads(raw)
            except json.JSONDecodeError as exc:
                if last and not complete:
                    truncated.append(f"{f}:{n}")
                    continue
                raise ValueError(f"{f}:{n}: not a JSON record ({exc})") from exc
            if not isinstance(rec, dict) or "schema" not in rec:
                raise ValueError(f"{f}:{n}: not a result record (no 'schema' key)")
            problem = record_problem(rec)
            if problem is not None:
                raise ValueError(f"{f}:{n}: {problem}")
            records.append(rec)
    return ReadResult(records, truncated)


def latest_records(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One record per :func:`record_key` and :func:`identity`, the last one written winning
    (retried errors). A record of another identity (suite file, versions, entropy) never
    replaces one of this identity: both are kept, and the board keeps them apart."""
    out: dict[tuple[Any, ...], dict[str, Any]] = {}
    for rec in records:
        out[(*record_key(rec), *identity(rec))] = dict(rec)
    return list(out.values())


def done_keys(
    records: Iterable[Mapping[str, Any]], *, retry_errors: bool = False
) -> set[tuple[str, str, int]]:
    """Keys ``(method label, split, episode index)`` a resumed run skips.

    Give it the records of one suite (one records file). ``ok`` records always count;
    ``error`` and ``timeout`` records count unless ``retry_errors`` (then the latest record
    of the key decides).
    """
    done: set[tuple[str, str, int]] = set()
    for rec in latest_records(records):
        if rec["status"] == "ok" or not retry_errors:
            _, label, split, index = record_key(rec)
            done.add((label, split, index))
    return done
