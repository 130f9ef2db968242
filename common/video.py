"""A camera that streams H.264 all the time, read so that vision can sleep between wakes.

Shared by vision (its frame source) and the recorder (the pilot's live view on the
topside). Owns :class:`StreamSource`: one persistent connection per mission to an RTSP URL
(``rtsp://...``, BlueOS's camera manager on the vehicle) or to an RTP/H.264 stream on a UDP
port (``rtp://HOST:PORT``, what a BlueROV2 sends to the topside's port 5600, described by
received here, common/rtp.py; or ``sdp:PATH``, a user's SDP file, through FFmpeg), through
PyAV (FFmpeg's RTSP client and RTP depacketizer for ``rtsp://`` and ``sdp:``, its H.264
decoder for all).

Power-down that survives a stream. A receiver thread reads the compressed packets as they
arrive and keeps only those since the last keyframe (the group of pictures that the next
decode needs: an IDR and the P-frames that refer to it). It never decodes. At a wake,
:meth:`StreamSource.latest` decodes that burst on the caller's thread, from the keyframe to
the newest packet, and returns the newest frame; while vision stays awake it decodes only
the packets that came since. Asleep, the cost is the receive path of a few kB/s; awake,
the decode of one group at most (bench/bench_stream.py measures both, and the latency).

Capture times. RTP timestamps tell how far apart two frames were taken, not when. The
receiver anchors them to its monotonic clock by the smallest arrival delay it has seen
(``offset = min(arrival - pts)``, reset at every connection), and ``stream.latency_s``
is that smallest delay from exposure to the arrival of a frame's last packet (encoder,
network): ``capture = pts + offset - stream.latency_s - hold``. ``hold`` is what the
receiver adds itself: 0 for ``rtp://`` (a frame is complete at its marker bit), one frame
interval (the median RTP timestamp step) through FFmpeg, whose H.264 parser holds a frame
until the next one begins.

A stream that stops (no packet for ``stream.timeout_s``), refuses the connection or
sends garbage is closed and reopened with an exponential backoff between
``vision.reconnect_min_s`` and ``vision.reconnect_max_s`` (an ``rtp://`` port stays bound:
the stream is counted lost and found again when packets return; only a failed bind backs
off); every loss, reconnect, corrupt packet, decode error and frame of the wrong size is
counted (``counters``) and the current problem is in :attr:`StreamSource.problem`.
Nothing raises into the caller. Nothing here does I/O at import time.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import re
import select
import socket
import statistics
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common.rtp import NAL_IDR, NAL_SPS, RTP_CLOCK_HZ, H264Depacketizer, keyframe_start
from common.sockets import grow_receive_buffer

__all__ = ["DecodedFrame", "StreamSettings", "StreamSource", "is_stream_spec", "rtp_sdp"]

log = logging.getLogger("seaservo.vision.stream")

U8Array = npt.NDArray[np.uint8]

#: Longest group of pictures kept while asleep (packets): a stream without keyframes
#: must not grow the buffer without bound (the buffer is dropped and counted).
MAX_GOP_PACKETS = 1200
#: Packets over which the arrival - pts offset is minimised (about a minute at 15 fps).
_OFFSET_WINDOW = 900
#: Timestamp steps over which the frame interval is taken (FFmpeg's parser hold).
_INTERVAL_WINDOW = 31
#: Socket receive buffer asked for an ``rtp://`` port (bytes): a few keyframes.
_RTP_RCVBUF = 1 << 20
#: Longest blocking receive (s): how soon a closed source's receiver notices.
_RTP_POLL_S = 0.5
#: An rtp:// caller counts as awake this long after it last asked (s), or until it says it
#: rests (:meth:`StreamSource.rest`): the receiver then takes each datagram as it comes;
#: asleep, it drains the port every 0.05-1 s, as long as a fifth of the socket's buffer
#: lasts at the stream's rate (a wake of the receiver costs ~0.3 ms of CPU here: at 4
#: wakes a s it was 2/3 of the asleep cost, bench_stream), and keeps the datagrams raw.
_AWAKE_HOLD_S = 1.0
_RTP_DRAIN_MIN_S, _RTP_DRAIN_MAX_S = 0.05, 1.0
_RTP_FILL = 0.2
#: Most raw datagrams kept while asleep (a stream without keyframes: dropped, counted).
_MAX_RAW_DATAGRAMS = 8 * 1200
#: SO_TIMESTAMPNS (asm-generic/socket.h; Python's socket module does not name it).
_SO_TIMESTAMPNS = 35


def is_stream_spec(spec: str) -> bool:
    """Return whether ``spec`` names a network stream (``rtsp://``, ``rtp://``, ``sdp:``)."""
    return spec.startswith(("rtsp://", "rtsps://", "rtp://", "sdp:"))


def rtp_sdp(host: str, port: int) -> str:
    """Return the SDP of an RTP/H.264 stream (payload type 96, 90 kHz) received on UDP
    ``port``, sent from ``host`` (0.0.0.0: from anyone) — the QGroundControl "UDP h.264
    video" setting of a BlueROV2 (port 5600), which carries no SDP of its own."""
    return (
        "v=0\r\n"
        f"o=- 0 0 IN IP4 {host}\r\n"
        "s=seaservo rtp input\r\n"
        f"c=IN IP4 {host}\r\n"
        "t=0 0\r\n"
        f"m=video {port} RTP/AVP 96\r\n"
        "a=rtpmap:96 H264/90000\r\n"
        "a=fmtp:96 packetization-mode=1\r\n"
    )


@dataclass(frozen=True)
class StreamSettings:
    """How to read a stream (from ``[stream]``): ``timeout_s`` without a packet means the
    stream is lost; reconnect backoff ``reconnect_min_s`` .. ``reconnect_max_s`` (s);
    ``latency_s`` the exposure-to-arrival delay (s); ``rtsp_transport`` "tcp" or "udp"."""

    timeout_s: float = 2.0
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 10.0
    latency_s: float = 0.0
    rtsp_transport: str = "tcp"
    rtp_receiver: str = "seaservo"

    @classmethod
    def from_config(cls, stream: Any) -> StreamSettings:
        """Return the settings of the ``[stream]`` section ``stream``."""
        return cls(
            timeout_s=stream.timeout_s,
            reconnect_min_s=stream.reconnect_min_s,
            reconnect_max_s=stream.reconnect_max_s,
            latency_s=stream.latency_s,
            rtsp_transport=stream.rtsp_transport,
            rtp_receiver=stream.rtp_receiver,
        )


@dataclass(frozen=True)
class DecodedFrame:
    """A decoded frame: ``image`` grey uint8 (H, W), ``capture`` its exposure time
    (monotonic s, see the module docstring), ``arrival`` when its packet came (monotonic
    s), ``seq`` the packet's number since the source started, ``decoded`` how many packets
    were decoded to produce it, ``damaged`` whether a packet it depends on (back to its
    keyframe) was corrupt or incomplete: what the decoder concealed may be wrong."""

    image: U8Array
    capture: float
    arrival: float
    seq: int
    decoded: int
    damaged: bool = False


@dataclass
class _Packet:
    packet: Any  # av.Packet from FFmpeg, or an access unit's bytes (kept compressed)
    seq: int
    arrival: float
    pts_s: float
    corrupt: bool = False


class StreamSource:
    """One persistent H.264 stream (see the module docstring); :meth:`close` ends it.

    ``spec`` is ``rtsp://...``, ``rtp://HOST:PORT`` or ``sdp:PATH``. ``width`` and
    ``height`` are the frame size the estimator expects: a frame of another size is
    counted (``wrong_size``) and returned as it is, so that the estimator refuses it with
    its reason. ``clock`` returns monotonic s (tests).
    """

    def __init__(
        self,
        spec: str,
        settings: StreamSettings,
        width: int,
        height: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        import av  # PyAV only where a stream is read

        self._av = av
        self.spec = spec
        self.settings = settings
        self.width, self.height = width, height
        self.clock = clock
        self.transport = "rtsp" if spec.startswith(("rtsp://", "rtsps://")) else "rtp-h264"
        self._sdp_dir: tempfile.TemporaryDirectory[str] | None = None
        rtp = _rtp_address(spec) if spec.startswith("rtp://") else None
        if rtp is not None and settings.rtp_receiver == "ffmpeg":
            # FFmpeg reads the port through an SDP of its own (a BlueROV2 sends none)
            self._sdp_dir = tempfile.TemporaryDirectory(prefix="seaservo-rtp-")
            sdp = Path(self._sdp_dir.name) / "stream.sdp"
            sdp.write_text(rtp_sdp(*rtp), encoding="ascii")
            spec_open, rtp = f"sdp:{sdp}", None
        else:
            spec_open = spec
        self._rtp_addr = rtp
        #: who depacketizes: "seaservo" (common/rtp.py, rtp://) or "ffmpeg" (rtsp://, sdp:,
        #: and rtp:// with stream.rtp_receiver = "ffmpeg")
        self.receiver = "seaservo" if self._rtp_addr is not None else "ffmpeg"
        self.url, self.options = ("", {}) if self._rtp_addr else self._open_args(spec_open)
        self.counters: dict[str, int] = {
            "connects": 0,
            "connect_failures": 0,
            "losses": 0,
            "packets": 0,
            "keyframes": 0,
            "bytes": 0,
            "corrupt_packets": 0,
            "packets_before_keyframe": 0,
            "gop_overflows": 0,
            "decoded_frames": 0,
            "decode_errors": 0,
            "wrong_size": 0,
        }
        self._lock = threading.Condition()
        # an rtp:// port (common/rtp.py): its socket, depacketizer and raw datagrams
        if self._rtp_addr is not None:
            self.counters |= {"datagrams": 0, "rtp_lost": 0, "rtp_late": 0}
            self.counters |= {"rtp_foreign": 0, "rtp_not_rtp": 0}
            #: the receiver's passes that depacketized at once (awake) rather than keeping
            self.counters |= {"awake_passes": 0}
        self._sock: socket.socket | None = None
        self._stamped = False
        self._dep = H264Depacketizer(switch_after_s=settings.timeout_s)
        self._raw: list[tuple[bytes, float]] = []
        self._raw_key_ts: int | None = None
        self._newest: float | None = None
        self._interest = -float("inf")  # when a caller last asked (clock s)
        self._wake_rx = threading.Event()
        self._rxview = memoryview(bytearray(65536))
        self._gop: list[_Packet] = []
        self._gop_id = 0
        self._seq = 0
        self._offsets: deque[float] = deque(maxlen=_OFFSET_WINDOW)
        self._steps: deque[float] = deque(maxlen=_INTERVAL_WINDOW)  # pts steps (s)
        self._extradata: bytes | None = None
        self.connected = False
        self.problem = f"camera stream {spec}: waiting for video"  # "" while packets flow
        self._container: Any = None
        self._stop = threading.Event()
        # decoder state (the caller's thread only)
        self._decoder: Any = None
        self._dec_gop_id = -1
        self._dec_next = 0
        self._dec_damaged = False
        self._last: DecodedFrame | None = None
        loop = self._receive_loop if self._rtp_addr is None else self._receive_rtp
        self._thread = threading.Thread(target=loop, name="stream-rx", daemon=True)
        self._thread.start()

    # -- opening ---------------------------------------------------------------------

    def _open_args(self, spec: str) -> tuple[str, dict[str, str]]:
        """Return the URL PyAV opens and its FFmpeg options for ``spec`` (``rtsp://`` or
        ``sdp:PATH``)."""
        # FFmpeg's H.264 parser joins the RTP fragments (FU-A) into whole frames; it holds
        # a frame until the next one begins (one frame interval, in stream.latency_s).
        common = {"fflags": "nobuffer", "probesize": "32768", "analyzeduration": "0"}
        if spec.startswith(("rtsp://", "rtsps://")):
            return spec, {**common, "rtsp_transport": self.settings.rtsp_transport}
        whitelist = {"protocol_whitelist": "file,udp,rtp", "reorder_queue_size": "16"}
        path = Path(spec[len("sdp:") :])
        if not path.is_file():
            raise FileNotFoundError(f"SDP file not found: {path}")
        return str(path), {**common, **whitelist}

    # -- the receiver thread -----------------------------------------------------------

    def _receive_loop(self) -> None:
        backoff = self.settings.reconnect_min_s
        while not self._stop.is_set():
            try:
                container = self._av.open(
                    self.url,
                    options=self.options,
                    timeout=(self.settings.timeout_s, self.settings.timeout_s),
                )
            except Exception as exc:
                self.counters["connect_failures"] += 1
                self._set_problem(f"camera stream {self.spec}: cannot open ({_short(exc)})")
                if self._stop.wait(backoff):
                    return
                backoff = min(2.0 * backoff, self.settings.reconnect_max_s)
                continue
            self._container = container
            got = self._read(container)
            self._container = None
            with contextlib.suppress(Exception):
                container.close()
            if self._stop.is_set():
                return
            if got:
                backoff = self.settings.reconnect_min_s
            elif self._stop.wait(backoff):
                return
            else:
                backoff = min(2.0 * backoff, self.settings.reconnect_max_s)

    def _read(self, container: Any) -> int:
        """Read packets from ``container`` until the stream ends or stalls; return how
        many came. The group of pictures is kept, compressed, for the next decode."""
        av = self._av
        n = 0
        try:
            video = container.streams.video[0]
        except IndexError:
            self._set_problem(f"camera stream {self.spec}: no video track")
            return 0
        base = float(video.time_base) if video.time_base else 1.0 / 90000.0
        extradata = video.codec_context.extradata
        self._restart(bytes(extradata) if extradata else None)
        self.counters["connects"] += 1
        try:
            for packet in container.demux(video):
                if self._stop.is_set():
                    break
                if packet.size == 0 or packet.pts is None:
                    continue
                t = self.clock()
                self._take(
                    packet, t, packet.pts * base, _starts_keyframe(packet), packet.is_corrupt,
                    packet.size,
                )  # fmt: skip
                n += 1
        except av.error.ExitError:  # no packet within timeout_s (FFmpeg's interrupt)
            why = f"no video for {self.settings.timeout_s:g} s"
        except Exception as exc:  # a broken connection or a stream FFmpeg refuses
            why = _short(exc)
        else:
            why = "stream ended"
        if not self._stop.is_set():
            self.counters["losses"] += int(self.connected or n > 0)
            self._set_problem(f"camera stream {self.spec} lost ({why}); reconnecting")
            log.warning("stream %s: %s after %d packets; reconnecting", self.spec, why, n)
        return n

    def _receive_rtp(self) -> None:
        """The receiver of an ``rtp://`` port: bind it (backing off while that fails), then
        read datagrams until closed (see :meth:`_read_rtp`)."""
        assert self._rtp_addr is not None
        host, port = self._rtp_addr
        backoff = self.settings.reconnect_min_s
        while not self._stop.is_set():
            try:
                sock = _bind_udp(host, port)
            except OSError as exc:
                self.counters["connect_failures"] += 1
                self._set_problem(
                    f"camera stream {self.spec}: cannot listen on {host}:{port} ({_short(exc)})"
                )
                if self._stop.wait(backoff):
                    return
                backoff = min(2.0 * backoff, self.settings.reconnect_max_s)
                continue
            backoff = self.settings.reconnect_min_s
            try:
                self._read_rtp(sock)
            finally:
                sock.close()

    def _read_rtp(self, sock: socket.socket) -> None:
        """Read the bound ``sock`` until closed or it fails (see :meth:`_drain`). Awake
        (a caller asked within ``_AWAKE_HOLD_S``), every datagram is taken as it comes and
        depacketized at once; asleep, the port is drained every ``period`` and the
        datagrams are only kept, raw, for the next wake to depacketize. A silence of
        ``timeout_s`` is a loss (counted, the problem set); packets that return are the
        stream found again (``connects``)."""
        sock.setblocking(False)
        stamped = _kernel_timestamps(sock)
        rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        with self._lock:
            self._sock, self._stamped = sock, stamped
            self._dep = H264Depacketizer(switch_after_s=self.settings.timeout_s)
            self._raw = []
        period = _RTP_DRAIN_MIN_S  # grows to the stream's rate: never starts by overflowing
        flowing = False
        t_drain = self.clock()
        c = self.counters
        while not self._stop.is_set():
            awake = self.clock() - self._interest < _AWAKE_HOLD_S
            if awake:
                poller.poll(1e3 * min(_RTP_POLL_S, self.settings.timeout_s))
            else:
                self._wake_rx.wait(period)
                self._wake_rx.clear()
            try:
                with self._lock:
                    got = self._drain()
                    if awake:
                        self._parse()
                        c["awake_passes"] += 1
                    newest = self._newest
            except OSError as exc:
                self._set_problem(f"camera stream {self.spec}: {_short(exc)}; reopening")
                return
            # asleep: drain often enough that the kernel's buffer never fills
            t = self.clock()
            if got:
                fits = _RTP_FILL * rcvbuf * (t - t_drain) / got  # s of stream in a fifth
                period = max(_RTP_DRAIN_MIN_S, min(_RTP_DRAIN_MAX_S, 1.25 * period, fits))
            t_drain = t
            if got and not flowing:
                flowing = True
                c["connects"] += 1
            elif flowing and newest is not None and t - newest > self.settings.timeout_s:
                flowing = False
                c["losses"] += 1
                why = f"no video for {self.settings.timeout_s:g} s"
                self._set_problem(f"camera stream {self.spec} lost ({why}); listening")
                log.warning("stream %s: %s; listening", self.spec, why)
        with self._lock:
            self._sock = None

    def _drain(self) -> int:
        """Receive every datagram waiting on the port into the raw list (the lock held);
        return their bytes. A datagram that begins a keyframe of the followed sender
        starts a new group of pictures: what was kept before it is dropped unparsed.
        Arrival times are the kernel's receive stamps (SO_TIMESTAMPNS) where it gives them,
        so that a datagram drained late keeps the time it came; raise OSError."""
        sock = self._sock
        if sock is None:
            return 0
        total = 0
        c = self.counters
        while True:
            try:
                n, anc, _flags, _addr = sock.recvmsg_into([self._rxview], 64)
            except (BlockingIOError, InterruptedError):
                break
            t = self.clock()
            if anc and self._stamped:
                age = time.time() - _timespec(anc[0][2])
                if 0.0 <= age < 5.0:
                    t -= age
            total += n
            data = bytes(self._rxview[:n])
            c["datagrams"] += 1
            c["bytes"] += n
            ours, ts = keyframe_start(data, self._dep.ssrc)
            if ours and (self._newest is None or t > self._newest):
                self._newest = t
            if ts is not None and ts != self._raw_key_ts:
                c["keyframes"] += 1
                self._raw_key_ts = ts
                self._drop_kept()
                self._gop_id += 1
            elif len(self._raw) >= _MAX_RAW_DATAGRAMS:
                c["gop_overflows"] += 1
                self._drop_kept()
            self._raw.append((data, t))
            if not self.connected:
                self.connected = True
                log.info("stream %s: receiving", self.spec)
            self.problem = ""
        return total

    def _drop_kept(self) -> None:
        """Forget the group of pictures kept so far, raw and parsed (the lock held): a new
        one begins, or a stream without keyframes overflowed. Not a loss to the
        depacketizer."""
        self._raw = []
        self._gop = []
        self._dep.resync()

    def _parse(self) -> None:
        """Depacketize the raw datagrams kept so far into access units of the group of
        pictures (the lock held) and wake who waits for a packet."""
        if not self._raw:
            return
        dep, c = self._dep, self.counters
        raw, self._raw = self._raw, []
        for data, t in raw:
            ssrc = dep.ssrc
            units = dep.push(data, t)
            if dep.ssrc != ssrc and ssrc is not None:  # a new sender: a new time origin
                self._offsets.clear()
                self._steps.clear()
                self._gop = []
                self._gop_id += 1
            for au in units:
                self._take_locked(
                    au.data, t, au.timestamp / RTP_CLOCK_HZ, au.keyframe, not au.complete
                )
        d = dep.counters
        c["rtp_lost"], c["rtp_late"] = d["lost"], d["late"]
        c["rtp_foreign"], c["rtp_not_rtp"] = d["foreign"], d["not_rtp"]
        self._lock.notify_all()

    def _sync(self, awake: bool = True) -> None:
        """On the caller's thread (rtp:// only): take what waits on the port; ``awake``:
        also mark the caller awake, wake the receiver and depacketize what is kept."""
        if self._rtp_addr is None:
            return
        if awake:
            self._interest = self.clock()
            self._wake_rx.set()
        with self._lock:
            with contextlib.suppress(OSError):  # the receiver sees it too, and reopens
                self._drain()
            if awake:
                self._parse()

    def _restart(self, extradata: bytes | None) -> None:
        """Forget the group of pictures and the clock anchor: a new connection or sender."""
        with self._lock:
            self._extradata = extradata
            self._offsets.clear()
            self._steps.clear()
            self._gop = []
            self._gop_id += 1

    def _take(
        self, packet: Any, t: float, pts_s: float, keyframe: bool, corrupt: bool, size: int
    ) -> None:
        """Keep ``packet`` (an access unit, arrived at ``t``, timestamp ``pts_s`` s) in the
        group of pictures (FFmpeg's receiver thread)."""
        self.counters["bytes"] += size
        with self._lock:
            self._take_locked(packet, t, pts_s, keyframe, corrupt)

    def _take_locked(
        self, packet: Any, t: float, pts_s: float, keyframe: bool, corrupt: bool
    ) -> None:
        """:meth:`_take` with the lock held. Keyframes are counted here for FFmpeg's
        packets; an rtp:// port counts them as they arrive (:meth:`_drain`)."""
        c = self.counters
        c["packets"] += 1
        if corrupt:
            c["corrupt_packets"] += 1
        self._seq += 1
        self._offsets.append(t - pts_s)
        if self._gop and pts_s > self._gop[-1].pts_s:
            self._steps.append(pts_s - self._gop[-1].pts_s)
        item = _Packet(packet, self._seq, t, pts_s, corrupt)
        if keyframe and not (self._gop and self._gop[0].pts_s == pts_s):
            c["keyframes"] += self.receiver == "ffmpeg"
            self._gop = [item]
            self._gop_id += 1
        elif self._gop:
            self._gop.append(item)
            if len(self._gop) > MAX_GOP_PACKETS:
                c["gop_overflows"] += 1
                self._gop = []
        else:
            c["packets_before_keyframe"] += 1
        if not self.connected:
            self.connected = True
            log.info("stream %s: receiving", self.spec)
        self.problem = ""
        self._lock.notify_all()

    def _set_problem(self, text: str) -> None:
        with self._lock:
            self.connected = False
            self.problem = text
            self._lock.notify_all()

    # -- the caller's side ------------------------------------------------------------

    def problem_now(self) -> str:
        """Return why no fresh frame can come now ("" when the stream flows): not
        connected, or connected but silent for ``timeout_s`` (FFmpeg notices a silent UDP
        stream only after its own read timeout, up to about twice as late)."""
        self._sync(awake=False)
        with self._lock:
            if not self.connected:
                return self.problem or f"camera stream {self.spec}: not connected"
            newest = self._newest_locked()
        if newest is not None and self.clock() - newest > self.settings.timeout_s:
            return f"camera stream {self.spec} lost (no video for {self.clock() - newest:.1f} s)"
        return ""

    def newest_arrival(self) -> float | None:
        """Return when the newest packet of the current group arrived (monotonic s)."""
        self._sync(awake=False)
        with self._lock:
            return self._newest_locked()

    def _newest_locked(self) -> float | None:
        if self._rtp_addr is not None:
            return self._newest if self._raw or self._gop else None
        return self._gop[-1].arrival if self._gop else None

    def rest(self) -> None:
        """Say that the caller sleeps until it next asks (rtp:// only; a no-op otherwise):
        the receiver goes back to draining the port now and then and keeping the datagrams
        raw, instead of depacketizing each as it comes for ``_AWAKE_HOLD_S`` after the last
        ask. The next :meth:`latest` (or :meth:`wait_packet`) wakes it again."""
        self._interest = -float("inf")

    def wait_packet(self, after_seq: int, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a decodable packet newer than ``after_seq``;
        return whether there is one."""
        deadline = self.clock() + timeout
        self._sync()
        with self._lock:
            while not (self._gop and self._gop[-1].seq > after_seq):
                remaining = deadline - self.clock()
                if remaining <= 0 or self._stop.is_set():
                    return False
                self._interest = self.clock()  # still awake: the receiver parses as it takes
                self._lock.wait(min(remaining, _AWAKE_HOLD_S / 4))
                self._parse()
            return True

    def latest(self) -> DecodedFrame | None:
        """Decode what the current group of pictures holds beyond what was decoded before
        and return its newest frame (None before the first keyframe, or when nothing
        decodes). Runs on the caller's thread; never raises."""
        self._sync()
        with self._lock:
            gop = list(self._gop)
            gop_id = self._gop_id
            extradata = self._extradata
            offset = self._anchor()
        if not gop:
            return None
        if gop_id != self._dec_gop_id or self._decoder is None:
            self._reset_decoder(extradata)
            self._dec_gop_id, self._dec_next = gop_id, 0
        todo = gop[self._dec_next :]
        if not todo:
            return self._last if self._last is not None and self._last.seq == gop[-1].seq else None
        image = None
        for item in todo:
            self._dec_next += 1
            self._dec_damaged |= item.corrupt
            try:
                frames = self._decoder.decode(self._av_packet(item.packet))
            except Exception as exc:  # a corrupt packet: FFmpeg conceals what follows
                self.counters["decode_errors"] += 1
                log.debug("stream %s: decode error %s", self.spec, _short(exc))
                continue
            for frame in frames:
                self.counters["decoded_frames"] += 1
                image = frame
        if image is None:
            return None
        last = todo[-1]
        grey = np.asarray(image.to_ndarray(format="gray"), dtype=np.uint8)
        if grey.shape != (self.height, self.width):
            self.counters["wrong_size"] += 1
            if self.counters["wrong_size"] == 1:
                log.error(
                    "stream %s: frames are %dx%d, the camera is configured %dx%d",
                    self.spec, grey.shape[1], grey.shape[0], self.width, self.height,
                )  # fmt: skip
        capture = last.pts_s + offset - self.settings.latency_s
        self._last = DecodedFrame(
            grey, capture, last.arrival, last.seq, len(todo), self._dec_damaged
        )
        return self._last

    def latest_keyframe(self) -> DecodedFrame | None:
        """Decode only the keyframe of the current group of pictures and return it (None
        before the first): a live view at the keyframe rate for the cost of one decode
        per group (the recorder's). The next :meth:`latest` starts its group afresh."""
        self._sync()
        with self._lock:
            first = self._gop[0] if self._gop else None
            extradata = self._extradata
            offset = self._anchor()
        if first is None:
            return None
        self._reset_decoder(extradata)
        self._dec_gop_id = -1
        try:
            packet = self._av_packet(first.packet)
            frames = list(self._decoder.decode(packet)) + list(self._decoder.decode(None))
        except Exception as exc:
            self.counters["decode_errors"] += 1
            log.debug("stream %s: keyframe decode error %s", self.spec, _short(exc))
            return None
        if not frames:
            return None
        self.counters["decoded_frames"] += len(frames)
        grey = np.asarray(frames[-1].to_ndarray(format="gray"), dtype=np.uint8)
        capture = first.pts_s + offset - self.settings.latency_s
        return DecodedFrame(grey, capture, first.arrival, first.seq, 1, first.corrupt)

    def _anchor(self) -> float:
        """Return ``offset - hold`` (s, the lock held): the RTP clock's place on this
        host's monotonic clock, less the frame interval FFmpeg's parser holds a frame
        (module docstring)."""
        offset = min(self._offsets) if self._offsets else 0.0
        if self.receiver == "ffmpeg" and self._steps:
            offset -= statistics.median(self._steps)
        return offset

    def _av_packet(self, packet: Any) -> Any:
        """Return ``packet`` as PyAV's decoder takes it (an access unit's bytes wrapped)."""
        return self._av.Packet(packet) if isinstance(packet, bytes) else packet

    def _reset_decoder(self, extradata: bytes | None) -> None:
        ctx: Any = self._av.CodecContext.create("h264", "r")
        ctx.thread_count = 1
        ctx.flags |= self._av.codec.context.Flags.low_delay
        if extradata:
            ctx.extradata = extradata
        self._decoder = ctx
        self._dec_damaged = False
        self._last = None

    def close(self) -> None:
        """Stop the receiver and release the stream (idempotent). Does not wait for a
        receiver blocked in FFmpeg (at most ``timeout_s`` more: it ends by itself, a
        daemon thread), so that a stop is never held up by a silent camera."""
        self._stop.set()
        self._wake_rx.set()
        with self._lock:
            self._lock.notify_all()
        self._thread.join(timeout=0.5)
        if self._sdp_dir is not None:
            self._sdp_dir.cleanup()
            self._sdp_dir = None


def _kernel_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival on ``sock`` (SO_TIMESTAMPNS, Linux);
    return whether it will."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _timespec(data: bytes) -> float:
    """Return the CLOCK_REALTIME s of an SCM_TIMESTAMPNS ``struct timespec`` (64- or
    32-bit fields, as the kernel's ABI has it)."""
    sec, nsec = struct.unpack_from("qq" if len(data) >= 16 else "ii", data)
    return float(sec + 1e-9 * nsec)


def _rtp_address(spec: str) -> tuple[str, int]:
    """Return the (host, port) an ``rtp://HOST:PORT`` source listens on; raise ValueError
    naming the form otherwise."""
    m = re.fullmatch(r"rtp://([^:/]+):(\d+)/?", spec)
    if m is None or not 0 < int(m.group(2)) < 65536:
        raise ValueError(f"RTP source {spec!r} must be rtp://HOST:PORT (e.g. rtp://0.0.0.0:5600)")
    return m.group(1), int(m.group(2))


def _bind_udp(host: str, port: int) -> socket.socket:
    """Return a UDP socket bound to ``host:port`` (a multicast group: joined, on any
    interface), with a receive buffer of :data:`_RTP_RCVBUF`; raise OSError."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        grow_receive_buffer(sock, _RTP_RCVBUF)
        try:
            multicast = ipaddress.ip_address(host).is_multicast
        except ValueError:  # a host name
            multicast = False
        if multicast:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(("", port))
            mreq = struct.pack("4s4s", socket.inet_aton(host), socket.inet_aton("0.0.0.0"))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        else:
            sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def _nal_types(data: bytes) -> list[int]:
    """Return the H.264 NAL unit types of an Annex-B packet (what FFmpeg's RTP
    depacketizer emits: each NAL unit after a 00 00 01 / 00 00 00 01 start code)."""
    types = []
    i = data.find(b"\x00\x00\x01")
    while 0 <= i < len(data) - 3:
        types.append(data[i + 3] & 0x1F)
        i = data.find(b"\x00\x00\x01", i + 3)
    return types


def _starts_keyframe(packet: Any) -> bool:
    """Return whether ``packet`` begins an IDR access unit: its flag says so, or it holds
    an SPS or an IDR slice (NAL types 7, 5)."""
    if packet.is_keyframe:
        return True
    head = memoryview(packet)[:64].tobytes()
    return any(t in (NAL_IDR, NAL_SPS) for t in _nal_types(head))


def _short(exc: BaseException) -> str:
    """Return a one-line description of ``exc`` (FFmpeg's message without the URL)."""
    text = str(getattr(exc, "strerror", None) or exc).strip()
    text = text.splitlines()[0] if text else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
