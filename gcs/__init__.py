"""TagNav ground-station service: configuration, assembly, the live service, recordings and the ``tagnav`` CLI."""
from __future__ import annotations


def __getattr__(name: str) -> str:
    # read on first use: importlib.metadata is a good part of a start's imports, and
    # ``tagnav run`` (a restart in flight waits on it) never asks for the version
    if name != "__version__":
        raise AttributeError(f"module 'gcs' has no attribute {name!r}")
    try:
        from importlib.metadata import version as _version

        value = _version("tagnav")
    except Exception:  # pragma: no cover - running from a source tree without install
        value = "0.0.0+unknown"
    globals()["__version__"] = value
    return value
