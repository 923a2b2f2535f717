"""One vehicle's estimation parts built from a config, by the one code that the live service,
``tagnav check-config`` and ``tagnav replay`` share: the cameras, the tag map, the core (its
filter and detector), and the recorder a file name asks for.

A live config (:class:`gcs.config.Config`) names files; a recording carries their texts, so
the replay hands :func:`build_core` the camera and map it parsed from memory.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from estimator.camera import Camera, load_camera
from estimator.core import EstimatorCore
from estimator.detect import Detector
from estimator.frames import camera_mount, ned_from_config
from estimator.tagmap import load_tagmap
from gcs.mcap_record import McapRecorder
from gcs.record import Recorder
from gcs.config import RECORD_FORMATS, Config
from gcs.recording import RecordError

log = logging.getLogger("tagnav.service")


def load_cameras(cfg: Config) -> list[tuple[str, Camera, np.ndarray]]:
    """(name, Camera, T_cv) of each of the config's cameras. An error names the config file and
    the key: ``site.toml: camera.calibration: ...`` (``camera[i].calibration`` with several)."""
    many = len(cfg.cameras) > 1
    cameras = []
    for i, e in enumerate(cfg.cameras):
        try:
            cam = load_camera(cfg.resolve(e.calibration), name=e.calibration_name or None)
        except ValueError as exc:
            where = f"{cfg.path}: " if cfg.path else ""
            raise ValueError(f"{where}camera{f'[{i}]' if many else ''}.calibration: {exc}") from None
        cameras.append((e.name, cam, camera_mount(e.position, e.rpy_deg)))
    return cameras


def load_map(cfg):
    """The config's tag map (its warnings logged)."""
    tagmap = load_tagmap(cfg.resolve(cfg.map.file), family=cfg.map.family or None, bundle=cfg.map.bundle or None)
    for warning in tagmap.warnings:
        log.warning("map %s: %s", cfg.map.file, warning)
    return tagmap


CORE_SECTIONS = ("filter", "detector", "camera", "map")


def core_values(cfg) -> dict:
    """The sections of a :class:`gcs.config.Config` that :func:`build_core` reads, as values
    (``camera``: the first camera's)."""
    return {section: dict(vars(getattr(cfg, section))) for section in CORE_SECTIONS}


def build_core(values: dict, cameras, tagmap, mode: str | None = None, wait_for_link: bool = False) -> EstimatorCore:
    """The estimation core of a validated config's ``values`` (:func:`core_values` of a live
    config, or a recording's meta config) for ``cameras`` ((name, Camera, T_cv), the first is the main one)
    and ``tagmap``. ``mode``: another filter than the config's; ``wait_for_link``: the live
    service's core, which waits for the autopilot's clock."""
    fcfg = dict(values["filter"])
    if mode:
        fcfg["mode"] = mode
    d, c = values["detector"], values["camera"]
    (name, camera, T_cv), *extra = cameras
    detector = Detector(family=tagmap.family, backend=d["backend"], refine=d["refine"])
    return EstimatorCore(camera, tagmap, T_cv, ned_from_config(values["map"]), fcfg, detector,
                         roi_tracking=d["roi_tracking"], full_frame_every=d["full_frame_every"],
                         direct_tracking=d["direct_tracking"], mount_sigma=(c["mount_sigma_m"], c["mount_sigma_deg"]),
                         extra_cameras=extra, camera_name=name, wait_for_link=wait_for_link)


def build_audit(cfg, core: EstimatorCore):
    """The live tag audit of ``cfg.audit`` on ``core``'s camera and map, or None: off, or
    several cameras (its smoother models one camera between consecutive frames)."""
    if not cfg.audit.enabled or len(core.channels) > 1:
        return None
    from estimator.smoother import OnlineAudit, with_tolerance

    a = cfg.audit
    audit_map = with_tolerance(core.tagmap, a.tolerance_m, a.tolerance_deg)
    return OnlineAudit(core.camera, audit_map, core.T_cv, core.Sigma_w, cfg.filter.sigma_px,
                       level=a.level, window_s=a.window_s, every_s=a.every_s,
                       min_frames=max(10, round(6.0 * a.rate_hz)))   # about 5 s of frames


def open_recorder(path, cfg, video: str = "png"):
    """A recorder for ``path``, its format chosen by the extension: ``.mcap`` (gcs/mcap_record.py;
    ``video="h264"`` when the video source hands over its access units) or ``.tnrec`` (gcs/record.py)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".mcap":
        return McapRecorder(path, cfg, video=video)
    if suffix == ".tnrec":
        return Recorder(path, cfg)
    raise RecordError(f"service.record = {str(path)!r}: unknown recording format {suffix!r}; "
                      f"expected a file ending in {' or '.join(RECORD_FORMATS)}")
