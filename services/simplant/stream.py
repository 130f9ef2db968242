"""simplant's camera as a BlueROV2 streams it: H.264 over RTP, to UDP ports and over RTSP.

Owns the simulated vehicle's video server, the stand-in for BlueOS's camera manager:

- :class:`H264Encoder`: rendered frames to H.264 access units (libx264 through PyAV,
  ``[simplant]`` ``stream_preset`` / ``stream_crf`` / ``stream_gop``; no B-frames, SPS and
  PPS repeated before every IDR, as a camera's hardware encoder streams them);
- :class:`RtpPacketizer`: access units to RTP packets by RFC 6184 (single NAL unit packets
  and FU-A fragments, the marker bit on the last packet of a frame, a 90 kHz timestamp
  from the capture time), the payload format GStreamer's ``rtph264pay`` sends;
- :class:`RtspServer`: a small RTSP 1.0 server (RFC 2326: OPTIONS, DESCRIBE with an SDP,
  SETUP over TCP-interleaved or UDP unicast, PLAY, GET_PARAMETER / SET_PARAMETER as
  keep-alives, TEARDOWN) for any number of clients;
- :class:`CameraStreamer`: all of it behind one :meth:`~CameraStreamer.push` per frame,
  sending every packet to the configured RTP/UDP destinations (``simplant.stream_rtp``,
  e.g. the topside's port 5600) and to the RTSP clients (``simplant.stream_rtsp``).

The receiving side is common/rtp.py for RTP on a UDP port (tested against FFmpeg's RTP
muxer, an independent packetizer, in tests/test_rtp.py) and FFmpeg's for RTSP and SDP
(common/video.py, through PyAV): a stream vision reads from simplant is one it reads from a
real camera, and the other way round. Nothing here does I/O at import time.
"""

from __future__ import annotations

import base64
import contextlib
import logging
import random
import re
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
import numpy.typing as npt

from common.config import parse_hostport
from common.rtp import FU_A, NAL_AUD, NAL_PPS, NAL_SPS, PAYLOAD_TYPE, RTP_CLOCK_HZ
from common.rtp import RTP_HEADER as _RTP_HEADER

__all__ = [
    "RTP_CLOCK_HZ",
    "CameraStreamer",
    "EncodedFrame",
    "H264Encoder",
    "RtpPacketizer",
    "RtspServer",
    "nal_units",
    "sdp_text",
]

log = logging.getLogger("seaservo.simplant.stream")

#: Largest RTP packet sent (bytes, header included): fits an Ethernet MTU with IP/UDP.
MAX_RTP_PACKET = 1400
_START_CODE = re.compile(b"\x00\x00\x00\x01|\x00\x00\x01")

U8Array = npt.NDArray[np.uint8]


def nal_units(access_unit: bytes) -> list[bytes]:
    """Return the NAL units of an Annex-B byte stream (start codes removed, empty ones
    and the trailing zero bytes before a 4-byte start code dropped)."""
    return [nal for nal in _START_CODE.split(access_unit) if nal]


@dataclass(frozen=True, slots=True)
class EncodedFrame:
    """One encoded frame: the Annex-B ``data`` of its access unit, whether it is a
    ``keyframe`` (an IDR with its SPS and PPS), and the capture time ``t`` (monotonic s)."""

    data: bytes
    keyframe: bool
    t: float


class H264Encoder:
    """libx264 through PyAV: grey or BGR uint8 frames of ``width`` x ``height`` in,
    H.264 access units out (Annex-B, no B-frames, an IDR every ``gop`` frames).

    ``preset`` and ``crf`` are libx264's (``ultrafast`` / 23 cost ~2 ms per 640x480 frame
    of the simulated camera on the machine of docs/performance.md); ``tune=zerolatency``
    makes every frame leave at once (no lookahead, no frame threads).
    """

    def __init__(
        self, width: int, height: int, fps: float, gop: int, preset: str, crf: int
    ) -> None:
        import av  # PyAV: only the processes that stream pay for it

        self._av = av
        ctx: Any = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height = width, height
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = Fraction(1, RTP_CLOCK_HZ)
        ctx.framerate = Fraction(fps).limit_denominator(1000)
        ctx.options = {
            "preset": preset,
            "tune": "zerolatency",
            "crf": str(crf),
            "threads": "1",
            "x264-params": f"keyint={gop}:min-keyint={gop}:scenecut=0:bframes=0",
        }
        self._ctx = ctx
        self.width, self.height = width, height
        self.frames = 0

    def encode(self, image: U8Array, t: float) -> list[EncodedFrame]:
        """Encode ``image`` (grey (H, W) or BGR (H, W, 3) uint8) captured at ``t``
        (monotonic s); return the access units ready now (one with zerolatency)."""
        fmt = "gray" if image.ndim == 2 else "bgr24"
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format=fmt)
        frame.pts = round(t * RTP_CLOCK_HZ)
        out = []
        for packet in self._ctx.encode(frame):
            out.append(EncodedFrame(bytes(packet), bool(packet.is_keyframe), t))
        self.frames += 1
        return out


class RtpPacketizer:
    """RFC 6184 packetization (packetization-mode 1): one access unit -> RTP packets.

    Each NAL unit that fits in ``max_packet`` bytes is one single-NAL-unit packet; a larger
    one is split into FU-A fragments. The marker bit is set on the last packet of the
    access unit; the timestamp is the capture time in ``RTP_CLOCK_HZ`` units (mod 2^32)
    from a random origin; the sequence number starts at a random value, as RFC 3550 asks.
    """

    def __init__(self, ssrc: int | None = None, max_packet: int = MAX_RTP_PACKET) -> None:
        rng = random.SystemRandom()
        self.ssrc = rng.getrandbits(32) if ssrc is None else ssrc & 0xFFFFFFFF
        self.seq = rng.getrandbits(16)
        self._ts_origin = rng.getrandbits(32)
        self.max_payload = max_packet - _RTP_HEADER.size
        if self.max_payload < 16:
            raise ValueError(f"max_packet {max_packet} too small for RTP")
        self.sps: bytes = b""
        self.pps: bytes = b""

    def timestamp(self, t: float) -> int:
        """Return the RTP timestamp of capture time ``t`` (monotonic s)."""
        return (self._ts_origin + round(t * RTP_CLOCK_HZ)) & 0xFFFFFFFF

    def _header(self, marker: bool, ts: int) -> bytes:
        head = _RTP_HEADER.pack(
            0x80, (0x80 if marker else 0) | PAYLOAD_TYPE, self.seq, ts, self.ssrc
        )
        self.seq = (self.seq + 1) & 0xFFFF
        return head

    def packetize(self, access_unit: bytes, t: float) -> list[bytes]:
        """Return the RTP packets of one Annex-B access unit captured at ``t`` (s)."""
        nals = [n for n in nal_units(access_unit) if n[0] & 0x1F != NAL_AUD]
        ts = self.timestamp(t)
        out: list[bytes] = []
        for i, nal in enumerate(nals):
            last_nal = i == len(nals) - 1
            kind = nal[0] & 0x1F
            if kind == NAL_SPS:
                self.sps = nal
            elif kind == NAL_PPS:
                self.pps = nal
            if len(nal) <= self.max_payload:
                out.append(self._header(last_nal, ts) + nal)
                continue
            indicator = (nal[0] & 0xE0) | FU_A
            body = nal[1:]
            step = self.max_payload - 2
            for start in range(0, len(body), step):
                first, end = start == 0, start + step >= len(body)
                fu_header = (0x80 if first else 0) | (0x40 if end else 0) | kind
                chunk = body[start : start + step]
                out.append(
                    self._header(last_nal and end, ts) + bytes((indicator, fu_header)) + chunk
                )
        return out

    def sprop_parameter_sets(self) -> str:
        """Return the SDP ``sprop-parameter-sets`` (base64 SPS,PPS), "" before the first IDR."""
        if not (self.sps and self.pps):
            return ""
        return ",".join(base64.b64encode(n).decode("ascii") for n in (self.sps, self.pps))


def sdp_text(
    port: int, *, address: str = "0.0.0.0", control: str = "", sprop: str = "", name: str = ""
) -> str:
    """Return an SDP (RFC 4566) describing one H.264 RTP stream (payload type 96).

    ``port`` is the RTP port the receiver listens on (0 for RTSP, where SETUP decides),
    ``address`` the connection address, ``control`` the RTSP track URL (RFC 2326 C.1.1),
    ``sprop`` the base64 SPS and PPS (RFC 6184 8.1), optional: the stream repeats them
    in-band before every keyframe.
    """
    fmtp = "packetization-mode=1" + (f";sprop-parameter-sets={sprop}" if sprop else "")
    lines = [
        "v=0",
        f"o=- 0 0 IN IP4 {address}",
        f"s={name or 'seaservo camera'}",
        f"c=IN IP4 {address}",
        "t=0 0",
        f"m=video {port} RTP/AVP {PAYLOAD_TYPE}",
        f"a=rtpmap:{PAYLOAD_TYPE} H264/{RTP_CLOCK_HZ}",
        f"a=fmtp:{PAYLOAD_TYPE} {fmtp}",
    ]
    if control:
        lines.append(f"a=control:{control}")
    return "\r\n".join(lines) + "\r\n"


# ----------------------------------------------------------------------------- RTSP


@dataclass
class _Client:
    """One RTSP client connection and, after SETUP, how its packets go out."""

    sock: socket.socket
    addr: tuple[str, int]
    session: str = ""
    playing: bool = False
    channel: int = -1  # TCP-interleaved RTP channel, or -1 for UDP
    udp_to: tuple[str, int] | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class RtspServer:
    """A minimal RTSP server for one H.264 stream at ``rtsp://HOST:PORT/PATH``.

    Methods: OPTIONS, DESCRIBE (the SDP of :func:`sdp_text`), SETUP (``RTP/AVP/TCP``
    interleaved, or ``RTP/AVP`` UDP unicast to the client's ``client_port``), PLAY,
    GET_PARAMETER / SET_PARAMETER (keep-alive), TEARDOWN; anything else 501. A request for
    another path gets 404. :meth:`send` hands one RTP packet to every playing client; a
    client that cannot keep up (its socket buffer full for ``send_timeout_s``) is dropped,
    never the stream. ``sprop`` returns the current sprop-parameter-sets for DESCRIBE.
    """

    def __init__(
        self,
        host: str,
        port: int,
        path: str,
        sprop: Callable[[], str] = lambda: "",
        send_timeout_s: float = 0.5,
    ) -> None:
        self.path = "/" + path.strip("/")
        self._sprop = sprop
        self._send_timeout_s = send_timeout_s
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(8)
        self._listener.settimeout(0.2)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind((host, 0))
        self.host, self.port = self._listener.getsockname()[:2]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.counters: dict[str, int] = {"clients": 0, "dropped_clients": 0, "bad_requests": 0}
        self._thread = threading.Thread(target=self._accept_loop, name="rtsp-accept", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """Return the stream's RTSP URL."""
        return f"rtsp://{self.host}:{self.port}{self.path}"

    @property
    def playing(self) -> int:
        """Return the number of clients receiving the stream."""
        with self._lock:
            return sum(c.playing for c in self._clients)

    def send(self, packet: bytes) -> None:
        """Send one RTP packet to every playing client (never raises)."""
        with self._lock:
            clients = [c for c in self._clients if c.playing]
        for c in clients:
            try:
                if c.udp_to is not None:
                    self._udp.sendto(packet, c.udp_to)
                else:
                    frame = b"$" + bytes((c.channel,)) + struct.pack("!H", len(packet)) + packet
                    with c.lock:
                        c.sock.sendall(frame)
            except OSError as exc:
                self._drop(c, f"send failed: {exc}")

    def close(self) -> None:
        """Stop accepting, close every client (idempotent)."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            with contextlib.suppress(OSError):
                c.sock.close()
        with contextlib.suppress(OSError):
            self._udp.close()
        self._thread.join(timeout=2.0)

    # -- connections -------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.settimeout(self._send_timeout_s)
            client = _Client(sock, (str(addr[0]), int(addr[1])))
            with self._lock:
                self._clients.append(client)
                self.counters["clients"] += 1
            threading.Thread(
                target=self._serve, args=(client,), name="rtsp-client", daemon=True
            ).start()

    def _drop(self, c: _Client, why: str) -> None:
        with self._lock:
            if c not in self._clients:
                return
            self._clients.remove(c)
            if c.playing:
                self.counters["dropped_clients"] += 1
        log.info("rtsp: client %s:%d gone (%s)", *c.addr, why)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _serve(self, c: _Client) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = c.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as exc:
                self._drop(c, str(exc))
                return
            if not chunk:
                self._drop(c, "closed by the client")
                return
            buf += chunk
            while True:
                if buf[:1] == b"$":  # interleaved data from the client (RTCP): skip it
                    if len(buf) < 4:
                        break
                    n = struct.unpack("!H", buf[2:4])[0]
                    if len(buf) < 4 + n:
                        break
                    buf = buf[4 + n :]
                    continue
                end = buf.find(b"\r\n\r\n")
                if end < 0:
                    if len(buf) > 16384:
                        self.counters["bad_requests"] += 1
                        self._drop(c, "request too long")
                        return
                    break
                head, rest = buf[:end].decode("latin-1"), buf[end + 4 :]
                length = int(_header(head, "content-length") or 0)
                if len(rest) < length:
                    break
                buf = rest[length:]
                if not self._answer(c, head):
                    return

    def _answer(self, c: _Client, head: str) -> bool:
        """Answer one request; return False when the connection is done."""
        lines = head.split("\r\n")
        parts = lines[0].split(" ")
        cseq = _header(head, "cseq") or "0"
        if len(parts) != 3 or not parts[2].startswith("RTSP/"):
            self.counters["bad_requests"] += 1
            self._reply(c, cseq, "400 Bad Request")
            return True
        method, url = parts[0].upper(), parts[1]
        if method == "OPTIONS":
            public = "OPTIONS, DESCRIBE, SETUP, PLAY, TEARDOWN, GET_PARAMETER, SET_PARAMETER"
            self._reply(c, cseq, "200 OK", [f"Public: {public}"])
        elif method in ("GET_PARAMETER", "SET_PARAMETER"):
            self._reply(c, cseq, "200 OK", self._session_header(c))
        elif _path_of(url) not in (self.path, self.path + "/track0") and method != "TEARDOWN":
            self._reply(c, cseq, "404 Not Found")
        elif method == "DESCRIBE":
            base = url.rstrip("/") + "/"
            body = sdp_text(0, control="track0", sprop=self._sprop()).encode("ascii")
            self._reply(
                c,
                cseq,
                "200 OK",
                ["Content-Type: application/sdp", f"Content-Base: {base}"],
                body,
            )
        elif method == "SETUP":
            self._setup(c, cseq, _header(head, "transport") or "")
        elif method == "PLAY":
            if not c.session:
                self._reply(c, cseq, "455 Method Not Valid in This State")
            else:
                self._reply(c, cseq, "200 OK", [*self._session_header(c), "Range: npt=0.000-"])
                c.playing = True
        elif method == "TEARDOWN":
            self._reply(c, cseq, "200 OK", self._session_header(c))
            self._drop(c, "teardown")
            return False
        else:
            self._reply(c, cseq, "501 Not Implemented")
        return True

    def _setup(self, c: _Client, cseq: str, transport: str) -> None:
        c.session = c.session or f"{random.getrandbits(48):012x}"
        if "RTP/AVP/TCP" in transport.upper():
            m = re.search(r"interleaved=(\d+)(?:-(\d+))?", transport)
            c.channel = int(m.group(1)) if m else 0
            c.udp_to = None
            reply = f"RTP/AVP/TCP;unicast;interleaved={c.channel}-{c.channel + 1}"
        else:
            m = re.search(r"client_port=(\d+)(?:-(\d+))?", transport)
            if m is None:
                self._reply(c, cseq, "461 Unsupported Transport")
                return
            rtp = int(m.group(1))
            c.udp_to = (c.addr[0], rtp)
            udp_port = self._udp.getsockname()[1]
            reply = (
                f"RTP/AVP;unicast;client_port={rtp}-{rtp + 1};server_port={udp_port}-{udp_port + 1}"
            )
        self._reply(c, cseq, "200 OK", [f"Transport: {reply}", *self._session_header(c)])

    @staticmethod
    def _session_header(c: _Client) -> list[str]:
        return [f"Session: {c.session};timeout=60"] if c.session else []

    def _reply(
        self, c: _Client, cseq: str, status: str, headers: Sequence[str] = (), body: bytes = b""
    ) -> None:
        lines = [f"RTSP/1.0 {status}", f"CSeq: {cseq}", "Server: seaservo-simplant", *headers]
        if body:
            lines.append(f"Content-Length: {len(body)}")
        data = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body
        try:
            with c.lock:
                c.sock.sendall(data)
        except OSError as exc:
            self._drop(c, f"reply failed: {exc}")


def _header(head: str, name: str) -> str | None:
    """Return the value of header ``name`` (case-insensitive) in a request head, or None."""
    for line in head.split("\r\n")[1:]:
        key, sep, value = line.partition(":")
        if sep and key.strip().lower() == name:
            return value.strip()
    return None


def _path_of(url: str) -> str:
    """Return the path of an RTSP URL (``rtsp://host:port/path`` -> ``/path``)."""
    m = re.match(r"rtsps?://[^/]*(/[^?#]*)?", url)
    path = (m.group(1) if m else url) or "/"
    return "/" + path.strip("/")


# ----------------------------------------------------------------------------- the streamer


class CameraStreamer:
    """Encodes each pushed frame and sends its RTP packets to every configured output.

    ``rtp_to`` lists ``HOST:PORT`` UDP destinations (a BlueROV2 streams to the topside's
    5600); ``rtsp`` is ``HOST:PORT/PATH`` to serve, or "" for none. ``counters``: frames,
    keyframes, packets, bytes, send errors, and the encode time (``encode_us``).
    """

    def __init__(
        self,
        width: int,
        height: int,
        fps: float,
        *,
        gop: int,
        preset: str,
        crf: int,
        rtp_to: Sequence[str] = (),
        rtsp: str = "",
    ) -> None:
        self.encoder = H264Encoder(width, height, fps, gop, preset, crf)
        self.packetizer = RtpPacketizer()
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.setblocking(False)
        self.destinations = [parse_hostport(d, "simplant.stream_rtp entry") for d in rtp_to]
        self.rtsp: RtspServer | None = None
        if rtsp:
            hostport, _, path = rtsp.partition("/")
            host, port = parse_hostport(hostport, "simplant.stream_rtsp")
            self.rtsp = RtspServer(
                host, port, path or "video", self.packetizer.sprop_parameter_sets
            )
        self.counters: dict[str, int] = {
            "frames": 0,
            "keyframes": 0,
            "packets": 0,
            "bytes": 0,
            "send_errors": 0,
            "encode_us": 0,
        }

    def push(self, image: U8Array, t: float) -> None:
        """Encode ``image`` captured at ``t`` (monotonic s) and send it (never raises on
        the network side: a full socket buffer or an unreachable port is counted)."""
        start = time.perf_counter()
        frames = self.encoder.encode(image, t)
        self.counters["encode_us"] += round(1e6 * (time.perf_counter() - start))
        for f in frames:
            self.counters["frames"] += 1
            self.counters["keyframes"] += int(f.keyframe)
            for packet in self.packetizer.packetize(f.data, f.t):
                self.counters["packets"] += 1
                self.counters["bytes"] += len(packet)
                for dest in self.destinations:
                    try:
                        self._udp.sendto(packet, dest)
                    except OSError:
                        self.counters["send_errors"] += 1
                if self.rtsp is not None:
                    self.rtsp.send(packet)

    def close(self) -> None:
        """Close the sockets and the RTSP server (idempotent)."""
        if self.rtsp is not None:
            self.rtsp.close()
            self.rtsp = None
        with contextlib.suppress(OSError):
            self._udp.close()
