"""Models trained with rl-zoo3: their sidecar, built from the zoo's run folder.

``python -m rl_zoo3.train --algo ppo --env PartsRearrange-v2 ...`` saves a run folder
``logs/ALGO/ENV_N/``::

    ENV.zip                   the model (best_model.zip, rl_model_*_steps.zip: others)
    ENV/config.yml            the hyperparameters, env_wrapper and normalize among them
    ENV/args.yml              the command line: algo, env id, env_kwargs, seed, ...
    ENV/vecnormalize.pkl      VecNormalize statistics (only with normalize)

There is no sidecar, so :func:`zoo_metadata` builds the one
:func:`baselines.rl.policy.load_policy` needs from ``config.yml`` and ``args.yml``: the
algorithm (``ppo``, ``sac``, ``ppo_lstm`` = ``recurrentppo``), the env kwargs, and from the
``env_wrapper`` stack the estimator (:class:`~estimators.wrapper.EstimatorWrapper`), the
shaping (:class:`~baselines.rl.features.ShapingWrapper`), the curriculum
(:class:`~baselines.rl.curriculum.PrePlacedCurriculum`) and the feature scaling
(:class:`~baselines.rl.features.FeatureWrapper`, which must be last: the policy's input is
:func:`~baselines.rl.features.features`). A stack that changes the observation in any
other way, ``frame_stack`` and ``vec_env_wrapper`` are refused, naming the entry.
:func:`write_sidecar` (``parts-bench zoo-sidecar RUN``) saves that metadata as
``ENV.json`` beside the model, so the model loads without its run folder.

Examples
--------
>>> from baselines.rl.policy import load_policy                     # doctest: +SKIP
>>> pol = load_policy("logs/ppo/PartsRearrange-v2_1")               # doctest: +SKIP
>>> pol.label, pol.metadata["source"]                               # doctest: +SKIP
('ppo(opt-pf, control-input, n_particles=100)', 'rl-zoo3')
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ZOO_ALGOS",
    "ZooRun",
    "add_zoo_parser",
    "find_zoo_run",
    "load_zoo_yaml",
    "write_sidecar",
    "zoo_metadata",
]

#: rl-zoo3's algorithm names -> the project's (:data:`baselines.rl.train.ALGOS`).
ZOO_ALGOS: dict[str, str] = {"ppo": "ppo", "sac": "sac", "ppo_lstm": "recurrentppo"}
_ENV_IDS = ("PartsRearrange-v2", "parts_env:PartsRearrange-v2")
#: The wrappers a zoo stack may hold, in the order they must come (each at most once).
_STACK = (
    "baselines.rl.curriculum.PrePlacedCurriculum",
    "estimators.wrapper.EstimatorWrapper",
    "baselines.rl.features.ShapingWrapper",
    "baselines.rl.features.FeatureWrapper",
)


@dataclass(frozen=True)
class ZooRun:
    """A model file and the zoo's parameter folder of its run.

    Attributes
    ----------
    model : Path
        The ``.zip`` (``RUN/ENV.zip``, or another model of the run such as
        ``RUN/best_model.zip``).
    params : Path
        ``RUN/ENV``: ``config.yml``, ``args.yml`` and, with ``normalize``,
        ``vecnormalize.pkl``.
    """

    model: Path
    params: Path


def find_zoo_run(path: str | os.PathLike[str]) -> ZooRun | None:
    """The zoo run of ``path`` (a run folder, or a ``.zip`` in one, ``.zip`` optional).

    Returns None when ``path`` is not in a zoo run folder (no ``*/args.yml`` and
    ``*/config.yml`` beside the model).

    Raises
    ------
    ValueError
        A run folder without its ``ENV.zip``, or with several parameter folders.
    """
    p = Path(path)
    if p.is_dir():
        run, model = p, None
    else:
        model = p if p.suffix == ".zip" or p.is_file() else p.with_name(p.name + ".zip")
        run = model.parent
    if not run.is_dir():
        return None
    params = sorted(
        d for d in run.iterdir() if (d / "args.yml").is_file() and (d / "config.yml").is_file()
    )
    if not params:
        return None
    if len(params) > 1:
        raise ValueError(
            f"{str(run)!r} holds {len(params)} rl-zoo3 parameter folders "
            f"({', '.join(d.name for d in params)}), expected one (the zoo writes RUN/ENV/)"
        )
    model = model if model is not None else run / f"{params[0].name}.zip"
    if not model.is_file():
        held = sorted(z.name for z in run.glob("*.zip"))
        raise ValueError(
            f"the rl-zoo3 run {str(run)!r} has no model {model.name!r} (it holds "
            f"{held or 'no .zip'}); pass one of its models (e.g. best_model.zip)"
        )
    return ZooRun(model=model, params=params[0])


def load_zoo_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a zoo ``config.yml`` / ``args.yml`` (YAML dumps of an ``OrderedDict``).

    A safe loader that knows only the zoo's two Python tags (``OrderedDict``, ``tuple``);
    anything else is an error, not code to run.
    """
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    def _ordered(loader: yaml.SafeLoader, node: yaml.Node) -> dict[Any, Any]:
        if not isinstance(node, yaml.SequenceNode) or len(node.value) != 1:
            raise yaml.constructor.ConstructorError(
                None, None, "expected OrderedDict([[key, value], ...])", node.start_mark
            )
        return {k: v for k, v in loader.construct_sequence(node.value[0], deep=True)}

    def _tuple(loader: yaml.SafeLoader, node: yaml.Node) -> tuple[Any, ...]:
        assert isinstance(node, yaml.SequenceNode)
        return tuple(loader.construct_sequence(node, deep=True))

    _Loader.add_constructor(
        "tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered
    )
    _Loader.add_constructor("tag:yaml.org,2002:python/tuple", _tuple)
    try:
        data = yaml.load(Path(path).read_text(), Loader=_Loader)
    except yaml.YAMLError as exc:
        raise ValueError(f"{str(path)!r} is not an rl-zoo3 YAML file: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r}: expected a mapping, got {type(data).__name__}")
    return data


def _wrapper_stack(entries: Any, where: str) -> list[tuple[str, dict[str, Any]]]:
    """``env_wrapper`` as ``[(canonical class path, kwargs), ...]`` in the zoo's order."""
    if entries is None:
        entries = []
    if not isinstance(entries, list):
        entries = [entries]
    known = {_resolve(name): name for name in _STACK}
    out: list[tuple[str, dict[str, Any]]] = []
    for item in entries:
        if isinstance(item, dict) and len(item) == 1:
            ((name, kwargs),) = item.items()
        elif isinstance(item, str):
            name, kwargs = item, {}
        else:
            raise ValueError(f"{where}: env_wrapper entry {item!r} is not NAME or {{NAME: kwargs}}")
        cls = _resolve(str(name))
        if cls not in known:
            raise ValueError(
                f"{where}: env_wrapper {name!r} is not one of {', '.join(_STACK)}; the "
                "policy adapter rebuilds the observation from those only. Write the sidecar "
                "by hand (docs/RL.md, 'Outputs') if the wrapper leaves the observation as is"
            )
        out.append((known[cls], dict(kwargs or {})))
    names = [n for n, _ in out]
    ordered = [n for n in _STACK if n in names]
    if names != ordered or not names or names[-1] != _STACK[-1]:
        raise ValueError(
            f"{where}: env_wrapper is {names}, expected an ordered subset of {list(_STACK)} "
            f"ending with {_STACK[-1]} (the policy's input is its features)"
        )
    return out


def _resolve(name: str) -> Any:
    """The class that ``module.Class`` names (as the zoo imports it), or ``name`` itself."""
    module, _, attr = name.rpartition(".")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError):
        return name


def _wrapper_settings(stack: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """The sidecar's estimator, shaping, curriculum and reward-scale entries."""
    from baselines.rl.train import _explicit_estimator_kwargs

    kw = {name.rpartition(".")[2]: kwargs for name, kwargs in stack}
    est = kw.get("EstimatorWrapper")
    estimator = "raw" if est is None else str(est.get("estimator", "opt-pf"))
    est_kwargs = _explicit_estimator_kwargs(estimator, (est or {}).get("estimator_kwargs"))
    shaping = kw.get("ShapingWrapper")
    return {
        "estimator": estimator,
        "estimator_kwargs": est_kwargs,
        "reward_scale": float(kw["FeatureWrapper"].get("reward_scale", 1.0)),
        "shaping": "none" if shaping is None else "potential",
        "shaping_kwargs": dict(shaping or {}),
        "preplaced": float(kw["PrePlacedCurriculum"].get("prob", 0.5))
        if "PrePlacedCurriculum" in kw
        else 0.0,
    }


def _normalize_file(run: ZooRun, config: dict[str, Any]) -> str | None:
    """``vecnormalize.pkl`` relative to the model's folder, when ``normalize`` is on."""
    if not config.get("normalize"):
        return None
    pkl = run.params / "vecnormalize.pkl"
    if not pkl.is_file():
        raise ValueError(
            f"{str(run.params / 'config.yml')!r} has normalize={config['normalize']!r} but "
            f"{str(pkl)!r} is missing; the policy needs the VecNormalize statistics the zoo "
            "saves there at the end of training"
        )
    return Path(os.path.relpath(pkl, run.model.parent)).as_posix()


def _model_steps(model: Path) -> int | None:
    """``num_timesteps`` from the model's ``data`` entry (None if unreadable)."""
    try:
        with zipfile.ZipFile(model) as zf:
            return int(json.loads(zf.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile):
        return None


def _check_run(config: dict[str, Any], args: dict[str, Any], where: str) -> str:
    """The project's algorithm name for the run (refusing what the adapter cannot feed)."""
    algo = args.get("algo")
    if algo not in ZOO_ALGOS:
        raise ValueError(
            f"{where}: algo must be one of {', '.join(ZOO_ALGOS)} (ppo_lstm = RecurrentPPO), "
            f"got {algo!r}"
        )
    if args.get("env") not in _ENV_IDS:
        raise ValueError(
            f"{where}: env must be 'PartsRearrange-v2' (the benchmark's env), got "
            f"{args.get('env')!r}"
        )
    for key in ("frame_stack", "vec_env_wrapper"):
        if config.get(key):
            raise ValueError(
                f"{where}: {key}={config[key]!r} changes the observation the policy saw, "
                "which the policy adapter does not rebuild; train without it"
            )
    return ZOO_ALGOS[str(algo)]


def zoo_metadata(path: str | os.PathLike[str] | ZooRun) -> dict[str, Any]:
    """The sidecar of a zoo-trained model, from its run's ``config.yml`` and ``args.yml``.

    Parameters
    ----------
    path : path-like or ZooRun
        The run folder ``logs/ALGO/ENV_N``, a ``.zip`` in it, or :func:`find_zoo_run`'s
        result.

    Returns
    -------
    dict
        The keys of :func:`baselines.rl.train.train`'s sidecar that
        :func:`~baselines.rl.policy.load_policy` reads (``algo``, ``label``, ``estimator``,
        ``estimator_kwargs``, ``env_kwargs``, ...), plus ``source: "rl-zoo3"``, ``zoo_run``
        (the parameter files) and ``vecnormalize`` (the statistics file relative to the
        model's folder, or None). Paths are relative to the model's folder.

    Raises
    ------
    ValueError
        Not a zoo run, or a run the adapter cannot feed (another env, algorithm or
        wrapper); the message names the file and the entry.
    """
    from baselines.rl.train import model_label

    run = path if isinstance(path, ZooRun) else _require_run(path)
    config = load_zoo_yaml(run.params / "config.yml")
    args = load_zoo_yaml(run.params / "args.yml")
    where = str(run.params / "config.yml")
    algo = _check_run(config, args, str(run.params / "args.yml"))
    settings = _wrapper_settings(_wrapper_stack(config.get("env_wrapper"), where))
    env_kwargs = dict(args.get("env_kwargs") or config.get("env_kwargs") or {})
    max_steps = env_kwargs.pop("max_episode_steps", None)
    env_kwargs.setdefault("n_parts", _default_n_parts())
    n_timesteps = int(args.get("n_timesteps") or -1)  # -n N, or -1: the config's
    if n_timesteps <= 0:
        n_timesteps = int(config.get("n_timesteps", 0))
    skip = {"env_wrapper", "env_kwargs", "n_timesteps", "n_envs", "normalize"}
    rel = Path(os.path.relpath(run.params, run.model.parent)).as_posix()
    return {
        "format": 1,
        "source": "rl-zoo3",
        "algo": algo,
        "her": config.get("replay_buffer_class") == "HerReplayBuffer",
        "label": model_label(algo, settings["estimator"], settings["estimator_kwargs"]),
        **settings,
        "env_id": "PartsRearrange-v2",
        "env_kwargs": env_kwargs,
        "max_episode_steps": max_steps,
        "features": "baselines.rl.features:features",
        "seed": args.get("seed"),
        "steps": _model_steps(run.model),
        "steps_requested": n_timesteps,
        "n_envs": int(config.get("n_envs", 1)),
        "vec_env": args.get("vec_env"),
        "hyperparams": {k: v for k, v in config.items() if k not in skip},
        "normalize": config.get("normalize", False),
        "vecnormalize": _normalize_file(run, config),
        "zoo_run": {"config": f"{rel}/config.yml", "args": f"{rel}/args.yml"},
    }


def _require_run(path: str | os.PathLike[str]) -> ZooRun:
    run = find_zoo_run(path)
    if run is None:
        raise ValueError(
            f"{str(path)!r} is not in an rl-zoo3 run folder (RUN/ENV/config.yml and "
            "RUN/ENV/args.yml beside RUN/ENV.zip)"
        )
    return run


def _default_n_parts() -> int:
    """``PartsRearrangeEnv``'s default ``n_parts`` (what ``gym.make`` without it builds)."""
    from parts_env.env import PartsRearrangeEnv

    return int(inspect.signature(PartsRearrangeEnv).parameters["n_parts"].default)


def write_sidecar(path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Save :func:`zoo_metadata` as ``ENV.json`` beside the zoo's model; returns its path.

    With the sidecar the model loads on its own (copy ``vecnormalize.pkl`` along when the
    run used ``normalize``: the sidecar names it relative to the model).

    Raises
    ------
    ValueError
        Not a zoo run (see :func:`zoo_metadata`), or the sidecar exists and not ``force``.
    """
    run = _require_run(path)
    meta = zoo_metadata(run)
    side = run.model.with_suffix(".json")
    if side.exists() and not force:
        raise ValueError(f"{str(side)!r} exists; pass --force (force=True) to replace it")
    side.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
    return side


def add_zoo_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``zoo-sidecar`` to a ``parts-bench`` subparsers object."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "zoo-sidecar",
        help="write the sidecar of an rl-zoo3 model from its run folder",
        description="Build the metadata sidecar of a model trained with rl-zoo3 from the "
        "zoo's RUN/ENV/config.yml and args.yml and save it as RUN/ENV.json (--policy "
        "RUN/ENV.zip reads the run folder itself; the sidecar lets the model travel alone).",
    )
    p.add_argument("path", help="the zoo's run folder (logs/ppo/PartsRearrange-v2_1) or a .zip")
    p.add_argument("--force", action="store_true", help="replace an existing sidecar")
    p.set_defaults(func=_cmd_zoo_sidecar)
    return p


def _cmd_zoo_sidecar(args: argparse.Namespace) -> int:
    side = write_sidecar(args.path, force=args.force)
    meta = json.loads(side.read_text())
    print(json.dumps({"sidecar": str(side), "label": meta["label"], "algo": meta["algo"]}))
    return 0
