"""Flight scenarios: the ground truth of the fake vehicle and of the Monte Carlo study.

A scenario file (TOML, ``configs/scenarios/<name>.toml``) names the tag map, the camera and
its mount, the trajectory, the noise levels, the tag installation-error levels of the paper's
section 6 and the faults the fake vehicle injects. Frames follow docs/conventions.md:
map i (z up), vehicle v (FRD), camera c (OpenCV optical), tag tau.

Trajectories (:mod:`link.fakevehicle.trajectory`) are smooth closed-form functions of time:
``pose(t)`` is ``T_vi``, ``twist(t)`` the body twist that is the motion model's input.

Truth of one Monte Carlo iteration: :func:`sample_tag_poses` (eq. [16], sampled once per
iteration) and :func:`simulate_measurements` (eqs. [10]-[12a] with pixel noise).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from estimator import lie
from estimator.camera import Camera, load_camera
from estimator.frames import camera_mount
from estimator.stats import sqrt_psd
from estimator.tagmap import TagMap, covariance_tag_to_world, load_tagmap, tag_corners
from link.fakevehicle.render import CameraRealism
from link.fakevehicle.trajectory import (R_IV_FACING_WALL, CircleTrajectory, HoverTrajectory, LineTrajectory,
                                         Trajectory, WaypointTrajectory)
from tagnav_configs import shipped

__all__ = [
    "Scenario", "InstallSpec", "FaultSpec", "ExtraCamera", "ScenarioError", "Trajectory", "LineTrajectory",
    "CircleTrajectory", "HoverTrajectory", "WaypointTrajectory", "load_scenario", "parse_scenario",
    "scenario_path", "sample_tag_poses", "simulate_measurements", "tagmap_with_install",
    "install_sigma", "R_IV_FACING_WALL", "SCENARIO_DIR",
]

SCENARIO_DIR = shipped("scenarios")   # configs/scenarios, installed as the package tagnav_configs



class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file and the key."""


def in_intervals(intervals, t: float) -> bool:
    """Whether flight time ``t`` lies in one of the ``[t_start, t_end)`` intervals (faults)."""
    return any(a <= t < b for a, b in intervals)


# =========================================================================== scenario
@dataclass(frozen=True)
class InstallSpec:
    """One installation-error level (paper section 6): which tags are perturbed and their
    world-frame covariances ``Sigma`` (M, 6, 6) in [rho; phi] order (eq. [16])."""

    name: str
    ids: tuple[int, ...]
    Sigma: np.ndarray

    def Sigma_of(self, tag_id: int) -> np.ndarray:
        if int(tag_id) in self.ids:
            return self.Sigma[self.ids.index(int(tag_id))]
        return np.zeros((6, 6))


@dataclass(frozen=True)
class FaultSpec:
    """Faults the fake vehicle injects (times in seconds from the start of the flight)."""

    video_dropouts: tuple[tuple[float, float], ...] = ()
    telemetry_losses: tuple[tuple[float, float], ...] = ()
    tag_moves: tuple[tuple[float, int, np.ndarray], ...] = ()   # (t, tag_id, xi (6,) world, left)
    corrupt_packet_rate: float = 0.0
    clock_jumps: tuple[tuple[float, float], ...] = ()           # (t, dt): vehicle clock jumps by dt
    reboots: tuple[float, ...] = ()                              # t: the autopilot reboots, boot clock back to 0


@dataclass(frozen=True)
class CameraClockSpec:
    """The camera's PTS clock (link.fakevehicle.streamer.CameraClock): offset from the vehicle clock,
    or an independent clock starting at ``start_s``, drifting by ``drift_ppm``."""

    offset_s: float = 0.0
    start_s: float | None = None
    drift_ppm: float = 0.0


@dataclass(frozen=True)
class ExtraCamera:
    """A camera of the vehicle besides the scenario's first one (``[[cameras]]``): its model,
    nominal mount T_cv, the mount error the simulated camera really has, and where its stream
    goes (the vehicle's video port + ``port_offset``)."""

    name: str
    camera: Camera
    T_cv: np.ndarray
    port_offset: int
    mount_error: np.ndarray = field(default_factory=lambda: np.zeros(6))
    camera_path: Path | None = None

    @property
    def T_cv_true(self) -> np.ndarray:
        return lie.se3_exp(self.mount_error) @ self.T_cv


@dataclass(frozen=True)
class Scenario:
    """Everything needed to fly (fake vehicle) or simulate (Monte Carlo) one experiment.

    ``T_cv`` is the nominal mount the filters are given; ``T_cv_true = exp(mount_error^) T_cv``
    is what the simulated camera really has (left perturbation in the camera frame).
    ``P0`` is the initial state covariance (vehicle frame, [rho; phi]); the Monte Carlo starts
    both filters from truth perturbed by one sample of it.
    """

    name: str
    path: Path | None
    description: str
    tagmap: TagMap
    camera: Camera
    T_cv: np.ndarray
    trajectory: Trajectory
    duration: float
    rate_hz: float = 30.0
    twist_rate_hz: float = 30.0
    sigma_v: float = 0.05
    sigma_w: float = math.radians(0.5)
    sigma_px: float = 1.0
    install: dict[str, InstallSpec] = field(default_factory=dict)
    faults: FaultSpec = field(default_factory=FaultSpec)
    camera_clock: CameraClockSpec = field(default_factory=CameraClockSpec)
    camera_realism: CameraRealism = field(default_factory=CameraRealism)   # [camera_realism]: shutter, blur, gain, bitrate
    mount_error: np.ndarray = field(default_factory=lambda: np.zeros(6))
    P0: np.ndarray = field(default_factory=lambda: np.diag([0.05 ** 2] * 3 + [math.radians(2.0) ** 2] * 3))
    imperfections: tuple[str, ...] = ()
    map_path: Path | None = None       # the files the map and camera came from
    camera_path: Path | None = None
    camera_name: str = "camera"        # the first camera's name ([[cameras]] name the others)
    extra_cameras: tuple[ExtraCamera, ...] = ()

    def service_cameras(self, video_port: int, host: str = "127.0.0.1") -> list[dict]:
        """The service's ``[[camera]]`` entries for this vehicle's cameras (nominal calibration
        and mount), the first streaming to ``host:video_port``, the others to their port offsets."""
        from estimator.frames import mount_parameters

        out = []
        for name, path, T_cv, offset in [(self.camera_name, self.camera_path, self.T_cv, 0)] + [
                (c.name, c.camera_path, c.T_cv, c.port_offset) for c in self.extra_cameras]:
            position, rpy_deg = mount_parameters(T_cv)
            out.append(dict(name=name, calibration=str(path),
                            mount=dict(position=[float(x) for x in position], rpy_deg=[float(x) for x in rpy_deg]),
                            video=dict(source=f"udp://{host}:{int(video_port) + offset}")))
        return out

    @property
    def T_cv_true(self) -> np.ndarray:
        return lie.se3_exp(self.mount_error) @ self.T_cv

    @property
    def Sigma_twist(self) -> np.ndarray:
        """Covariance (6, 6) of the body-twist input noise, [v; w] order."""
        return np.diag([self.sigma_v ** 2] * 3 + [self.sigma_w ** 2] * 3)

    def times(self) -> np.ndarray:
        """Camera frame times 0, 1/rate, ..., duration (K+1,)."""
        K = int(round(self.duration * self.rate_hz))
        return np.arange(K + 1) / self.rate_hz


def scenario_path(path_or_name) -> Path:
    """``"sls"`` -> configs/scenarios/sls.toml; anything with a suffix or a slash is a path."""
    s = str(path_or_name)
    if "/" not in s and "\\" not in s and not s.endswith(".toml"):
        return SCENARIO_DIR / f"{s.lower()}.toml"
    return Path(s)


def load_scenario(path_or_name) -> Scenario:
    """Read a scenario TOML file (``"sls" | "3dc" | "sll"`` or a path)."""
    path = scenario_path(path_or_name)
    if not path.is_file():
        known = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
        raise ScenarioError(f"scenario {path_or_name!r}: no such file {path} (shipped: {', '.join(known)})")
    text = path.read_text()
    return parse_scenario(text, path)


# --------------------------------------------------------------------------- parsing
class _Table:
    """A TOML table that remembers which keys were read, so unknown keys are errors."""

    def __init__(self, data: dict, where: str, file: str):
        self.data, self.where, self.file = data, where, file
        self.used: set[str] = set()

    def _name(self, key):
        return f"{self.where}.{key}" if self.where else key

    def err(self, key, msg):
        return ScenarioError(f"{self.file}: key '{self._name(key)}': {msg}")

    def get(self, key, default=..., kind=None):
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise ScenarioError(f"{self.file}: missing key '{self._name(key)}'")
            return default
        val = self.data[key]
        if kind is float:
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise self.err(key, f"expected a number, got {val!r}")
            return float(val)
        if kind is int:
            if isinstance(val, bool) or not isinstance(val, int):
                raise self.err(key, f"expected an integer, got {val!r}")
            return val
        if kind is str and not isinstance(val, str):
            raise self.err(key, f"expected a string, got {val!r}")
        return val

    def vec(self, key, n, default=...):
        val = self.get(key, default)
        try:
            a = np.asarray(val, dtype=float)
        except (TypeError, ValueError):
            raise self.err(key, f"expected {n} numbers, got {val!r}") from None
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise self.err(key, f"expected {n} finite numbers, got {val!r}")
        return a

    def sub(self, key, required=False):
        self.used.add(key)
        if key not in self.data:
            if required:
                raise ScenarioError(f"{self.file}: missing table [{self._name(key)}]")
            return _Table({}, self._name(key), self.file)
        val = self.data[key]
        if not isinstance(val, dict):
            raise self.err(key, "expected a table")
        return _Table(val, self._name(key), self.file)

    def done(self):
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise ScenarioError(f"{self.file}: unknown key '{self._name(extra[0])}'"
                                + (f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""))


def install_sigma(sigma_xyz, sigma_rpy_deg) -> np.ndarray:
    """Diagonal Sigma_tau (6, 6) from per-axis standard deviations (m, degrees), world axes."""
    s = np.concatenate([np.asarray(sigma_xyz, float), np.radians(np.asarray(sigma_rpy_deg, float))])
    return np.diag(s * s)


def _intervals(tab: _Table, key: str, duration: float):
    raw = tab.get(key, [])
    out = []
    for n, iv in enumerate(raw):
        if not (isinstance(iv, list) and len(iv) == 2 and all(isinstance(x, (int, float)) for x in iv)):
            raise tab.err(key, f"entry {n}: expected [t_start, t_end], got {iv!r}")
        t0, t1 = float(iv[0]), float(iv[1])
        if not (0.0 <= t0 < t1):
            raise tab.err(key, f"entry {n}: need 0 <= t_start < t_end, got [{t0}, {t1}]")
        out.append((t0, t1))
    return tuple(out)


def _trajectory(tab: _Table, duration: float) -> Trajectory:
    kind = tab.get("kind", kind=str)
    wob = tab.sub("wobble")
    kw = dict(wobble_deg=tuple(wob.vec("amplitude_deg", 2, (0.0, 0.0))),
              wobble_period=wob.get("period", 7.0, float))
    if kw["wobble_period"] <= 0:
        raise wob.err("period", "must be > 0")
    wob.done()
    if kind in ("line", "circle", "hover"):
        yaw = dict(yaw_deg=tab.get("yaw_deg", 0.0, float))
        if "look_at" in tab.data:
            yaw["look_at"] = tab.vec("look_at", 3)
    traj: Trajectory
    if kind == "line":
        legs = tab.get("legs", 4, int)
        if legs < 1:
            raise tab.err("legs", "must be >= 1")
        profile = tab.get("profile", "minjerk", str)
        if profile not in ("minjerk", "cosine"):
            raise tab.err("profile", f"expected 'minjerk' or 'cosine', got {profile!r}")
        traj = LineTrajectory(tab.vec("start", 3), tab.vec("end", 3), legs, duration, profile, **yaw, **kw)
    elif kind == "circle":
        radius = tab.get("radius", kind=float)
        if radius <= 0:
            raise tab.err("radius", "must be > 0")
        traj = CircleTrajectory(tab.vec("center", 3), radius, tab.get("laps", 1.0, float), duration,
                                tab.get("z_amplitude", 0.0, float), tab.get("z_cycles", 1.0, float),
                                tab.get("phase_deg", -90.0, float), **yaw, **kw)
    elif kind == "hover":
        traj = HoverTrajectory(tab.vec("position", 3), duration, **yaw, **kw)
    elif kind == "waypoints":
        raw = tab.get("waypoints")
        try:
            w = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise tab.err("waypoints", "expected a list of [t, x, y, z, yaw_deg]") from None
        if w.ndim != 2 or w.shape[1] != 5 or len(w) < 2:
            raise tab.err("waypoints", f"expected >= 2 rows of [t, x, y, z, yaw_deg], got shape {w.shape}")
        if np.any(np.diff(w[:, 0]) <= 0):
            raise tab.err("waypoints", "times must increase strictly")
        traj = WaypointTrajectory(w, **kw)
    else:
        raise tab.err("kind", f"unknown trajectory kind {kind!r}; expected line, circle, hover or waypoints")
    tab.done()
    return traj


def parse_scenario(text: str, path) -> Scenario:
    """Parse scenario TOML ``text``; ``path`` names the file in errors and anchors relative paths."""
    path = Path(path)
    file = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{file}: not valid TOML: {exc}") from None
    top = _Table(data, "", file)
    name = top.get("name", path.stem.upper(), str)
    description = top.get("description", "", str)
    base = path.parent
    map_path = base / top.get("map", kind=str)
    cam_path = base / top.get("camera", kind=str)
    for key, p in (("map", map_path), ("camera", cam_path)):
        if not p.is_file():
            raise top.err(key, f"file not found: {p}")
    tagmap = load_tagmap(map_path)
    camera = load_camera(cam_path)
    duration = top.get("duration", kind=float)
    rate_hz = top.get("rate_hz", 30.0, float)
    twist_rate_hz = top.get("twist_rate_hz", rate_hz, float)
    for key, val in (("duration", duration), ("rate_hz", rate_hz), ("twist_rate_hz", twist_rate_hz)):
        if val <= 0:
            raise top.err(key, f"must be > 0, got {val}")
    imperfections = top.get("imperfections", [])
    if not all(isinstance(s, str) for s in imperfections):
        raise top.err("imperfections", "expected a list of strings")

    mount = top.sub("mount")
    # Same grammar as the service's [camera] table: FRD "camera body" position + ZYX angles.
    T_cv = camera_mount(mount.vec("position", 3, (0.0, 0.0, 0.0)), mount.vec("rpy_deg", 3, (0.0, 0.0, 0.0)))
    mount_error = np.concatenate([mount.vec("error_xyz", 3, (0.0, 0.0, 0.0)),
                                  np.radians(mount.vec("error_rpy_deg", 3, (0.0, 0.0, 0.0)))])
    mount.done()
    camera_name = top.get("camera_name", "camera", str)
    extra: list[ExtraCamera] = []
    raw = top.get("cameras", [])
    if not (isinstance(raw, list) and all(isinstance(c, dict) for c in raw)):
        raise top.err("cameras", "expected [[cameras]] tables (name, position, rpy_deg, port_offset, camera)")
    names = {camera_name}
    for n, entry in enumerate(raw):
        ct = _Table(entry, f"cameras[{n}]", file)
        cname = ct.get("name", kind=str)
        if not cname or cname in names:
            raise ct.err("name", f"expected a name not used by another camera, got {cname!r}")
        names.add(cname)
        own = ct.get("camera", None, str)   # default: the scenario's camera
        cpath = cam_path if own is None else base / own
        if not cpath.is_file():
            raise ct.err("camera", f"file not found: {cpath}")
        offset = ct.get("port_offset", n + 1, int)
        if not 1 <= offset <= 100:
            raise ct.err("port_offset", f"expected 1..100 (its stream goes to the video port + this), got {offset}")
        if offset in [c.port_offset for c in extra]:
            raise ct.err("port_offset", f"{offset} is another camera's; expected one port per camera")
        extra.append(ExtraCamera(
            name=cname, camera=load_camera(cpath), port_offset=offset, camera_path=cpath,
            T_cv=camera_mount(ct.vec("position", 3, (0.0, 0.0, 0.0)), ct.vec("rpy_deg", 3, (0.0, 0.0, 0.0))),
            mount_error=np.concatenate([ct.vec("error_xyz", 3, (0.0, 0.0, 0.0)),
                                        np.radians(ct.vec("error_rpy_deg", 3, (0.0, 0.0, 0.0)))])))
        ct.done()

    noise = top.sub("noise")
    sigma_v = noise.get("sigma_v", 0.05, float)
    sigma_w = math.radians(noise.get("sigma_w_deg", 0.5, float))
    sigma_px = noise.get("sigma_px", 1.0, float)
    for key, val in (("sigma_v", sigma_v), ("sigma_w_deg", sigma_w), ("sigma_px", sigma_px)):
        if val < 0:
            raise noise.err(key, f"must be >= 0, got {val}")
    noise.done()

    init = top.sub("initial")
    p0 = np.concatenate([init.vec("sigma_xyz", 3, (0.05, 0.05, 0.05)),
                         np.radians(init.vec("sigma_rpy_deg", 3, (2.0, 2.0, 2.0)))])
    if np.any(p0 < 0):
        raise init.err("sigma_xyz", "standard deviations must be >= 0")
    init.done()

    trajectory = _trajectory(top.sub("trajectory", required=True), duration)

    install = {}
    inst = top.sub("install")
    for level in list(inst.data):
        t = inst.sub(level)
        ids = t.get("ids")
        if not (isinstance(ids, list) and ids and all(isinstance(i, int) and not isinstance(i, bool) for i in ids)):
            raise t.err("ids", f"expected a non-empty list of tag ids, got {ids!r}")
        for i in ids:
            if i not in tagmap:
                raise t.err("ids", f"tag id {i} is not in the map {map_path} (ids {tagmap.ids})")
        frame = t.get("frame", "world", str)
        if frame not in ("world", "tag"):
            raise t.err("frame", f"expected 'world' (eq. [16], map axes about the map origin) or 'tag' "
                                 f"(the tag's own axes, about its centre), got {frame!r}")
        sx, sr = t.vec("sigma_xyz", 3), t.vec("sigma_rpy_deg", 3)
        if np.any(sx < 0) or np.any(sr < 0):
            raise t.err("sigma_xyz", "standard deviations must be >= 0")
        S = install_sigma(sx, sr)
        if frame == "tag":  # right perturbation T_bar exp(eps_t^) as the left one of eq. [16]
            Sig = np.stack([covariance_tag_to_world(tagmap[i].T_it, S) for i in ids])
        else:
            Sig = np.repeat(S[None], len(ids), axis=0)
        install[level] = InstallSpec(level, tuple(ids), 0.5 * (Sig + np.swapaxes(Sig, -1, -2)))
        t.done()
    inst.done()

    f = top.sub("faults")
    moves = []
    for n, mv in enumerate(f.get("tag_moves", [])):
        mt = _Table(mv, f"faults.tag_moves[{n}]", file) if isinstance(mv, dict) else None
        if mt is None:
            raise f.err("tag_moves", f"entry {n}: expected a table {{t, tag, xi}}")
        tid = mt.get("tag", kind=int)
        if tid not in tagmap:
            raise mt.err("tag", f"tag id {tid} is not in the map (ids {tagmap.ids})")
        t_mv = mt.get("t", kind=float)
        if t_mv < 0:
            raise mt.err("t", "must be >= 0")
        moves.append((t_mv, tid, mt.vec("xi", 6)))
        mt.done()
    jumps = []
    for n, j in enumerate(f.get("clock_jumps", [])):
        if not (isinstance(j, list) and len(j) == 2 and all(isinstance(x, (int, float)) for x in j)) or j[0] < 0:
            raise f.err("clock_jumps", f"entry {n}: expected [t >= 0, dt], got {j!r}")
        jumps.append((float(j[0]), float(j[1])))
    rate = f.get("corrupt_packet_rate", 0.0, float)
    if not 0.0 <= rate <= 1.0:
        raise f.err("corrupt_packet_rate", f"must be in [0, 1], got {rate}")
    reboots = f.get("reboots", [])
    if not (isinstance(reboots, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                and 0 < x < duration for x in reboots)):
        raise f.err("reboots", f"expected a list of flight times in (0, duration = {duration}), got {reboots!r}")
    faults = FaultSpec(_intervals(f, "video_dropouts", duration), _intervals(f, "telemetry_losses", duration),
                       tuple(moves), rate, tuple(jumps), tuple(sorted(float(x) for x in reboots)))
    f.done()
    cc = top.sub("camera_clock")
    start = cc.get("start_s", None)
    if start is not None and not (isinstance(start, (int, float)) and not isinstance(start, bool) and start >= 0):
        raise cc.err("start_s", f"expected a time >= 0 (s), got {start!r}")
    drift = cc.get("drift_ppm", 0.0, float)
    if abs(drift) > 1000:
        raise cc.err("drift_ppm", f"expected within +/-1000 ppm, got {drift}")
    camera_clock = CameraClockSpec(cc.get("offset_s", 0.0, float), None if start is None else float(start), drift)
    cc.done()
    cr = top.sub("camera_realism")
    try:
        camera_realism = CameraRealism.from_table(cr.data)
    except ValueError as exc:
        raise ScenarioError(f"{file}: {exc}") from None
    top.done()
    return Scenario(name=name, path=path, description=description, tagmap=tagmap, camera=camera, T_cv=T_cv,
                    trajectory=trajectory, duration=duration, rate_hz=rate_hz, twist_rate_hz=twist_rate_hz,
                    sigma_v=sigma_v, sigma_w=sigma_w, sigma_px=sigma_px, install=install, faults=faults,
                    camera_clock=camera_clock, camera_realism=camera_realism, mount_error=mount_error, P0=np.diag(p0 * p0), imperfections=tuple(imperfections),
                    map_path=map_path, camera_path=cam_path, camera_name=camera_name, extra_cameras=tuple(extra))


# =========================================================================== truth sampling
def sample_tag_poses(tagmap: TagMap, ids, Sigma, rng: np.random.Generator, n: int) -> np.ndarray:
    """True tag poses T_it = exp(eps^) T_bar_it, eps ~ N(0, Sigma_j), eq. [16] (left, world frame).

    ``ids`` (M,), ``Sigma`` (M, 6, 6) -> (n, M, 4, 4). One sample per iteration: a tag stays
    where it was put for the whole flight.
    """
    ids = [int(i) for i in ids]
    Sigma = np.asarray(Sigma, dtype=float)
    if Sigma.shape != (len(ids), 6, 6):
        raise ValueError(f"sample_tag_poses: Sigma must be ({len(ids)}, 6, 6) for ids {ids}, got {Sigma.shape}")
    for i in ids:
        if i not in tagmap:
            raise ValueError(f"sample_tag_poses: tag id {i} is not in map {tagmap.name!r} (ids {tagmap.ids})")
    T_bar = np.stack([tagmap[i].T_it for i in ids])
    eps = np.einsum("mij,nmj->nmi", sqrt_psd(Sigma), rng.standard_normal((int(n), len(ids), 6)))
    return lie.se3_exp(eps) @ T_bar


def simulate_measurements(camera: Camera, T_cv, T_vi, T_it_true, sizes, sigma_px: float,
                          rng: np.random.Generator, min_depth: float = 0.1):
    """Noisy ideal-pixel corners of every tag, eqs. [10]-[12a]: y = D_p K z / Z + n, n ~ N(0, sigma_px^2 1).

    ``T_vi`` (..., 4, 4) and ``T_it_true`` (..., M, 4, 4) broadcast over the leading axes;
    ``sizes`` (M,) are the tags' edges. Returns ``corners`` (..., M, 4, 2) and ``visible``
    (..., M): all four noise-free corners inside the image and more than ``min_depth`` in
    front of the camera, and the camera on the printed side of the tag. Corners of invisible
    tags are set to 0 (they carry no information; the mask says so).
    """
    T_it_true = np.asarray(T_it_true, dtype=float)
    sizes = np.asarray(sizes, dtype=float)
    M = T_it_true.shape[-3]
    if sizes.shape != (M,):
        raise ValueError(f"simulate_measurements: sizes must be ({M},), got {sizes.shape}")
    P = np.stack([tag_corners(s) for s in sizes])                                  # (M, 4, 3)
    T_ci = np.asarray(T_cv, dtype=float) @ np.asarray(T_vi, dtype=float)             # (..., 4, 4)
    T_ct = T_ci[..., None, :, :] @ T_it_true                                        # (..., M, 4, 4)
    p_c = np.einsum("...ij,...nj->...ni", T_ct[..., :3, :3], P) + T_ct[..., None, :3, 3]
    Z = p_c[..., 2]
    front = Z > min_depth
    uv = camera.project_ideal(np.where(front[..., None], p_c, 1.0))
    # Camera on the printed side: the tag's z (out of the face) points toward the camera,
    # i.e. the camera origin in the tag frame, -R_ct^T t_ct, has z > 0.
    facing = -np.einsum("...i,...i->...", T_ct[..., :3, 2], T_ct[..., :3, 3]) > 0.0
    visible = np.all(front & camera.in_image(uv), axis=-1) & facing
    uv = uv + sigma_px * rng.standard_normal(uv.shape)
    return np.where(visible[..., None, None], uv, 0.0), visible


def tagmap_with_install(tagmap: TagMap, install: InstallSpec | None) -> TagMap:
    """A copy of the nominal map whose Tag.Sigma is the level's Sigma_tau (zero elsewhere):
    what the TIE-EKF is given; the EKF gets the map with Sigma = 0."""
    tags = {}
    for i, tag in tagmap.tags.items():
        S = np.zeros((6, 6)) if install is None else install.Sigma_of(i)
        tags[i] = replace(tag, Sigma=S)
    return replace(tagmap, tags=tags)
