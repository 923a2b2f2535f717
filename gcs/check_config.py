"""``tagnav check-config [FILE]``: validate a service config without starting anything: the
schema (gcs/config.py, gcs/config_schema.py), then what the service builds before it opens a socket (the cameras'
calibrations, the tag map, the detector backend, the core and the audit: gcs/assembly.py).
"""
from __future__ import annotations

import sys

from gcs.config import DEFAULT_CONFIG, ConfigError, load_config


def configure(parser) -> None:
    parser.add_argument("file", nargs="?", default=None, help="config file (default: configs/default.toml)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="config file, as `tagnav run --config` takes it (the same as the positional file)")


def run(args) -> int:
    file, flag = args.file, getattr(args, "config", None)
    if file and flag and file != flag:
        print(f"tagnav: error: check-config: two config files given ({file} and --config {flag}); give one",
              file=sys.stderr)
        return 2
    try:
        cfg = load_config(flag or file or str(DEFAULT_CONFIG))
    except ConfigError as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    try:  # deeper checks: the calibration and the tag map load, the service's parts build
        from estimator.tagfamily import check_backend
        from estimator.tagmap import load_tagmap
        from gcs.assembly import build_audit, build_core, core_values, load_cameras

        many = len(cfg.cameras) > 1
        cameras = load_cameras(cfg)     # as the service loads them, with the same errors
        cam = cameras[0][1]             # the first camera's, for the summary line
        try:
            tags = load_tagmap(cfg.resolve(cfg.map.file), family=cfg.map.family or None, bundle=cfg.map.bundle or None)
        except ValueError as exc:
            raise ValueError(f"{cfg.path}: map.file: {exc}") from None
        try:
            check_backend(tags.family, cfg.detector.backend)
        except ValueError as exc:
            raise ValueError(f"{cfg.path}: detector.backend: {exc} (map {cfg.map.file})") from None
        # What `run` builds before it opens any socket (filter, detector, audit), by the same
        # code (gcs/assembly.py); no recording file is opened.
        build_audit(cfg, build_core(core_values(cfg), cameras, tags, wait_for_link=True))
    except (ValueError, OSError, ImportError) as exc:
        print(f"tagnav: error: {exc}", file=sys.stderr)
        return 2
    print(f"{cfg.path}: ok")
    for w in tags.warnings:
        print(f"warning: {cfg.map.file}: {w}", file=sys.stderr)
    size = f"{cam.width}x{cam.height}" if cam.size_known else "size from the stream"
    print(f"  camera {size} fx={cam.K[0, 0]:.1f}, map {len(tags)} tags ({tags.family}), "
          f"filter {cfg.filter.mode}, video {cfg.video.source}, mavlink {cfg.mavlink.url}")
    if many:
        print("  cameras: " + ", ".join(f"{e.name} ({e.video.source})" for e in cfg.cameras))
    return 0
