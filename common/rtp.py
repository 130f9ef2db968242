"""RTP/H.264 (RFC 3550, RFC 6184) without FFmpeg: datagrams in, H.264 access units out.

Shared by vision's stream source (common/video.py, the ``rtp://HOST:PORT`` path: what a
BlueROV2 sends to the topside's port 5600) and simplant's packetizer (its constants). Owns
:class:`H264Depacketizer`: RTP's fixed header (version 2, CSRCs, a header extension and
padding skipped), the payload formats of packetization modes 0 and 1 (single NAL unit
packets, STAP-A aggregates, FU-A fragments) and the access unit's end (the marker bit, or a
packet of a newer timestamp), each access unit returned in Annex-B with its 90 kHz
timestamp unwrapped past 2^32 and whether a packet of it was lost.

Why not FFmpeg's RTP demuxer here: asleep, vision's only work is to keep the compressed
packets of the current group of pictures, and FFmpeg's demuxer and H.264 parser cost it
about 0.3 ms of CPU per frame on the stream's own thread (docs/performance.md, issue 17);
the parser also holds each frame until the next one begins, one frame interval of latency.
This is a few microseconds per datagram of Python, and an access unit is complete when its
last packet is in. FFmpeg still decodes, and still reads RTSP (common/video.py).

Pure: no I/O, no clock of its own (the caller passes the arrival time).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = [
    "FU_A",
    "NAL_AUD",
    "NAL_IDR",
    "NAL_PPS",
    "NAL_SPS",
    "PAYLOAD_TYPE",
    "RTP_CLOCK_HZ",
    "RTP_HEADER",
    "STAP_A",
    "AccessUnit",
    "H264Depacketizer",
    "keyframe_start",
    "payload_span",
]

#: The RTP clock of H.264 video (RFC 6184 section 8.2.1), Hz.
RTP_CLOCK_HZ = 90_000
#: The dynamic payload type of the stream (what BlueOS and GStreamer use).
PAYLOAD_TYPE = 96
#: RTP's fixed header (RFC 3550 5.1): V/P/X/CC, M/PT, sequence number, timestamp, SSRC.
RTP_HEADER = struct.Struct("!BBHII")
#: H.264 NAL unit types (ITU-T H.264 table 7-1) used here.
NAL_IDR, NAL_SPS, NAL_PPS, NAL_AUD = 5, 7, 8, 9
#: RFC 6184 payload structures (NAL unit type field of the payload header).
STAP_A, FU_A = 24, 28
_START = b"\x00\x00\x00\x01"


def payload_span(datagram: bytes | memoryview) -> tuple[int, int] | None:
    """Return where the payload of the RTP packet ``datagram`` lies, (start, end) byte
    offsets past the fixed header, its CSRCs and a header extension and before its padding
    (RFC 3550 5.1, 5.3.1); None if it is not an RTP version 2 packet with a payload."""
    n = len(datagram)
    if n < RTP_HEADER.size or datagram[0] >> 6 != 2:
        return None
    b0 = datagram[0]
    start = RTP_HEADER.size + 4 * (b0 & 0x0F)
    if b0 & 0x10:  # a header extension: 16-bit profile, 16-bit length in words
        if n < start + 4:
            return None
        start += 4 + 4 * int.from_bytes(datagram[start + 2 : start + 4], "big")
    end = n - (datagram[n - 1] if b0 & 0x20 else 0)
    return (start, end) if start < end else None


def keyframe_start(data: bytes, ssrc: int | None) -> tuple[bool, int | None]:
    """Return whether ``data`` is an RTP packet of ``ssrc`` (any, if None), and its RTP
    timestamp if it also begins a keyframe (an SPS or IDR slice alone, a STAP-A whose first
    NAL unit is one, or the first FU-A fragment of an IDR slice; else None). Reads only the
    header and the first payload bytes, no state: the asleep receiver's whole work per
    datagram (common/video.py), where :class:`H264Depacketizer` waits for the wake."""
    if len(data) < RTP_HEADER.size + 2 or data[0] >> 6 != 2:
        return False, None
    ts, who = struct.unpack_from("!II", data, 4)
    if ssrc is not None and who != ssrc:
        return False, None
    span = payload_span(data)
    if span is None or span[0] + 1 >= span[1]:
        return True, None
    i, end = span
    kind, fu = data[i] & 0x1F, data[i + 1]
    if (
        kind in (NAL_IDR, NAL_SPS)
        or (kind == STAP_A and i + 3 < end and data[i + 3] & 0x1F in (NAL_IDR, NAL_SPS))
        or (kind == FU_A and fu & 0x80 and fu & 0x1F in (NAL_IDR, NAL_SPS))
    ):
        return True, int(ts)
    return True, None


@dataclass(frozen=True, slots=True)
class AccessUnit:
    """One frame of the stream: ``data`` its NAL units in Annex-B (4-byte start codes),
    ``timestamp`` its RTP timestamp unwrapped (90 kHz ticks from the first packet's),
    ``keyframe`` whether it holds an IDR slice or an SPS, ``complete`` whether every packet
    of it came (False: a sequence gap, a lost FU-A start or end, or no marker bit)."""

    data: bytes
    timestamp: int
    keyframe: bool
    complete: bool


class H264Depacketizer:
    """RFC 6184 depacketization of one RTP stream (see the module docstring).

    One sender at a time: the first SSRC heard is followed; packets of another SSRC are
    counted (``foreign``) and dropped, unless the followed one has been silent for
    ``switch_after_s`` (then the newcomer is followed: the camera restarted). ``counters``:
    ``datagrams`` (RTP packets taken), ``not_rtp`` (too short, not version 2, a header
    longer than the packet), ``foreign``, ``late`` (a sequence number older than the last:
    dropped), ``lost`` (packets missing from the sequence), ``unsupported`` (STAP-B, MTAP,
    FU-B: modes this stream does not negotiate), ``ssrc_changes``.
    """

    def __init__(self, switch_after_s: float = 1.0) -> None:
        self.switch_after_s = switch_after_s
        self.counters: dict[str, int] = {
            "datagrams": 0,
            "not_rtp": 0,
            "foreign": 0,
            "late": 0,
            "lost": 0,
            "unsupported": 0,
            "ssrc_changes": 0,
        }
        self.ssrc: int | None = None
        self._last_heard = 0.0
        self._seq: int | None = None
        self._ts_raw = 0
        self._ts = 0
        self._reset_unit()

    def resync(self) -> None:
        """Forget the sequence and the frame being gathered: the caller dropped datagrams
        on purpose (a new group of pictures began), which is no loss."""
        self._seq = None
        self._reset_unit()

    def _reset_unit(self) -> None:
        self._parts: list[bytes] = []
        self._unit_ts: int | None = None
        self._keyframe = False
        self._complete = True
        self._in_fu = False

    def _emit(self, marker: bool) -> AccessUnit | None:
        """Return the access unit gathered so far (None if empty) and start the next."""
        unit = None
        if self._parts and self._unit_ts is not None:
            if self._in_fu:  # its last fragment never came
                self._complete = False
            unit = AccessUnit(
                b"".join(self._parts), self._unit_ts, self._keyframe, self._complete and marker
            )
        self._reset_unit()
        return unit

    def push(self, datagram: bytes | memoryview, now: float) -> list[AccessUnit]:
        """Take one UDP datagram that arrived at ``now`` (s, any monotonic clock); return
        the access units it completes (none, one, or two when a frame lost its marker
        packet and this one also ends its own). Never raises on bad input."""
        c = self.counters
        span = payload_span(datagram)
        if span is None:
            c["not_rtp"] += 1
            return []
        start, end = span
        _b0, b1, seq, ts, ssrc = RTP_HEADER.unpack_from(datagram)
        out: list[AccessUnit] = []
        if ssrc != self.ssrc:
            if self.ssrc is not None and now - self._last_heard < self.switch_after_s:
                c["foreign"] += 1
                return []
            if self.ssrc is not None:
                c["ssrc_changes"] += 1
                unit = self._emit(False)
                if unit is not None:
                    out.append(unit)
            self.ssrc, self._seq = ssrc, None
            self._ts_raw = ts
        if self._seq is not None:
            gap = (seq - self._seq - 1) & 0xFFFF
            if gap >= 0x8000:  # older than the last one: reordered or duplicated
                c["late"] += 1
                return out
            if gap:
                c["lost"] += gap
                self._complete = False
        self._seq = seq
        self._last_heard = now
        c["datagrams"] += 1
        step = (ts - self._ts_raw) & 0xFFFFFFFF
        self._ts += step - (1 << 32) if step >= 1 << 31 else step
        self._ts_raw = ts
        if self._unit_ts is not None and self._ts != self._unit_ts:
            unit = self._emit(False)  # a newer frame began before this one's marker
            if unit is not None:
                out.append(unit)
        self._unit_ts = self._ts
        self._payload(memoryview(datagram)[start:end])
        if b1 & 0x80:
            unit = self._emit(True)
            if unit is not None:
                out.append(unit)
        return out

    def _payload(self, p: memoryview) -> None:
        """Append the NAL units of one packet's payload ``p`` (RFC 6184 5.6-5.8)."""
        kind = p[0] & 0x1F
        if 1 <= kind <= 23:  # a single NAL unit packet
            self._in_fu = False
            self._nal(kind, p)
        elif kind == STAP_A:
            self._in_fu = False
            i = 1
            while i + 2 < len(p):
                size = (p[i] << 8) | p[i + 1]
                nal = p[i + 2 : i + 2 + size]
                if size == 0 or len(nal) < size:
                    self._complete = False
                    break
                self._nal(nal[0] & 0x1F, nal)
                i += 2 + size
        elif kind == FU_A and len(p) > 2:
            fu = p[1]
            if fu & 0x80:  # the first fragment: rebuild the NAL header
                if self._in_fu:
                    self._complete = False  # the previous one lost its end
                self._in_fu = True
                nal_kind = fu & 0x1F
                self._keyframe |= nal_kind in (NAL_IDR, NAL_SPS)
                self._parts += (_START, bytes(((p[0] & 0xE0) | nal_kind,)), bytes(p[2:]))
            elif self._in_fu:
                self._parts.append(bytes(p[2:]))
            else:
                self._complete = False  # a fragment whose start was lost: dropped
                return
            if fu & 0x40:
                self._in_fu = False
        else:
            self.counters["unsupported"] += 1
            self._complete = False

    def _nal(self, kind: int, nal: memoryview) -> None:
        self._keyframe |= kind in (NAL_IDR, NAL_SPS)
        self._parts += (_START, bytes(nal))
