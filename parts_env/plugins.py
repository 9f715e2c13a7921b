"""Load user code named by a string: ``"package.module:attr"`` or ``"path/to/file.py:attr"``.

One loader for every plug-in point (estimators, policies, episode functions), so that a file
is imported once per process under one stable module name (derived from its absolute path)
and every worker process imports it the same way.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

__all__ = ["is_path_spec", "load_object"]


def is_path_spec(module_part: str) -> bool:
    return module_part.endswith(".py") or "/" in module_part or "\\" in module_part


def load_object(spec: str) -> Any:
    """Import ``"package.module:attr"`` or ``"path/to/file.py:attr"`` (``attr`` may be dotted).

    A file is imported once per process under a stable module name derived from its
    absolute path, so every worker imports it the same way.

    Raises
    ------
    ValueError
        A malformed spec, a missing file or module, or a missing attribute (with a
        did-you-mean hint).

    Examples
    --------
    >>> load_object("parts_env.geometry:wrap_angle").__name__
    'wrap_angle'
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(
            f"object spec must be 'package.module:Name' or 'path/to/file.py:Name', got {spec!r}"
        )
    module_name, _, attr = spec.rpartition(":")
    if not module_name or not attr:
        raise ValueError(
            f"object spec must be 'package.module:Name' or 'path/to/file.py:Name', got {spec!r}"
        )
    if is_path_spec(module_name):
        path = Path(module_name).expanduser().resolve()
        if not path.is_file():
            raise ValueError(f"file {str(path)!r} (from spec {spec!r}) does not exist")
        mod_name = "_parts_bench_file_" + hashlib.sha1(str(path).encode()).hexdigest()[:16]
        module = sys.modules.get(mod_name)
        if module is None:
            ispec = importlib.util.spec_from_file_location(mod_name, path)
            if ispec is None or ispec.loader is None:
                raise ValueError(f"cannot load {str(path)!r} as a Python module")
            module = importlib.util.module_from_spec(ispec)
            sys.modules[mod_name] = module
            try:
                ispec.loader.exec_module(module)
            except BaseException:
                del sys.modules[mod_name]
                raise
    else:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ValueError(
                f"cannot import module {module_name!r} of spec {spec!r}: {exc}"
            ) from exc
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            names = [n for n in dir(obj) if not n.startswith("_")]
            hint = difflib.get_close_matches(part, names, n=3)
            extra = f"; did you mean {hint}?" if hint else ""
            raise ValueError(f"{module_name!r} has no attribute {attr!r}{extra}") from None
    return obj
