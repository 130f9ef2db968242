"""A camera that streams H.264 all the time, read so that vision can sleep between wakes.

Shared by vision (its frame source) and the recorder (the pilot's live view on the
topside). Owns :class:`StreamSource`: one persistent connection per mission to an RTSP URL
(``rtsp://...``, BlueOS's camera manager on the vehicle) or to an RTP/H.264 stream on a UDP
port (``rtp://HOST:PORT``, what a BlueROV2 sends to the topside's port 5600, described by
an SDP that is written here; or ``sdp:PATH``, a user's SDP file), through PyAV (FFmpeg's
RTSP client, RTP depacketizer and H.264 decoder).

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
is that smallest delay from exposure to arrival (encoder, network, FFmpeg's parser holding
a frame until the next one begins): ``capture = pts + offset - stream.latency_s``.

A stream that stops (no packet for ``stream.timeout_s``), refuses the connection or
sends garbage is closed and reopened with an exponential backoff between
``vision.reconnect_min_s`` and ``vision.reconnect_max_s``; every loss, reconnect, corrupt
packet, decode error and frame of the wrong size is counted (``counters``) and the current
problem is in :attr:`StreamSource.problem`. Nothing raises into the caller. Nothing here
does I/O at import time.
"""

from __future__ import annotations

import contextlib
import logging
import re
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

__all__ = ["DecodedFrame", "StreamSettings", "StreamSource", "is_stream_spec", "rtp_sdp"]

log = logging.getLogger("seaservo.vision.stream")

U8Array = npt.NDArray[np.uint8]

#: Longest group of pictures kept while asleep (packets): a stream without keyframes
#: must not grow the buffer without bound (the buffer is dropped and counted).
MAX_GOP_PACKETS = 1200
#: Packets over which the arrival - pts offset is minimised (about a minute at 15 fps).
_OFFSET_WINDOW = 900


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

    @classmethod
    def from_config(cls, stream: Any) -> StreamSettings:
        """Return the settings of the ``[stream]`` section ``stream``."""
        return cls(
            timeout_s=stream.timeout_s,
            reconnect_min_s=stream.reconnect_min_s,
            reconnect_max_s=stream.reconnect_max_s,
            latency_s=stream.latency_s,
            rtsp_transport=stream.rtsp_transport,
        )


@dataclass(frozen=True)
class DecodedFrame:
    """A decoded frame: ``image`` grey uint8 (H, W), ``capture`` its exposure time
    (monotonic s, see the module docstring), ``arrival`` when its packet came (monotonic
    s), ``seq`` the packet's number since the source started, ``decoded`` how many packets
    were decoded to produce it."""

    image: U8Array
    capture: float
    arrival: float
    seq: int
    decoded: int


@dataclass
class _Packet:
    packet: Any  # av.Packet (kept compressed until a wake needs it)
    seq: int
    arrival: float
    pts_s: float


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
        self.url, self.options = self._open_args(spec)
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
        self._gop: list[_Packet] = []
        self._gop_id = 0
        self._seq = 0
        self._offsets: deque[float] = deque(maxlen=_OFFSET_WINDOW)
        self._extradata: bytes | None = None
        self.connected = False
        self.problem = f"camera stream {spec}: waiting for video"  # "" while packets flow
        self._container: Any = None
        self._stop = threading.Event()
        # decoder state (the caller's thread only)
        self._decoder: Any = None
        self._dec_gop_id = -1
        self._dec_next = 0
        self._last: DecodedFrame | None = None
        self._thread = threading.Thread(target=self._receive_loop, name="stream-rx", daemon=True)
        self._thread.start()

    # -- opening ---------------------------------------------------------------------

    def _open_args(self, spec: str) -> tuple[str, dict[str, str]]:
        """Return the URL PyAV opens and its FFmpeg options for ``spec``."""
        # FFmpeg's H.264 parser joins the RTP fragments (FU-A) into whole frames; it holds
        # a frame until the next one begins (one frame interval, in stream.latency_s).
        common = {"fflags": "nobuffer", "probesize": "32768", "analyzeduration": "0"}
        if spec.startswith(("rtsp://", "rtsps://")):
            return spec, {**common, "rtsp_transport": self.settings.rtsp_transport}
        whitelist = {"protocol_whitelist": "file,udp,rtp", "reorder_queue_size": "16"}
        if spec.startswith("sdp:"):
            path = Path(spec[len("sdp:") :])
            if not path.is_file():
                raise FileNotFoundError(f"SDP file not found: {path}")
            return str(path), {**common, **whitelist}
        m = re.fullmatch(r"rtp://([^:/]+):(\d+)/?", spec)
        if m is None or not 0 < int(m.group(2)) < 65536:
            raise ValueError(
                f"RTP source {spec!r} must be rtp://HOST:PORT (e.g. rtp://0.0.0.0:5600)"
            )
        self._sdp_dir = tempfile.TemporaryDirectory(prefix="seaservo-rtp-")
        sdp = Path(self._sdp_dir.name) / "stream.sdp"
        sdp.write_text(rtp_sdp(m.group(1), int(m.group(2))), encoding="ascii")
        return str(sdp), {**common, **whitelist}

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
        with self._lock:
            self._extradata = bytes(extradata) if extradata else None
            self._offsets.clear()
            self._gop = []
            self._gop_id += 1
        self.counters["connects"] += 1
        try:
            for packet in container.demux(video):
                if self._stop.is_set():
                    break
                if packet.size == 0 or packet.pts is None:
                    continue
                t = self.clock()
                self._take(packet, t, packet.pts * base)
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

    def _take(self, packet: Any, t: float, pts_s: float) -> None:
        """Keep ``packet`` (arrived at ``t``) in the group of pictures (receiver thread)."""
        c = self.counters
        c["packets"] += 1
        c["bytes"] += packet.size
        if packet.is_corrupt:
            c["corrupt_packets"] += 1
        with self._lock:
            self._seq += 1
            self._offsets.append(t - pts_s)
            item = _Packet(packet, self._seq, t, pts_s)
            if _starts_keyframe(packet) and not (self._gop and self._gop[0].pts_s == pts_s):
                c["keyframes"] += 1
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
        with self._lock:
            if not self.connected:
                return self.problem or f"camera stream {self.spec}: not connected"
            newest = self._gop[-1].arrival if self._gop else None
        if newest is not None and self.clock() - newest > self.settings.timeout_s:
            return f"camera stream {self.spec} lost (no video for {self.clock() - newest:.1f} s)"
        return ""

    def newest_arrival(self) -> float | None:
        """Return when the newest packet of the current group arrived (monotonic s)."""
        with self._lock:
            return self._gop[-1].arrival if self._gop else None

    def wait_packet(self, after_seq: int, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a decodable packet newer than ``after_seq``;
        return whether there is one."""
        deadline = self.clock() + timeout
        with self._lock:
            while not (self._gop and self._gop[-1].seq > after_seq):
                remaining = deadline - self.clock()
                if remaining <= 0 or self._stop.is_set():
                    return False
                self._lock.wait(remaining)
            return True

    def latest(self) -> DecodedFrame | None:
        """Decode what the current group of pictures holds beyond what was decoded before
        and return its newest frame (None before the first keyframe, or when nothing
        decodes). Runs on the caller's thread; never raises."""
        with self._lock:
            gop = list(self._gop)
            gop_id = self._gop_id
            extradata = self._extradata
            offset = min(self._offsets) if self._offsets else 0.0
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
            try:
                frames = self._decoder.decode(item.packet)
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
        self._last = DecodedFrame(grey, capture, last.arrival, last.seq, len(todo))
        return self._last

    def latest_keyframe(self) -> DecodedFrame | None:
        """Decode only the keyframe of the current group of pictures and return it (None
        before the first): a live view at the keyframe rate for the cost of one decode
        per group (the recorder's). The next :meth:`latest` starts its group afresh."""
        with self._lock:
            first = self._gop[0] if self._gop else None
            extradata = self._extradata
            offset = min(self._offsets) if self._offsets else 0.0
        if first is None:
            return None
        self._reset_decoder(extradata)
        self._dec_gop_id = -1
        try:
            frames = list(self._decoder.decode(first.packet)) + list(self._decoder.decode(None))
        except Exception as exc:
            self.counters["decode_errors"] += 1
            log.debug("stream %s: keyframe decode error %s", self.spec, _short(exc))
            return None
        if not frames:
            return None
        self.counters["decoded_frames"] += len(frames)
        grey = np.asarray(frames[-1].to_ndarray(format="gray"), dtype=np.uint8)
        capture = first.pts_s + offset - self.settings.latency_s
        return DecodedFrame(grey, capture, first.arrival, first.seq, 1)

    def _reset_decoder(self, extradata: bytes | None) -> None:
        ctx: Any = self._av.CodecContext.create("h264", "r")
        ctx.thread_count = 1
        ctx.flags |= self._av.codec.context.Flags.low_delay
        if extradata:
            ctx.extradata = extradata
        self._decoder = ctx
        self._last = None

    def close(self) -> None:
        """Stop the receiver and release the stream (idempotent). Does not wait for a
        receiver blocked in FFmpeg (at most ``timeout_s`` more: it ends by itself, a
        daemon thread), so that a stop is never held up by a silent camera."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        self._thread.join(timeout=0.5)
        if self._sdp_dir is not None:
            self._sdp_dir.cleanup()
            self._sdp_dir = None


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
    return any(t in (5, 7) for t in _nal_types(head))


def _short(exc: BaseException) -> str:
    """Return a one-line description of ``exc`` (FFmpeg's message without the URL)."""
    text = str(getattr(exc, "strerror", None) or exc).strip()
    text = text.splitlines()[0] if text else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
