"""TagNav ground-station service: configuration, assembly, the live service, recordings and the ``tagnav`` CLI."""
try:
    from importlib.metadata import version as _version

    __version__ = _version("tagnav")
except Exception:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"
