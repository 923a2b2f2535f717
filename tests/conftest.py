"""The suite's tiers and its slow end.

Every test gets one marker, from what its code (and the module's fixtures it uses) runs:

- ``flight``: a whole loop (fake vehicle, service, links) for seconds of wall time: ``fly``,
  ``fly_steady``, a ``FakeVehicle``, ``tagnav demo``, ``demo_on_surveyed_map``;
- ``loopback``: real peers on 127.0.0.1 (sockets, Zenoh sessions, MAVLink links, a service,
  a subprocess), no flight;
- ``unit``: computation only.

``pytest -m unit`` is the quick tier (seconds), ``-m "not flight"`` leaves out the flights.

The suite runs on two worker processes (pytest-xdist, ``-n 2 --dist loadgroup`` in
pyproject.toml): a flight is real time, so two side by side take the wall time of one, and
their bounds do not depend on the CPU left. ``-n 0`` runs it in one process, and so does ``-s``
(a worker's output is not shown). Tests that share a module-scoped fixture of their module (a
flight several tests read) are one ``xdist_group``, so that the fixture is made once.

The two ends of machine speed (``tools/speed_ends.py`` runs the flight tier at both and prints
which tests hold where):

- the slow end: ``--busy-loops N`` (or ``TAGNAV_TEST_BUSY_LOOPS=N``) runs N processes that spin
  for the whole session beside the tests (N in all, however many workers), so that the
  service, the fake vehicle and the test share what the busy loops leave. A bound that only
  holds on an idle or fast machine fails there.
- the fast end: ``--video-cache`` (below: the fake vehicles only send pre-encoded video, so a
  flight's service has the CPU that the renderer and the encoder took) and ``--camera-scale S``
  (or ``TAGNAV_TEST_CAMERA_SCALE=S``): every scenario named by a test (``"sls"``) is read from a
  copy of configs/ whose cameras are scaled by S per axis, in the test's process and in the
  fake vehicle ``gcs.demo.fly`` starts; at 0.5 the decoder and the detector do about a quarter
  of the work. ``pytest -m flight --video-cache --camera-scale 0.5`` is a machine several times
  faster than this 2-core one, where a bound that only holds on a slow machine (a least
  latency, a flight's RMSE, a count of dropped frames) fails. A flight whose checks are set by
  the shipped camera's resolution (what a detector sees at 856 x 480), not by the CPU, flies
  ``tests.helpers.shipped_scenario(name)``, the shipped file, at either end. For ``-m flight``:
  unit tests that read a shipped scenario's camera read the scaled one.

In the normal suite, ``tests/test_speed_ends.py`` flies once at each end: a quarter of the
pixels, and beside two busy loops (``tests.helpers.busy_loops``, less those of
``--busy-loops``).
"""
from __future__ import annotations

import contextlib
import inspect
import os
import re

import pytest

from tests.helpers import busy_loops

_BUSY = pytest.StashKey[contextlib.ExitStack]()

_FLIGHT = re.compile(r"\b(fly|fly_steady|_fly|FakeVehicle|replay_vehicle|demo_on_surveyed_map)\(")
_LOOPBACK = re.compile(r"\b(socket|free_port|Service|MavlinkLink|zenoh|subprocess|Popen|open_session|"
                       r"Ros2Publisher|Bus|RtspServer|RTSPServer|open_video|H264Streamer|RawVehicle|PymavlinkAutopilot|"
                       r"serve|in_process|tagnav)\b")


def pytest_addoption(parser):
    parser.addoption("--busy-loops", type=int, default=int(os.environ.get("TAGNAV_TEST_BUSY_LOOPS", "0") or 0),
                     help="processes that spin beside the tests for the whole session (the slow end of "
                          "machine speed); default TAGNAV_TEST_BUSY_LOOPS or 0")
    parser.addoption("--camera-scale", type=float,
                     default=float(os.environ.get("TAGNAV_TEST_CAMERA_SCALE", "1") or 1),
                     help="the flights' camera (configs/cameras) scaled by this per axis, e.g. 0.5 for a quarter "
                          "of the pixels (the fast end of machine speed, for -m flight); default "
                          "TAGNAV_TEST_CAMERA_SCALE or 1")
    parser.addoption("--video-cache", action="store_true", default=False,
                     help="the flights' fake vehicles pre-encode their video into pytest's cache "
                          "(link/fakevehicle/prerender.py): faster on a warm cache, slower on a fresh clone")


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """``-s``: one process, so that what the tests print is shown (xdist's workers swallow it)."""
    if config.getoption("capture", "fd") == "no" and getattr(config.option, "numprocesses", None):
        config.option.numprocesses = 0


def _scale_the_cameras(config) -> None:
    """``--camera-scale S``: every scenario named (``"sls"``) is read from a copy of configs/
    whose cameras are scaled by S (``tests.helpers.scaled_configs``), in this process and in the
    fake vehicle ``gcs.demo.fly`` starts (it is given the copy's path). In every process of the
    session (each xdist worker makes its own copy)."""
    import functools
    import tempfile

    import gcs.demo
    import link.fakevehicle.scenario as scenario

    from tests.helpers import scaled_configs

    scale = config.getoption("--camera-scale")
    if scale == 1.0:
        return
    if not 0.05 <= scale <= 4.0:
        raise pytest.UsageError(f"--camera-scale {scale}: expected a factor per axis between 0.05 and 4")
    folder = tempfile.mkdtemp(prefix="tagnav-camera-scale-")
    shipped_dir, shipped_fly = scenario.SCENARIO_DIR, gcs.demo.fly

    @functools.wraps(shipped_fly)
    def fly(scenario_name="sls", *args, **kw):
        return shipped_fly(str(scenario.scenario_path(scenario_name)), *args, **kw)

    scenario.SCENARIO_DIR = scaled_configs(folder, scale)
    gcs.demo.fly = fly

    def restore() -> None:
        import shutil

        scenario.SCENARIO_DIR, gcs.demo.fly = shipped_dir, shipped_fly
        shutil.rmtree(folder, ignore_errors=True)

    config.add_cleanup(restore)


def pytest_configure(config):
    _scale_the_cameras(config)
    if not hasattr(config, "workerinput") and not config.getoption("collectonly"):   # the controller (or the only process): the session's busy loops
        stack = contextlib.ExitStack()
        stack.enter_context(busy_loops(config.getoption("--busy-loops")))
        config.stash[_BUSY] = stack
    for name, text in (("unit", "computation only"),
                       ("loopback", "real peers on 127.0.0.1, no flight"),
                       ("flight", "a whole loop of fake vehicle and service, seconds of wall time")):
        config.addinivalue_line("markers", f"{name}: {text}")


@pytest.fixture(scope="session", autouse=True)
def _video_cache(request, tmp_path_factory):
    """``--video-cache``: the fake vehicles of the flights pre-encode their video
    (link/fakevehicle/prerender.py) into a folder of pytest's cache, kept between sessions
    (keyed by what determines it), so that a flight's vehicle only sends its frames and does not
    take the CPU from the service. Off by default: on a fresh clone (CI) every video is encoded
    before its flight, which costs more time than the warm cache saves. ``TAGNAV_VIDEO_CACHE``
    set already wins (empty: the live camera)."""
    from link.fakevehicle.vehicle import VIDEO_CACHE_ENV

    if VIDEO_CACHE_ENV in os.environ or not request.config.getoption("video_cache"):
        yield os.environ.get(VIDEO_CACHE_ENV)
        return
    cache = getattr(request.config, "cache", None)   # None with -p no:cacheprovider
    folder = cache.mkdir("tagnav-video") if cache is not None else tmp_path_factory.mktemp("tagnav-video")
    os.environ[VIDEO_CACHE_ENV] = str(folder)
    try:
        yield str(folder)
    finally:
        os.environ.pop(VIDEO_CACHE_ENV, None)


def _source(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _tier(item) -> str:
    fn = getattr(item, "function", None)
    text = _source(fn) if fn is not None else ""
    info = getattr(item, "_fixtureinfo", None)
    if info is not None:
        module = getattr(fn, "__module__", None)
        for defs in info.name2fixturedefs.values():
            for d in defs:
                if getattr(d.func, "__module__", None) == module:     # the test module's own fixtures
                    text += _source(d.func)
    if _FLIGHT.search(text):
        return "flight"
    if _LOOPBACK.search(text):
        return "loopback"
    return "unit"


def pytest_itemcollected(item):
    if not any(any(item.iter_markers(name=n)) for n in ("unit", "loopback", "flight")):
        item.add_marker(getattr(pytest.mark, _tier(item)))


def pytest_unconfigure(config):
    stack = config.stash.get(_BUSY, None)
    if stack is not None:
        stack.close()


def _shared_fixtures(item) -> list[str]:
    """The module-, class- or package-scoped fixtures of the test's own module that it uses."""
    info = getattr(item, "_fixtureinfo", None)
    module = getattr(getattr(item, "module", None), "__name__", None)
    if info is None or module is None:
        return []
    return sorted(name for name in info.names_closure
                  for d in info.name2fixturedefs.get(name, ())
                  if d.scope in ("module", "class", "package") and getattr(d.func, "__module__", None) == module)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """One ``xdist_group`` for the tests that share a module fixture (directly or through another
    test of the group), so that ``--dist loadgroup`` makes each such fixture once, on one worker."""
    parent: dict[str, str] = {}

    def root(k: str) -> str:
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    keys = {}
    for item in items:
        if any(item.iter_markers(name="xdist_group")):
            continue
        names = [f"{item.module.__name__}::{n}" for n in _shared_fixtures(item)]
        if names:
            keys[item] = names
            for n in names[1:]:
                parent[root(n)] = root(names[0])
    for item, names in keys.items():
        item.add_marker(pytest.mark.xdist_group(root(names[0])))
    # The flights first, then the loopback tests, then the unit tests (stable within each): the
    # workers start on the long real-time flights and end on short tests, so that neither waits
    # on the other's last flight. Order-free already: with two workers a module's tests run in
    # either order.
    rank = {"flight": 0, "loopback": 1, "unit": 2}
    items.sort(key=lambda it: min((rank[n] for n in rank if any(it.iter_markers(name=n))), default=2))
