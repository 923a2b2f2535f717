"""Images published on Zenoh (``link.video.image.pack_image``): ``ZenohImages``."""
from __future__ import annotations

import logging

from link.video.image import ImageTooLarge, unpack_image
from link.video.base import SourceBase

log = logging.getLogger("tagnav.video")


class ZenohImages(SourceBase):
    """The ``zenoh:`` kind of ``VideoSource``."""

    def _start_zenoh(self) -> None:
        bus = self._bus
        if bus is None:
            cfg = self._bus_config
            if cfg is not None and not hasattr(cfg, "to_zenoh_json"):  # a zenoh.Config
                import zenoh

                bus = zenoh.open(cfg)
            else:
                from link.bus import Bus, BusConfig

                bus = Bus(cfg or BusConfig(), self._vehicle_id)
            self._bus, self._own_bus = bus, True
        if hasattr(bus, "subscribe"):  # link.bus.Bus
            self._sub = bus.subscribe(self.target, self._on_zenoh)
        else:  # a zenoh.Session
            def on_sample(sample) -> None:
                self._on_zenoh(str(sample.key_expr), sample.payload.to_bytes())

            self._sub = bus.declare_subscriber(self.target, on_sample)

    def _on_zenoh(self, key: str, payload) -> None:
        arrival = self.local_clock.monotonic()
        self._count("received")
        try:
            if not isinstance(payload, (bytes, bytearray)):
                raise ValueError("not an image payload")
            image, capture_us, _seq = unpack_image(bytes(payload), self.max_image_pixels)
        except ImageTooLarge as exc:
            self.last_error = f"{key}: {exc}"
            if not self._counts["oversize"]:
                log.warning("video %s: %s: refused before decoding, counted (oversize)", self.uri, self.last_error)
            self._count("oversize")
            return
        except ValueError as exc:
            self.last_error = f"{key}: {exc}"
            self._count("corrupt")
            return
        self._count("decoded")
        self._deliver(image, capture_us, None, arrival)

    def _run_watchdog(self) -> None:
        while not self._stop.wait(0.05):
            self._check_stall()


