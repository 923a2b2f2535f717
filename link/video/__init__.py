"""Video sources for the service: H.264 over UDP (MPEG-TS or RTP), RTSP, files, V4L2, Zenoh images.

``open_video(uri, ...)`` returns a ``VideoSource``; ``start()`` runs it in a thread and
``latest(timeout)`` hands out the newest decoded frame, never the same one twice. Frames carry
their capture time on the vehicle clock:

- ``timestamps="stream"`` (the default, except for ``rtsp://``, which refuses it): the stream's
  own timestamps (MPEG-TS PES PTS, 33-bit wrap; RTP timestamp, 32-bit wrap; both 90 kHz),
  unwrapped and converted to microseconds, then through ``clock.stream_to_vehicle_us(us)`` when
  the clock model has it (identity otherwise: the fake vehicle writes vehicle time into the PTS);
- ``timestamps="mapped"``: the stream's timestamps on any epoch (a third-party camera),
  mapped onto the vehicle clock by the lower envelope of (arrival - PTS), drift tracked, minus
  ``latency_ms`` (the link's fixed latency: capture to the first datagram's arrival of the
  fastest frames), see ``clock.PtsClockMap``; the default for ``rtsp://`` (an RTSP session's
  RTP timestamps start at a random value). The offset rises no faster than the clocks can
  drift: latency added on the link later makes frames late, never fresh (``clock_map`` in the
  counters: ``lag_excess_ms``, ``latency_steps``); it starts again when the clock model's
  ``clock_epoch`` changes (a vehicle clock reset);
- ``timestamps="arrival"``: arrival time of the frame's first datagram minus ``latency_ms``,
  through ``clock.to_vehicle_us`` (``estimator.timebase.VehicleClock``: local monotonic ns in,
  vehicle µs out, as ``link.mavlink.MavlinkLink``; local monotonic µs without a clock).

What a UDP port receives is not trusted: the stream first seen is pinned (``pin``) and other
senders' datagrams are dropped; timestamp steps beyond a plausible bound are taken only once
they persist (``clock.PtsTracker``); a capture time more than ``future_ms`` ahead of the
vehicle clock is never used; data that does not decode is described in ``video_error``
(``diagnose``) within 2 s.

UDP sources own their socket (recv with timeouts) and do the MPEG-TS demux (``ts``) / RTP
depacketizing (``rtp``) here, so there is no blocking FFmpeg read that can hang; FFmpeg (PyAV)
decodes the H.264 with low-delay settings. ``udp://`` tells MPEG-TS from RTP by the first
datagrams (a datagram of 188-byte packets that start with 0x47, or three consecutive RTP
version 2 packets of a dynamic payload type) and says which in ``counters()["transport"]``.
``rtsp://`` sources are played by TagNav's own RTSP client (``rtsp``: every request with a
timeout, a lost session opened again each second, what went wrong in ``video_error``); its RTP
goes through the same pinning, depacketizing and decoding, with the SDP's SPS/PPS put before
key frames that come without them. Counters (``counters()``): received (datagrams or
packets), decoded, dropped (superseded before ``latest`` took them), late (older than
``max_age_ms``, never handed out), corrupt (damaged access units or decode errors; decoding
resumes at the next IDR), gaps (data lost between units: resume at the next IDR, which may be
this unit), skipped (frames waiting for that IDR), reconnects (stalled -> streaming),
open_errors, no_clock (frames withheld because the clock model has not converged),
foreign_packets (datagrams of streams other than the pinned one), relocks (the pinned stream
went silent and another took its place), pts_refused (frames after an implausible timestamp
step, before it persisted), pts_reanchors, frames_future (capture time ahead of the vehicle
clock: not used), oversize (bus images, and H.264 or file frames, above ``max_image_pixels``; an H.264 SPS that claims
more is refused before decoding, and FFmpeg's ``max_pixels`` bounds the decoder), unusable (times the data
stopped decoding; ``video_error`` says what arrives while it lasts; a ``file:`` that does not open, has no
video stream or decodes no frame ends with it), thread_errors (faults no handler foresaw: on ``video_error``
too; a file ends, a live source starts again after a second).
"""
from link.video.clock import PtsClockMap, PtsTracker, Unwrapper
from link.video.frames import PTS_HZ, STATES, AccessUnit, VideoFrame
from link.video.image import FORMAT_JPEG, FORMAT_RAW, IMAGE_MAGIC, MAX_IMAGE_PIXELS, ImageTooLarge, jpeg_size, \
    pack_image, unpack_image
from link.video.pin import StreamPin
from link.video.rtp import RTPDepacketizer, has_idr, parse_sdp_payload_type
from link.video.rtsp import RTSPClient, RTSPError
from link.video.source import TIMESTAMPS, VideoSource, open_video, parse_uri
from link.video.ts import TSDemuxer

__all__ = ["AccessUnit", "FORMAT_JPEG", "FORMAT_RAW", "IMAGE_MAGIC", "ImageTooLarge", "MAX_IMAGE_PIXELS", "PTS_HZ",
           "PtsClockMap", "PtsTracker", "RTPDepacketizer", "RTSPClient", "RTSPError", "STATES", "StreamPin",
           "TIMESTAMPS", "TSDemuxer", "Unwrapper", "VideoFrame", "VideoSource", "has_idr", "jpeg_size", "open_video",
           "pack_image", "parse_sdp_payload_type", "parse_uri", "unpack_image"]
