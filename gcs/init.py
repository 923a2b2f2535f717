"""``tagnav init DIR``: a site folder to start from.

Writes ``site.toml`` (the shipped defaults), ``camera.yaml`` (the shipped Bebop 2
calibration) and ``map.toml`` (the shipped lab map) into DIR. The config names the other two
by relative paths, which resolve against the config's folder, so the folder validates where
it is and wherever it is copied. Each file is then replaced by the site's own: the drone's
video and telemetry in ``site.toml``, its camera's calibration, the surveyed tags.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path

CONFIG, CAMERA, MAP = "site.toml", "camera.yaml", "map.toml"

HEADER = f"""\
# TagNav site configuration, written by `tagnav init` (every key: docs/configuration.md).
# For a site, set video.source (the drone's H.264 stream) and mavlink.url (its telemetry),
# replace {CAMERA} with your camera's calibration and {MAP} with your surveyed tags
# (both resolve against this file's folder), then: tagnav check-config {CONFIG}
# As written, it flies against the fake vehicle: tagnav fake-vehicle --scenario sls
"""


def site_files() -> dict[str, str]:
    """File name -> text of the three files ``init`` writes."""
    from tagnav_configs import shipped

    default = shipped("default.toml").read_text(encoding="utf-8")
    body = default.split("\n\n", 1)[1]            # the shipped file's own header comment left out
    for key, old, new in (("calibration", "cameras/bebop2.yaml", CAMERA), ("file", "maps/lab3.toml", MAP)):
        line = f'{key} = "{old}"'
        if line not in body:                      # the shipped default changed: keep the two in step
            raise RuntimeError(f"{shipped('default.toml')}: no line {line!r} to point at {new}")
        body = body.replace(line, f'{key} = "{new}"')
    return {CONFIG: HEADER + "\n" + body,
            CAMERA: shipped("cameras", "bebop2.yaml").read_text(encoding="utf-8"),
            MAP: shipped("maps", "lab3.toml").read_text(encoding="utf-8")}


def write_site(folder: str | Path, force: bool = False) -> list[Path]:
    """Write the site files into ``folder`` (created if missing); existing files are kept
    (FileExistsError) unless ``force``. Returns the paths written."""
    folder = Path(folder).expanduser()
    files = site_files()
    paths = [folder / name for name in files]
    for p in paths:
        if p.is_symlink():   # exists() is False for a dangling one, and a write would follow it
            raise FileExistsError(f"{p}: is a symbolic link (to {os.readlink(p)!r}); expected a folder without "
                                  f"{', '.join(files)}, or a regular file there with --force")
        if not force and p.exists():
            raise FileExistsError(f"{p}: exists; expected a folder without {', '.join(files)} (or --force)")
    folder.mkdir(parents=True, exist_ok=True)
    for p, text in zip(paths, files.values()):
        _write_new(p, text, force)
    return paths


def _write_new(path: Path, text: str, force: bool) -> None:
    """Write ``path`` without following a symbolic link put there since the check (O_NOFOLLOW),
    and without --force only as a new file (O_EXCL)."""
    flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise FileExistsError(f"{path}: exists; expected a folder without it (or --force)") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise FileExistsError(f"{path}: is a symbolic link; expected a regular file or none") from None
        raise
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def configure(parser) -> None:
    parser.add_argument("folder", metavar="DIR", help=f"folder to write {CONFIG}, {CAMERA} and {MAP} into (created if missing)")
    parser.add_argument("--force", action="store_true", help="overwrite those files if they exist")


def run(args) -> int:
    from gcs.cli import EXIT_USAGE, describe_os_error, error
    from gcs.config import ConfigError, load_config

    try:
        paths = write_site(args.folder, force=args.force)
    except FileExistsError as exc:
        return error(str(exc), EXIT_USAGE)
    except OSError as exc:
        return error(describe_os_error(exc, args.folder), EXIT_USAGE)
    config = paths[0]
    try:
        load_config(config)
    except ConfigError as exc:  # pragma: no cover - the shipped files validate (tests/test_cli.py)
        return error(str(exc), EXIT_USAGE)
    for p in paths:
        print(f"wrote {p}")
    print(f"\nnext: edit {config} for your site, replace {paths[1].name} and {paths[2].name} with your own, then\n"
          f"  tagnav check-config {config}\n  tagnav run --config {config}")
    return 0
