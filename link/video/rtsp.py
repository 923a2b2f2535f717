"""A minimal RTSP client (RFC 2326) for H.264 cameras: the RTP it receives goes through the same
pinning, depacketizing and decoding as an ``rtp://`` source (``link.video.source``).

OPTIONS, DESCRIBE (the SDP's H.264 payload type, control URL and ``sprop-parameter-sets``),
SETUP (UDP unicast on a socket of our own, or TCP interleaved on the control connection), PLAY,
GET_PARAMETER keep-alives at half the session timeout, TEARDOWN on close. Authentication
from the URL's ``user:password@``: Digest (RFC 7616, which RFC 2326 takes from HTTP: MD5 or
SHA-256, their ``-sess`` forms, ``qop="auth"`` with a client nonce and a nonce count, the
server's ``opaque`` echoed), preferred whenever the camera offers it; Basic sends the password
in the clear with every request, so it is refused unless the URL says ``?auth=basic``. The
challenges are parsed as RFC 7235 writes them (several in one header or in several headers,
quoted values with commas and escapes). Every request has a timeout: a server that refuses,
never answers or stops streaming raises ``RTSPError`` saying which, never a hang.
"""
from __future__ import annotations

import base64
import hashlib
import os
import re
import select
import socket
import struct
import time
from urllib.parse import parse_qs, urlencode, urlparse, urlunparse

from link.video.rtp import parse_sdp_payload_type

DEFAULT_PORT = 554
MAX_HEADER = 64 << 10  # bytes of an RTSP response header
TRANSPORTS = ("udp", "tcp")
MAX_SPROP = 8192  # characters of an SDP's sprop-parameter-sets (H.264's SPS and PPS: tens of bytes each)


class RTSPError(OSError):
    """An RTSP session could not be opened or was lost; the message says what happened."""


AUTHS = ("digest", "basic")  # ?auth=: what TagNav may answer a camera's challenge with


def split_rtsp_uri(uri: str) -> tuple[str, str, tuple[str, int], str | None, str | None]:
    """(URL sent to the camera, transport, (host, port), user, password) of an
    ``rtsp://[USER:PASS@]HOST[:PORT]/PATH[?transport=udp|tcp][&auth=digest|basic]`` source; the
    ``transport`` and ``auth`` query parameters are ours and removed, any other goes to the camera."""
    u = urlparse(uri)
    try:
        port = u.port or DEFAULT_PORT
    except ValueError:
        port = None
    if u.scheme != "rtsp" or not u.hostname or port is None:
        raise ValueError(f"video uri {uri!r}: expected rtsp://HOST[:PORT]/PATH (port 1..65535)")
    query = parse_qs(u.query, keep_blank_values=True)
    transport = (query.pop("transport", ["udp"])[0] or "udp").lower()
    if transport not in TRANSPORTS:
        raise ValueError(f"video uri {uri!r}: transport={transport!r}, expected udp or tcp")
    auth_option(uri)
    query.pop("auth", None)
    netloc = u.hostname if u.port is None else f"{u.hostname}:{u.port}"
    url = urlunparse(("rtsp", netloc, u.path or "/", u.params, urlencode(query, doseq=True), ""))
    return url, transport, (u.hostname, port), u.username, u.password


def auth_option(uri: str) -> str:
    """``?auth=`` of an rtsp:// URI: ``digest`` (the default: Digest only) or ``basic`` (Basic
    allowed too, for a camera that offers nothing else on a network the user trusts)."""
    values = parse_qs(urlparse(uri).query, keep_blank_values=True).get("auth", ["digest"])
    auth = (values[0] or "digest").lower()
    if auth not in AUTHS:
        raise ValueError(f"video uri {uri!r}: auth={values[0]!r}, expected digest (the default) or basic "
                         f"(allows Basic authentication, which sends the password in the clear)")
    return auth


# RFC 7235 section 2.1 / RFC 7230 section 3.2.6: challenge = auth-scheme [ 1*SP ( token68 / #auth-param ) ],
# auth-param = token BWS "=" BWS ( token / quoted-string )
_TOKEN = r"[!#$%&'*+\-.^_`|~0-9A-Za-z]+"
_QUOTED = r'"(?:[^"\\]|\\.)*"'
_PARAM = re.compile(rf"\s*({_TOKEN})\s*=\s*({_QUOTED}|{_TOKEN})\s*(?:,|$)")
_SCHEME = re.compile(rf"\s*,?\s*({_TOKEN})(?:\s+|$)")


def parse_challenges(header: str) -> list[tuple[str, dict[str, str]]]:
    """The challenges of a WWW-Authenticate value (several may share one header, comma
    separated) as [(scheme in lower case, {parameter in lower case: value unquoted})]; a quoted
    value keeps its commas and loses its backslash escapes. ValueError if it does not parse."""
    out: list[tuple[str, dict[str, str]]] = []
    i, n = 0, len(header)
    while i < n:
        if not header[i:].strip(" \t,"):
            break
        m = _SCHEME.match(header, i)
        if m is None:
            raise ValueError(f"WWW-Authenticate {header[:120]!r}: no scheme at character {i}")
        scheme, i, params = m.group(1).lower(), m.end(), {}
        while i < n:
            p = _PARAM.match(header, i)
            # the next challenge starts with a scheme that is not followed by '='
            if p is None:
                break
            v = p.group(2)
            if v.startswith('"'):
                v = re.sub(r"\\(.)", r"\1", v[1:-1])
            params[p.group(1).lower()] = v
            i = p.end()
        if i < n and not params:  # a token68 (Basic's old form, or garbage): up to the next comma
            j = header.find(",", i)
            i = n if j < 0 else j
        out.append((scheme, params))
    return out


_DIGEST_HASHES = {"md5": hashlib.md5, "md5-sess": hashlib.md5, "sha-256": hashlib.sha256,
                  "sha-256-sess": hashlib.sha256}


def _quote(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def digest_authorization(params: dict[str, str], user: str, password: str, method: str, uri: str,
                         nc: int, cnonce: str) -> str:
    """The ``Authorization: Digest ...`` value for a challenge's parameters (RFC 7616 section
    3.4: MD5 / SHA-256 and their -sess forms; qop ``auth``, else ``auth-int`` over the empty body
    of an RTSP request, else RFC 2069's form without qop). ValueError for an algorithm it has not."""
    algorithm = params.get("algorithm", "MD5")
    h = _DIGEST_HASHES.get(algorithm.lower())
    if h is None:
        raise ValueError(f"Digest algorithm {algorithm!r}, expected one of MD5, MD5-sess, SHA-256, SHA-256-sess")

    def H(text: str) -> str:
        return h(text.encode("utf-8")).hexdigest()

    realm, nonce = params.get("realm", ""), params.get("nonce", "")
    qops = [q.strip().lower() for q in params.get("qop", "").split(",") if q.strip()]
    qop = "auth" if "auth" in qops else ("auth-int" if "auth-int" in qops else None)
    ha1 = H(f"{user}:{realm}:{password}")
    if algorithm.lower().endswith("-sess"):
        ha1 = H(f"{ha1}:{nonce}:{cnonce}")
    ha2 = H(f"{method}:{uri}" + (f":{H('')}" if qop == "auth-int" else ""))
    fields = [f"username={_quote(user)}", f"realm={_quote(realm)}", f"nonce={_quote(nonce)}", f"uri={_quote(uri)}"]
    if qop is None:
        response = H(f"{ha1}:{nonce}:{ha2}")
    else:
        response = H(f"{ha1}:{nonce}:{nc:08x}:{cnonce}:{qop}:{ha2}")
        fields += [f"qop={qop}", f"nc={nc:08x}", f"cnonce={_quote(cnonce)}"]
    fields.append(f"response={_quote(response)}")
    if "algorithm" in params:
        fields.append(f"algorithm={algorithm}")
    if "opaque" in params:
        fields.append(f"opaque={_quote(params['opaque'])}")
    return "Digest " + ", ".join(fields)


def _sdp_fmtp(sdp: str, pt: int) -> dict[str, str]:
    for line in sdp.splitlines():
        line = line.strip()
        if line.startswith(f"a=fmtp:{pt} "):
            return {k.strip().lower(): v.strip() for k, _, v in
                    (p.partition("=") for p in line.split(" ", 1)[1].split(";")) if k.strip()}
    return {}


def sprop_annexb(value: str) -> bytes:
    """``sprop-parameter-sets`` (base64 SPS,PPS,...) as Annex-B bytes; undecodable parts skipped.

    ValueError above MAX_SPROP characters: a camera's SPS and PPS take tens of bytes each, and
    the Annex-B result goes before every key frame that comes without them."""
    if len(value) > MAX_SPROP:
        raise ValueError(f"sprop-parameter-sets of {len(value)} characters in {value.count(',') + 1} parts, "
                         f"above {MAX_SPROP}: not a camera's SPS and PPS")
    out = []
    for part in value.split(","):
        part = part.strip()
        try:
            nal = base64.b64decode(part + "=" * (-len(part) % 4), validate=True)
        except ValueError:
            continue
        if nal:
            out.append(b"\x00\x00\x00\x01" + nal)
    return b"".join(out)


def _resolve(control: str | None, base: str) -> str:
    if control is None or control == "*":
        return base
    if "://" in control:
        return control
    return base.rstrip("/") + "/" + control


def sdp_controls(sdp: str, base: str) -> tuple[str, str]:
    """(session URL for PLAY, URL of the first video media for SETUP) of an SDP (RFC 2326
    appendix C.1.1: ``a=control`` relative to the Content-Base, ``*`` the base itself)."""
    section, session, video = "session", None, None
    for line in sdp.splitlines():
        line = line.strip()
        if line.startswith("m="):
            section = "video" if line.startswith("m=video") and video is None and section != "done" else \
                ("done" if section == "video" else "other")
        elif line.startswith("a=control:"):
            if section == "session":
                session = line[10:].strip()
            elif section == "video":
                video = line[10:].strip()
    return _resolve(session, base), _resolve(video, base)


class RTSPClient:
    """One RTSP session. ``open()`` plays it; ``recv(timeout)`` -> (RTP packet, source address)
    or ``socket.timeout``; ``close()``. ``transport``: "udp" or "tcp" (interleaved)."""

    def __init__(self, uri: str, timeout: float = 2.0, rcvbuf: int = 8 << 20, silence_s: float = 5.0):
        self.uri = uri
        self.url, self.transport, self.address, self._user, self._password = split_rtsp_uri(uri)
        self.timeout = float(timeout)
        self.rcvbuf = rcvbuf
        self.silence_s = float(silence_s)
        self.payload_type: int | None = None
        self.sprop = b""  # SPS/PPS of the SDP, Annex-B
        self.server_ip: str | None = None
        self.session: str | None = None
        self.session_timeout = 60.0
        self._cseq = 0
        self._tcp: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._buf = b""
        self._auth: tuple[str, dict] | None = None
        self._allow_basic = auth_option(uri) == "basic"
        self._nc = 0            # Digest nonce count: requests sent with the current nonce
        self._cnonce = ""
        self._control = self._aggregate = self.url
        self._last_keepalive = 0.0
        self._last_rtp = 0.0
        self._rtp_channel = 0

    def _conn(self) -> socket.socket:
        """The control connection (open from ``open()`` to ``close()``)."""
        if self._tcp is None:
            raise RTSPError(f"RTSP {self.url}: not connected")
        return self._tcp

    # -- requests --------------------------------------------------------------------------
    def _read_exact(self, n: int, deadline: float) -> bytes:
        while len(self._buf) < n:
            self._fill(deadline)
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _fill(self, deadline: float) -> None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise socket.timeout()
        conn = self._conn()
        conn.settimeout(left)
        try:
            chunk = conn.recv(65536)
        except socket.timeout:
            raise
        except OSError as exc:
            raise RTSPError(f"RTSP {self.url}: connection lost: {exc}") from exc
        if not chunk:
            raise RTSPError(f"RTSP {self.url}: the server closed the connection")
        self._buf += chunk

    def _read_response(self, deadline: float, what: str) -> tuple[int, dict, str, list[bytes]]:
        """(status, headers, body, interleaved packets met on the way)."""
        packets: list[bytes] = []
        while True:
            try:
                while self._buf[:1] == b"$":
                    frame = self._read_exact(4, deadline)
                    n = struct.unpack_from("!H", frame, 2)[0]
                    pkt = self._read_exact(n, deadline)
                    if frame[1] == self._rtp_channel:
                        packets.append(pkt)
                end = self._buf.find(b"\r\n\r\n")
                if end >= 0 and not self._buf.startswith(b"$"):
                    break
                if len(self._buf) > MAX_HEADER:
                    raise RTSPError(f"RTSP {self.url}: {what}: {len(self._buf)} bytes without the end of an "
                                    f"RTSP header")
                self._fill(deadline)
            except socket.timeout:
                raise RTSPError(f"RTSP {self.url}: no answer to {what} within {self.timeout:g} s") from None
        head, self._buf = self._buf[:end].decode("latin-1"), self._buf[end + 4:]
        lines = head.split("\r\n")
        parts = lines[0].split(" ", 2)
        if len(parts) < 2 or not parts[0].startswith("RTSP/") or not parts[1].isdigit():
            raise RTSPError(f"RTSP {self.url}: {what}: not an RTSP response: {lines[0][:80]!r}")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            k, _, v = line.partition(":")
            k = k.strip().lower()
            # a header given twice is one comma-separated list (RFC 7230 section 3.2.2): a camera
            # offering Basic and Digest often sends one WWW-Authenticate each
            headers[k] = f"{headers[k]}, {v.strip()}" if k in headers else v.strip()
        n = self._length(headers.get("content-length", "0"), what)
        try:
            body = self._read_exact(n, deadline).decode("utf-8", "replace")
        except socket.timeout:
            raise RTSPError(f"RTSP {self.url}: {what}: the answer's body did not arrive within "
                            f"{self.timeout:g} s") from None
        return int(parts[1]), headers, body, packets

    def _length(self, value: str, what: str) -> int:
        """A Content-Length: a number of bytes up to 1 MiB (a session description is a few hundred)."""
        value = value.strip() or "0"
        if not value.isdigit() or int(value) > 1 << 20:
            raise RTSPError(f"RTSP {self.url}: {what}: Content-Length {value[:20]!r}, expected 0 to 1048576 bytes")
        return int(value)

    def _authorization(self, method: str, url: str) -> list[str]:
        if self._auth is None:
            return []
        scheme, p = self._auth
        user, pw = self._user or "", self._password or ""
        if scheme == "basic":
            return ["Authorization: Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()]
        self._nc += 1
        return ["Authorization: " + digest_authorization(p, user, pw, method, url, self._nc, self._cnonce)]

    def _choose_auth(self, header: str, method: str) -> None:
        """Take the best challenge TagNav may answer: Digest (SHA-256 before MD5), Basic only if
        the URL allows it; RTSPError naming what the camera offered otherwise."""
        try:
            challenges = parse_challenges(header)
        except ValueError as exc:
            raise RTSPError(f"RTSP {self.url}: {method}: {exc}") from None
        digests = [p for scheme, p in challenges if scheme == "digest" and
                   p.get("algorithm", "MD5").lower() in _DIGEST_HASHES and "nonce" in p]
        digests.sort(key=lambda p: 0 if p.get("algorithm", "MD5").lower().startswith("sha-256") else 1)
        if digests:
            self._auth = ("digest", digests[0])
            self._nc, self._cnonce = 0, base64.b64encode(os.urandom(12)).decode()
            return
        offered = ", ".join(sorted({scheme.capitalize() for scheme, _ in challenges})) or "nothing"
        if any(scheme == "basic" for scheme, _ in challenges):
            if self._allow_basic:
                self._auth = ("basic", {})
                return
            raise RTSPError(f"RTSP {self.url}: {method}: the camera asks for Basic authentication, which sends "
                            f"the password in the clear with every request: refused (set the camera to Digest, "
                            f"or add ?auth=basic to the URL on a network you trust)")
        raise RTSPError(f"RTSP {self.url}: {method}: the camera asks for {offered} authentication; TagNav answers "
                        f"Digest (MD5, SHA-256) and, with ?auth=basic, Basic")

    def request(self, method: str, url: str, headers: list[str] | None = None,
                expect_ok: bool = True) -> tuple[int, dict, str]:
        for attempt in range(2):
            self._cseq += 1
            lines = [f"{method} {url} RTSP/1.0", f"CSeq: {self._cseq}", "User-Agent: TagNav"]
            lines += list(headers or []) + self._authorization(method, url)
            if self.session:
                lines.append(f"Session: {self.session}")
            try:
                self._conn().sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
            except OSError as exc:
                raise RTSPError(f"RTSP {self.url}: {method}: cannot send: {exc}") from exc
            code, h, body, _ = self._read_response(time.monotonic() + self.timeout, method)
            # the first challenge, or a new nonce (a Digest nonce gone stale): answered once
            if code == 401 and attempt == 0 and self._user is not None and "www-authenticate" in h:
                self._choose_auth(h["www-authenticate"], method)
                continue
            break
        if expect_ok and code != 200:
            hint = " (give user:password@ in the URL)" if code == 401 and self._user is None else ""
            raise RTSPError(f"RTSP {self.url}: {method} answered {code}{hint}")
        return code, h, body

    # -- the session -----------------------------------------------------------------------
    def open(self) -> "RTSPClient":
        host, port = self.address
        try:
            self._tcp = socket.create_connection((host, port), timeout=self.timeout)
        except socket.timeout:
            raise RTSPError(f"RTSP {self.url}: cannot connect to {host}:{port}: no answer within "
                            f"{self.timeout:g} s") from None
        except OSError as exc:
            raise RTSPError(f"RTSP {self.url}: cannot connect to {host}:{port}: {exc.strerror or exc}") from None
        self._tcp.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.server_ip = self._tcp.getpeername()[0]
        try:
            self._setup()
        except BaseException:
            self.close(teardown=False)
            raise
        return self

    def _setup(self) -> None:
        self.request("OPTIONS", self.url, expect_ok=False)
        _, h, sdp = self.request("DESCRIBE", self.url, ["Accept: application/sdp"])
        try:
            self.payload_type = parse_sdp_payload_type(sdp, f"RTSP {self.url}: DESCRIBE")
        except (ValueError, IndexError) as exc:
            offered = sorted({line.split(None, 1)[1].strip() for line in sdp.splitlines()
                              if line.startswith("a=rtpmap:") and len(line.split(None, 1)) == 2})
            listed = f"; the camera offers {', '.join(offered)[:200]}" if offered else ""
            raise RTSPError((f"RTSP {self.url}: DESCRIBE: {exc}" if isinstance(exc, IndexError) else str(exc))
                            + listed) from None
        if not 0 <= self.payload_type <= 127:
            raise RTSPError(f"RTSP {self.url}: DESCRIBE: H.264 on RTP payload type {self.payload_type}, "
                            f"expected 0..127")
        try:
            self.sprop = sprop_annexb(_sdp_fmtp(sdp, self.payload_type).get("sprop-parameter-sets", ""))
        except ValueError as exc:
            raise RTSPError(f"RTSP {self.url}: DESCRIBE: {exc}") from None
        base = h.get("content-base") or h.get("content-location") or self.url
        self._aggregate, self._control = sdp_controls(sdp, base)
        if self.transport == "udp":
            self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            self._udp.bind((self._conn().getsockname()[0], 0))
            p = self._udp.getsockname()[1]
            transport = f"RTP/AVP;unicast;client_port={p}-{p + 1}"
        else:
            transport = "RTP/AVP/TCP;unicast;interleaved=0-1"
        _, h, _ = self.request("SETUP", self._control, [f"Transport: {transport}"])
        session = h.get("session", "")
        if not session:
            raise RTSPError(f"RTSP {self.url}: SETUP answered without a Session header")
        self.session, _, rest = session.partition(";")
        self.session = self.session.strip()
        if "timeout=" in rest:
            try:
                self.session_timeout = max(2.0, float(rest.split("timeout=")[1].split(";")[0]))
            except ValueError:
                pass
        answered = h.get("transport", "")
        if self.transport == "tcp" and "interleaved=" in answered:
            try:
                self._rtp_channel = int(answered.split("interleaved=")[1].split("-")[0].split(";")[0])
            except ValueError:
                pass
        self.request("PLAY", self._aggregate, ["Range: npt=0.000-"])
        self._last_keepalive = self._last_rtp = time.monotonic()

    def recv(self, timeout: float) -> tuple[bytes, tuple]:
        """The next RTP packet and where it came from; ``socket.timeout`` after ``timeout`` s."""
        now = time.monotonic()
        if now - self._last_keepalive > self.session_timeout / 2:
            self._keepalive()
        if now - self._last_rtp > self.silence_s:
            raise RTSPError(f"RTSP {self.url}: no RTP for {self.silence_s:g} s")
        if self.transport == "udp":
            udp, tcp = self._udp, self._conn()
            if udp is None:
                raise RTSPError(f"RTSP {self.url}: no RTP socket (SETUP did not run)")
            r, _, _ = select.select([udp, tcp], [], [], timeout)
            if tcp in r:  # a keep-alive answer, or the server went away
                try:
                    chunk = tcp.recv(65536)
                except OSError as exc:
                    raise RTSPError(f"RTSP {self.url}: connection lost: {exc}") from exc
                if not chunk:
                    raise RTSPError(f"RTSP {self.url}: the server closed the connection")
                self._buf = b""  # only keep-alive answers come on it while playing
            if udp not in r:
                raise socket.timeout()
            data, addr = udp.recvfrom(65536)
            self._last_rtp = time.monotonic()
            return data, addr
        deadline = time.monotonic() + timeout
        while True:
            while self._buf and self._buf[:1] != b"$":  # a keep-alive answer: skip it
                end = self._buf.find(b"\r\n\r\n")
                if end < 0:
                    if len(self._buf) > MAX_HEADER:
                        raise RTSPError(f"RTSP {self.url}: {len(self._buf)} bytes that are neither RTP nor an "
                                        f"RTSP answer")
                    self._fill(deadline)
                    continue
                head = self._buf[:end].decode("latin-1").lower()
                n = self._length(head.split("content-length:")[1].split("\r\n")[0] if "content-length:" in head
                                 else "0", "a keep-alive answer")
                self._read_exact(end + 4 + n, deadline)
            # take a packet only once it is whole: a timeout half-way leaves the buffer as it was
            while len(self._buf) < 4 or len(self._buf) < 4 + struct.unpack_from("!H", self._buf, 2)[0]:
                self._fill(deadline)
            n = struct.unpack_from("!H", self._buf, 2)[0]
            channel, pkt, self._buf = self._buf[1], self._buf[4:4 + n], self._buf[4 + n:]
            if channel == self._rtp_channel:
                self._last_rtp = time.monotonic()
                return pkt, (self.server_ip, self.address[1])

    def _keepalive(self) -> None:
        self._last_keepalive = time.monotonic()
        self._cseq += 1
        lines = [f"GET_PARAMETER {self.url} RTSP/1.0", f"CSeq: {self._cseq}", f"Session: {self.session}"]
        lines += self._authorization("GET_PARAMETER", self.url)
        try:
            self._conn().sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        except OSError as exc:
            raise RTSPError(f"RTSP {self.url}: keep-alive: {exc}") from exc

    def close(self, teardown: bool = True) -> None:
        if self._tcp is not None:
            if teardown and self.session:
                self._cseq += 1
                try:
                    self._tcp.sendall((f"TEARDOWN {self.url} RTSP/1.0\r\nCSeq: {self._cseq}\r\n"
                                       f"Session: {self.session}\r\n\r\n").encode("latin-1"))
                except OSError:
                    pass
            self._tcp.close()
            self._tcp = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None
