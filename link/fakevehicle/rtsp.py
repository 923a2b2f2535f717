"""A small RTSP server (RFC 2326) serving H.264 as RTP (RFC 6184), as an IP camera does.

One stream at ``rtsp://HOST:PORT/PATH``: OPTIONS, DESCRIBE (an SDP with ``packetization-mode=1``,
``profile-level-id`` and ``sprop-parameter-sets``), SETUP over UDP unicast (``client_port``)
or TCP interleaved (``interleaved=0-1``), PLAY, GET_PARAMETER (keep-alive), TEARDOWN. Every
playing session gets the same access units; a session ends with TEARDOWN or when its control
connection closes. The RTP timestamps start at a random value (RFC 3550 section 5.1), as a
camera's do: they are the camera's own clock, never the vehicle's.

Access units come from

- ``send(image, capture_time_us)``: the server encodes the frame itself (the fake camera's
  ``H264Streamer`` encoder, libx264 low-delay), the stream timestamp being the capture time plus
  the random base; or
- ``relay(udp_port)`` / ``send_access_unit(annexb, pts)``: H.264 already encoded, e.g. the fake
  vehicle's MPEG-TS stream received on a local UDP port and re-served over RTSP
  (``tagnav fake-vehicle --video rtsp://127.0.0.1:8554/video``).
"""
from __future__ import annotations

import base64
import hashlib
import logging
import random
import re
import socket
import struct
import threading
import time
from urllib.parse import urlparse

from link.fakevehicle.streamer import RTP_MTU, RTP_PAYLOAD_TYPE, H264Streamer, split_annexb

log = logging.getLogger("tagnav.fakevehicle.rtsp")

PUBLIC = "OPTIONS, DESCRIBE, SETUP, PLAY, GET_PARAMETER, TEARDOWN"
SESSION_TIMEOUT_S = 60


def rtp_payloads(au: bytes, mtu: int = RTP_MTU) -> list[bytes]:
    """RFC 6184 payloads of one Annex-B access unit: single NAL units, FU-A above the MTU."""
    out: list[bytes] = []
    for nal in split_annexb(au):
        if len(nal) <= mtu:
            out.append(nal)
            continue
        indicator, nal_type, body = (nal[0] & 0xE0) | 28, nal[0] & 0x1F, nal[1:]
        for k in range(0, len(body), mtu - 2):
            fu = (0x80 if k == 0 else 0) | (0x40 if k + mtu - 2 >= len(body) else 0) | nal_type
            out.append(bytes((indicator, fu)) + body[k:k + mtu - 2])
    return out


class _Session:
    def __init__(self, sid: str, conn: "_Connection", transport: str, dest=None, channel: int = 0):
        self.id = sid
        self.conn = conn
        self.transport = transport  # "udp" or "tcp"
        self.dest = dest            # (host, rtp port) for udp
        self.channel = channel      # interleaved RTP channel for tcp
        self.playing = False
        self.seq = random.randrange(1 << 16)


class _Encoder(H264Streamer):
    """The fake camera's encoder, its RTP output handed to the server instead of a socket."""

    def __init__(self, server: "RTSPServer", **kw):
        self._server = server
        super().__init__("rtp://127.0.0.1:9", container="rtp", **kw)

    def _send_rtp(self, au: bytes, pts: int) -> None:
        self._server.send_access_unit(au, pts)


class _Connection:
    def __init__(self, server: "RTSPServer", sock: socket.socket, addr):
        self.server, self.sock, self.addr = server, sock, addr
        self.lock = threading.Lock()  # responses and interleaved RTP share the socket
        self.sessions: list[_Session] = []
        self.alive = True

    def write(self, data: bytes) -> bool:
        try:
            with self.lock:
                self.sock.sendall(data)
            return True
        except OSError:
            self.alive = False
            return False

    def serve(self) -> None:
        buf = b""
        self.sock.settimeout(0.5)
        try:
            while self.alive and not self.server._stop.is_set():
                try:
                    chunk = self.sock.recv(65536)
                except socket.timeout:
                    continue
                if not chunk:
                    break
                buf += chunk
                while True:
                    if buf[:1] == b"$":  # interleaved RTCP from the client (receiver reports): skip
                        if len(buf) < 4 or len(buf) < 4 + struct.unpack_from("!H", buf, 2)[0]:
                            break
                        buf = buf[4 + struct.unpack_from("!H", buf, 2)[0]:]
                        continue
                    end = buf.find(b"\r\n\r\n")
                    if end < 0:
                        break
                    head, buf = buf[:end].decode("latin-1"), buf[end + 4:]
                    lines = head.split("\r\n")
                    headers = {}
                    for line in lines[1:]:
                        k, _, v = line.partition(":")
                        headers[k.strip().lower()] = v.strip()
                    n = int(headers.get("content-length", "0") or 0)
                    while len(buf) < n:
                        more = self.sock.recv(65536)
                        if not more:
                            return
                        buf += more
                    buf = buf[n:]
                    self.write(self.server._answer(self, lines[0], headers))
        except OSError:
            pass
        finally:
            self.alive = False
            self.server._drop(self)
            try:
                self.sock.close()
            except OSError:
                pass


class RTSPServer:
    """Serve one H.264 stream over RTSP on ``host:port`` (0: any free port) at ``path``.

    ``url`` is where clients find it. ``width``/``height``/``fps``/``bitrate``/``gop`` configure the
    encoder ``send`` uses. ``rtp_ts_base``: the RTP timestamp of capture time 0 (random by default).
    ``answer``: False makes a server that accepts connections and never answers (a hung camera).
    ``user``/``password``: requests other than OPTIONS need authentication, of the kind ``auth``
    says: ``digest`` (RFC 2069's Digest, no qop), ``digest-qop`` (RFC 7616: ``qop="auth,auth-int"``,
    an ``opaque``, a realm with a comma in it, and a Basic challenge offered before the Digest one,
    as IP cameras send them; the nonce count is checked), ``basic``. ``authorizations``: every
    Authorization header received, to check what a client sent.
    Counters: ``access_units``, ``packets_sent``, ``sessions_played``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, path: str = "/video", *, width: int = 856,
                 height: int = 480, fps: float = 30, bitrate: int = 4_000_000, gop: int | None = None,
                 rtp_ts_base: int | None = None, answer: bool = True, user: str | None = None,
                 password: str = "", auth: str = "digest"):
        if auth not in ("digest", "digest-qop", "basic"):
            raise ValueError(f"RTSPServer auth={auth!r}: expected digest, digest-qop or basic")
        self.path = "/" + path.strip("/")
        self._encoder_args = dict(width=width, height=height, fps=fps, bitrate=bitrate, gop=gop)
        self._encoder: _Encoder | None = None
        self.ts_base = random.randrange(1 << 32) if rtp_ts_base is None else int(rtp_ts_base) & 0xFFFFFFFF
        self.ssrc = random.randrange(1, 1 << 32)
        self.answer = answer
        self.user, self.password, self.auth = user, password, auth
        self.nonce = f"{random.randrange(1 << 64):016x}"
        self.realm = "Camera 1, front" if auth == "digest-qop" else "TagNav"
        self.opaque = f"{random.randrange(1 << 64):016x}"
        self.authorizations: list[str] = []
        self._nc_seen: set[str] = set()
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind((host, port))
        self._listen.listen(8)
        self._listen.settimeout(0.2)
        self.host, self.port = self._listen.getsockname()[:2]
        self.url = f"rtsp://{self.host}:{self.port}{self.path}"
        self._rtp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # UDP sessions' source (server_port)
        self._rtp.bind((host, 0))
        self.server_port = self._rtp.getsockname()[1]
        self._sps: bytes | None = None
        self._pps: bytes | None = None
        self._params = threading.Condition()
        self._lock = threading.Lock()
        self._conns: list[_Connection] = []
        self._sessions: dict[str, _Session] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._relay_sock: socket.socket | None = None
        self.access_units = self.packets_sent = self.sessions_played = 0
        self._thread = threading.Thread(target=self._accept, name="rtsp-server", daemon=True)
        self._thread.start()

    # -- the stream ------------------------------------------------------------------------
    def send(self, image, capture_time_us: int) -> None:
        """Encode one frame (gray or BGR of the configured size) captured at ``capture_time_us``."""
        if self._encoder is None:
            self._encoder = _Encoder(self, **self._encoder_args)
        self._encoder.send(image, capture_time_us)

    def send_access_unit(self, au: bytes, pts: int) -> None:
        """Send one Annex-B access unit with stream time ``pts`` (90 kHz) to every playing session."""
        for nal in split_annexb(au):
            t = nal[0] & 0x1F
            if t in (7, 8):
                with self._params:
                    if t == 7:
                        self._sps = nal
                    else:
                        self._pps = nal
                    self._params.notify_all()
        ts = (int(pts) + self.ts_base) & 0xFFFFFFFF
        payloads = rtp_payloads(au)
        with self._lock:
            sessions = [s for s in self._sessions.values() if s.playing]
        self.access_units += 1
        for s in sessions:
            for n, payload in enumerate(payloads):
                marker = 0x80 if n == len(payloads) - 1 else 0
                pkt = struct.pack("!BBHII", 0x80, marker | RTP_PAYLOAD_TYPE, s.seq, ts, self.ssrc) + payload
                s.seq = (s.seq + 1) & 0xFFFF
                if s.transport == "udp":
                    try:
                        self._rtp.sendto(pkt, s.dest)
                    except OSError:
                        continue
                elif not s.conn.write(b"$" + struct.pack("!BH", s.channel, len(pkt)) + pkt):
                    break
                self.packets_sent += 1

    def relay(self, udp_port: int = 0, host: str = "127.0.0.1") -> int:
        """Re-serve H.264 in MPEG-TS received on a UDP port (returned) over RTSP."""
        from link.video.ts import TSDemuxer

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, udp_port))
        sock.settimeout(0.2)
        self._relay_sock = sock

        def run() -> None:
            demux = TSDemuxer()
            while not self._stop.is_set():
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    return
                for au in demux.feed(data, time.monotonic()):
                    if not au.corrupt and au.pts is not None:
                        self.send_access_unit(au.data, au.pts)

        th = threading.Thread(target=run, name="rtsp-relay", daemon=True)
        th.start()
        self._threads.append(th)
        return sock.getsockname()[1]

    def close(self) -> None:
        self._stop.set()
        if self._encoder is not None:
            self._encoder.close()
        self._thread.join(2.0)
        for th in self._threads:
            th.join(2.0)
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            c.alive = False
            try:
                c.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for s in (self._listen, self._rtp, self._relay_sock):
            if s is not None:
                s.close()

    def __enter__(self) -> "RTSPServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- RTSP ------------------------------------------------------------------------------
    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listen.accept()
            except (socket.timeout, OSError):
                continue
            if not self.answer:  # a hung camera: the connection opens, nothing ever comes back
                with self._lock:
                    self._conns.append(_Connection(self, sock, addr))
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Connection(self, sock, addr)
            with self._lock:
                self._conns.append(conn)
            th = threading.Thread(target=conn.serve, name="rtsp-conn", daemon=True)
            th.start()

    def _drop(self, conn: _Connection) -> None:
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
            for s in conn.sessions:
                self._sessions.pop(s.id, None)

    def _sdp(self) -> str | None:
        with self._params:
            self._params.wait_for(lambda: self._sps is not None and self._pps is not None, timeout=3.0)
            sps, pps = self._sps, self._pps
        if sps is None or pps is None:
            return None
        sprop = base64.b64encode(sps).decode() + "," + base64.b64encode(pps).decode()
        pt = RTP_PAYLOAD_TYPE
        return (f"v=0\r\no=- {self.ssrc} 1 IN IP4 {self.host}\r\ns=TagNav fake camera\r\nc=IN IP4 0.0.0.0\r\n"
                f"t=0 0\r\na=control:*\r\nm=video 0 RTP/AVP {pt}\r\na=rtpmap:{pt} H264/90000\r\n"
                f"a=fmtp:{pt} packetization-mode=1;profile-level-id={sps[1:4].hex()};sprop-parameter-sets={sprop}\r\n"
                f"a=control:trackID=0\r\n")

    def _challenges(self) -> list[str]:
        if self.auth == "basic":
            return [f'WWW-Authenticate: Basic realm="{self.realm}"']
        if self.auth == "digest":
            return [f'WWW-Authenticate: Digest realm="{self.realm}", nonce="{self.nonce}"']
        return [f'WWW-Authenticate: Basic realm="{self.realm}"',
                f'WWW-Authenticate: Digest realm="{self.realm}", qop="auth,auth-int", nonce="{self.nonce}", '
                f'opaque="{self.opaque}", algorithm=MD5, stale=FALSE']

    def _authorized(self, method: str, url: str, h: dict) -> bool:
        value = h.get("authorization", "")
        if value:
            self.authorizations.append(value)
        scheme, _, rest = value.partition(" ")
        if self.auth == "basic":
            return scheme.lower() == "basic" and rest.strip() == base64.b64encode(
                f"{self.user}:{self.password}".encode()).decode()
        # name=value pairs, the value a token or a quoted string that may hold commas
        p = {k.lower(): (v[1:-1].replace('\\"', '"') if v.startswith('"') else v)
             for k, v in re.findall(r'([A-Za-z0-9_-]+)\s*=\s*("(?:[^"\\]|\\.)*"|[^,\s]+)', rest)}
        if scheme.lower() != "digest" or p.get("username") != self.user or p.get("nonce") != self.nonce \
                or p.get("realm") != self.realm:
            return False
        md5 = lambda text: hashlib.md5(text.encode()).hexdigest()  # noqa: E731
        ha1, ha2 = md5(f"{self.user}:{self.realm}:{self.password}"), md5(f"{method}:{p.get('uri', url)}")
        if self.auth == "digest":
            return p.get("response") == md5(f"{ha1}:{self.nonce}:{ha2}")
        nc, cnonce = p.get("nc", ""), p.get("cnonce", "")
        if p.get("qop") != "auth" or not cnonce or p.get("opaque") != self.opaque or nc in self._nc_seen:
            return False  # a replayed nonce count is refused
        self._nc_seen.add(nc)
        return p.get("response") == md5(f"{ha1}:{self.nonce}:{nc}:{cnonce}:auth:{ha2}")

    def _answer(self, conn: _Connection, request_line: str, h: dict) -> bytes:
        parts = request_line.split()
        method, url = (parts[0], parts[1]) if len(parts) >= 3 else ("", "")
        cseq = h.get("cseq", "0")
        extra: list[str] = []
        body = ""

        def reply(code: int, reason: str) -> bytes:
            head = [f"RTSP/1.0 {code} {reason}", f"CSeq: {cseq}", "Server: TagNav fake camera"] + extra
            if body:
                head += ["Content-Type: application/sdp", f"Content-Length: {len(body.encode())}"]
            return ("\r\n".join(head) + "\r\n\r\n" + body).encode("latin-1")

        path = urlparse(url).path if "://" in url else url
        if self.user is not None and method != "OPTIONS" and not self._authorized(method, url, h):
            extra.extend(self._challenges())
            return reply(401, "Unauthorized")
        if method == "OPTIONS":
            extra.append(f"Public: {PUBLIC}")
            return reply(200, "OK")
        if method not in ("DESCRIBE", "SETUP", "PLAY", "GET_PARAMETER", "TEARDOWN"):
            extra.append(f"Allow: {PUBLIC}")
            return reply(405, "Method Not Allowed")
        if method in ("DESCRIBE", "SETUP") and path.rstrip("/") not in (self.path, self.path + "/trackID=0"):
            return reply(404, "Not Found")
        if method == "DESCRIBE":
            sdp = self._sdp()
            if sdp is None:
                return reply(503, "Service Unavailable")
            body = sdp
            extra.append(f"Content-Base: {self.url}/")
            return reply(200, "OK")
        sid = h.get("session", "").split(";")[0].strip()
        if method == "SETUP":
            tr = h.get("transport", "")
            fields = dict(f.partition("=")[::2] for f in tr.split(";"))
            sid = sid or f"{random.randrange(1 << 40):010x}"
            if "interleaved" in fields or tr.startswith("RTP/AVP/TCP"):
                ch = int((fields.get("interleaved") or "0-1").split("-")[0])
                session = _Session(sid, conn, "tcp", channel=ch)
                extra.append(f"Transport: RTP/AVP/TCP;unicast;interleaved={ch}-{ch + 1};ssrc={self.ssrc:08X}")
            elif "client_port" in fields:
                p = int(fields["client_port"].split("-")[0])
                session = _Session(sid, conn, "udp", dest=(conn.addr[0], p))
                extra.append(f"Transport: RTP/AVP;unicast;client_port={fields['client_port']};"
                             f"server_port={self.server_port}-{self.server_port + 1};ssrc={self.ssrc:08X}")
            else:
                return reply(461, "Unsupported Transport")
            with self._lock:
                self._sessions[sid] = session
                conn.sessions.append(session)
            extra.append(f"Session: {sid};timeout={SESSION_TIMEOUT_S}")
            return reply(200, "OK")
        with self._lock:
            found = self._sessions.get(sid)
        if found is None and method != "GET_PARAMETER":
            return reply(454, "Session Not Found")
        if found is not None:
            extra.append(f"Session: {sid}")
        if method == "PLAY" and found is not None:   # (PLAY without a session: 454 above)
            extra += ["Range: npt=0.000-", f"RTP-Info: url={self.url}/trackID=0;seq={found.seq}"]
            found.playing = True
            self.sessions_played += 1
        elif method == "TEARDOWN":
            with self._lock:
                self._sessions.pop(sid, None)
        return reply(200, "OK")


def serve(url: str) -> tuple[RTSPServer, str]:
    """An RTSP server at ``rtsp://HOST[:PORT]/PATH`` re-serving the MPEG-TS sent to the returned
    ``udp://`` URL (the fake vehicle's camera stream)."""
    u = urlparse(url)
    try:
        port = u.port if u.port is not None else 554
    except ValueError:
        port = None
    if u.scheme != "rtsp" or not u.hostname or port is None:
        raise ValueError(f"fake vehicle video {url!r}: expected rtsp://HOST[:PORT]/PATH")
    try:
        srv = RTSPServer(u.hostname, port, u.path or "/video")
    except OSError as exc:
        raise ValueError(f"fake vehicle video {url!r}: cannot listen on {u.hostname}:{port}: {exc}") from None
    return srv, f"udp://127.0.0.1:{srv.relay()}"
