"""What a fake vehicle flight is set to: :class:`VehicleOptions` (``tagnav fake-vehicle``'s flags)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = ["AUTOPILOTS", "Publisher", "VIDEO_CACHE_ENV", "VehicleOptions"]

#: What the autopilot reports: ``ideal`` the truth plus the scenario's white velocity and rate
#: noise (the paper's setting); ``gps-denied`` its INS (link/fakevehicle/ins.py) fed by its IMU
#: and the vision estimates it receives, and its IMU samples in HIGHRES_IMU.
AUTOPILOTS = ("ideal", "gps-denied")


class Publisher(Protocol):
    """Where the vehicle publishes its truth and checks (a :class:`link.bus.Bus`)."""

    def publish(self, topic: str, payload: dict[str, Any]) -> Any: ...


@dataclass
class VehicleOptions:
    mavlink_url: str = "udpout:127.0.0.1:14550"   # where the autopilot sends (the service's udpin)
    video_url: str = "udp://127.0.0.1:5600"
    install_level: str | None = None              # scenario install spec to apply ("all-high", ...)
    seed: int = 0
    flavour: str = "ardupilot"
    duration: float | None = None                 # default: the scenario's
    noise_sigma: float = 2.0                      # sensor noise of the rendered frames (grey levels)
    vehicle_id: str = "drone1"
    bus: Publisher | None = None                  # a link.bus.Bus to publish truth and checks on
    corrupt_target: tuple[str, int] | None = None  # where corrupted packets go (the service's port)
    time_rules: str = "ideal"                     # when the autopilot fuses an estimate: ideal, px4, ardupilot
    ev_delay_ms: float | None = None              # EKF2_EV_DELAY / VISO_DELAY_MS (default: the autopilot's)
    wrong_time_ms: float = 20.0                   # fusion time this far off the truth: "at a wrong time"
    capture_match_ms: float = 3.0                 # an estimate this close to a frame's capture is that frame's
    link: str | None = None                       # emulated link profile (netem.PROFILES) or None
    camera_pts_offset_s: float | None = None      # camera clock: None = the scenario's
    camera_pts_start_s: float | None = None
    camera_drift_ppm: float | None = None
    reboots: tuple[float, ...] = ()               # flight times of extra reboots (with the scenario's)
    reboot_silence_s: float = 0.5                 # the vehicle sends nothing for this long after a reboot
    autopilot: str = "ideal"                      # ideal: truth + white noise; gps-denied: its INS (ins.py)
    camera_videos: dict[str, str] = field(default_factory=dict)  # extra camera name -> stream URL (default: port + offset)
    preencode: bool = False                       # render and encode the whole video before take-off (camera.py)
    video_cache: str | None = None                # folder of pre-encoded videos (prerender.py); implies preencode


#: A folder of pre-encoded flight videos: when set, ``tagnav fake-vehicle`` pre-encodes with it.
VIDEO_CACHE_ENV = "TAGNAV_VIDEO_CACHE"
