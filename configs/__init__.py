"""The shipped configuration files, installed as the package ``tagnav_configs``.

This folder is the package's source (pyproject.toml maps it): the service defaults
(``default.toml``), the Bebop 2 calibration (``cameras/``), the lab tag map (``maps/``), the
fake vehicle's scenarios (``scenarios/``) and the systemd unit example. Code finds them
through the installed package, so a wheel works from any folder; an editable install maps
the package onto this folder.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def shipped_dir() -> Path:
    """The folder holding the shipped files (a real folder: the package is never zipped)."""
    return Path(str(files(__name__)))


def shipped(*parts: str) -> Path:
    """A shipped file, e.g. ``shipped("cameras", "bebop2.yaml")`` (it may not exist)."""
    return shipped_dir().joinpath(*parts)
