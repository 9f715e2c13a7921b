"""Provenance of a result: the versions of the package, its key dependencies and the
environment id whose dynamics ran (every record and trained model carries them)."""

from __future__ import annotations

import platform

__all__ = ["versions"]


def versions() -> dict[str, str | None]:
    """Versions of the package and its key dependencies (``None`` if not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for key, dist in (
        ("package", "parts-rearrange"),
        ("numpy", "numpy"),
        ("gymnasium", "gymnasium"),
        ("pymunk", "pymunk"),
    ):
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    out["python"] = platform.python_version()
    # the dynamics the suites run (PartsRearrangeEnv's defaults are the current id's)
    from parts_env import ENV_ID

    out["env"] = ENV_ID
    return out
