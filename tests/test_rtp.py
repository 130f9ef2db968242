"""RTP/H.264 depacketization without FFmpeg (common/rtp.py): against simplant's packetizer
and against FFmpeg's own RTP muxer, an independent implementation of RFC 6184; lost,
late, foreign and malformed packets; and the stream source's capture times through it
and through FFmpeg, which must agree."""

from __future__ import annotations

import itertools
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from bench.bench_stream import index_of
from common.rtp import RTP_CLOCK_HZ, AccessUnit, H264Depacketizer
from common.video import StreamSettings, StreamSource, rtp_sdp
from seaservo.procs import free_udp_port
from services.simplant.stream import H264Encoder, RtpPacketizer, nal_units
from tests._camera_support import FPS, Sender, streamer, wait_for

RNG = np.random.default_rng(11)


def _rand(n: int) -> bytes:
    # no 00 00 0x inside, as an encoder's emulation prevention guarantees
    return bytes(int(b) | 0x10 for b in RNG.integers(0, 256, n, dtype=np.uint8))


def _units(n: int = 12) -> list[bytes]:
    """Annex-B access units: an IDR group (SPS, PPS, a large IDR) then P-frames."""
    out = []
    for i in range(n):
        if i % 6 == 0:
            nals = [b"\x67" + _rand(8), b"\x68" + _rand(3), b"\x65" + _rand(6000)]
        else:
            nals = [b"\x41" + _rand(int(RNG.integers(20, 3000)))]
        out.append(b"".join(b"\x00\x00\x00\x01" + n for n in nals))
    return out


def _push_all(dep: H264Depacketizer, packets: list[bytes], t0: float = 0.0) -> list[AccessUnit]:
    out: list[AccessUnit] = []
    for i, p in enumerate(packets):
        out += dep.push(p, t0 + 0.001 * i)
    return out


def _packets(units: list[bytes], pk: RtpPacketizer | None = None) -> list[list[bytes]]:
    pk = pk or RtpPacketizer(ssrc=7)
    return [pk.packetize(u, 100.0 + i / FPS) for i, u in enumerate(units)]


def test_simplants_packets_come_back_as_the_access_units_that_were_sent() -> None:
    units = _units()
    per_unit = _packets(units)
    assert any(len(p) > 3 for p in per_unit)  # FU-A fragments are in it
    dep = H264Depacketizer()
    got = _push_all(dep, [p for ps in per_unit for p in ps])
    assert [nal_units(a.data) for a in got] == [nal_units(u) for u in units]
    assert [a.keyframe for a in got] == [i % 6 == 0 for i in range(len(units))]
    assert all(a.complete for a in got)
    steps = {b.timestamp - a.timestamp for a, b in itertools.pairwise(got)}
    assert steps == {RTP_CLOCK_HZ // 15}
    assert dep.counters["lost"] == 0 and dep.counters["datagrams"] == sum(map(len, per_unit))


def test_ffmpegs_rtp_muxer_an_independent_packetizer_is_read_and_every_frame_decodes() -> None:
    import av

    port = free_udp_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(2.0)
    out = av.open(f"rtp://127.0.0.1:{port}", "w", format="rtp")
    stream = out.add_stream("libx264", rate=15)
    stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
    stream.options = {"preset": "ultrafast", "tune": "zerolatency", "g": "5", "bf": "0"}
    sent = 0
    datagrams: list[bytes] = []
    try:
        for i in range(20):
            img = np.full((240, 320), 40 + 5 * i, dtype=np.uint8)
            img[40:200, 60 + 5 * i : 120 + 5 * i] = 250  # a moving bar
            frame = av.VideoFrame.from_ndarray(img, format="gray")
            frame.pts = i
            for packet in stream.encode(frame):
                out.mux(packet)
                sent += 1
        for packet in stream.encode(None):
            out.mux(packet)
            sent += 1
        while True:
            try:
                datagrams.append(rx.recv(65536))
            except TimeoutError:
                break
            rx.settimeout(0.3)
    finally:
        out.close()
        rx.close()
    dep = H264Depacketizer()
    units = _push_all(dep, datagrams)
    assert len(units) == sent == 20 and all(u.complete for u in units)
    assert [u.keyframe for u in units] == [i % 5 == 0 for i in range(20)]
    dec = av.CodecContext.create("h264", "r")
    images = []
    for u in units:
        images += [f.to_ndarray(format="gray") for f in dec.decode(av.Packet(u.data))]
    images += [f.to_ndarray(format="gray") for f in dec.decode(None)]
    assert len(images) == 20
    bars = [int(np.argmax(im[120] > 200)) for im in images]
    assert all(abs(b - (60 + 5 * i)) <= 2 for i, b in enumerate(bars)), bars


def test_a_lost_fragment_or_marker_makes_that_frame_incomplete_and_the_next_one_whole() -> None:
    units = _units(8)
    per_unit = _packets(units)
    # the IDR of frame 0 loses a fragment in its middle; the IDR of frame 6 its marker packet
    mid = len(per_unit[0]) // 2
    per_unit[0] = per_unit[0][:mid] + per_unit[0][mid + 1 :]
    per_unit[6] = per_unit[6][:-1]
    dep = H264Depacketizer()
    got = _push_all(dep, [p for ps in per_unit for p in ps])
    assert len(got) == 8
    assert [a.complete for a in got] == [False] + [True] * 5 + [False, True]
    assert dep.counters["lost"] == 2
    assert got[1].data == units[1] and got[7].data == units[7]  # the frames after are whole


def test_the_timestamp_unwraps_past_two_to_the_32() -> None:
    pk = RtpPacketizer(ssrc=1)
    pk._ts_origin = (1 << 32) - 3 * RTP_CLOCK_HZ // 15  # wraps at the fourth frame
    units = _units(8)
    got = _push_all(H264Depacketizer(), [p for ps in _packets(units, pk) for p in ps])
    steps = [b.timestamp - a.timestamp for a, b in itertools.pairwise(got)]
    assert steps == [RTP_CLOCK_HZ // 15] * 7


def _rtp(payload: bytes, seq: int, ts: int = 0, marker: bool = True, ssrc: int = 5,
         b0: int = 0x80, extra: bytes = b"") -> bytes:  # fmt: skip
    return struct.pack("!BBHII", b0, (0x80 if marker else 0) | 96, seq, ts, ssrc) + extra + payload


def test_stap_a_csrcs_a_header_extension_and_padding_are_read() -> None:
    sps, pps, idr = b"\x67" + _rand(6), b"\x68" + _rand(2), b"\x65" + _rand(50)
    stap = b"\x18" + b"".join(struct.pack("!H", len(n)) + n for n in (sps, pps))
    csrc = struct.pack("!II", 1, 2)  # CC = 2
    ext = struct.pack("!HH", 0xBEDE, 1) + b"\x00" * 4  # one word of extension
    pad = b"\x00\x00\x03"  # padding: 3 bytes, the last says so
    dep = H264Depacketizer()
    assert dep.push(_rtp(stap, 1, marker=False, b0=0x82, extra=csrc), 0.0) == []
    got = dep.push(_rtp(idr + pad, 2, b0=0xB0, extra=ext), 0.0)  # P and X bits
    assert len(got) == 1 and got[0].complete and got[0].keyframe
    assert nal_units(got[0].data) == [sps, pps, idr]


def test_late_foreign_and_malformed_packets_are_counted_and_dropped_never_raised() -> None:
    dep = H264Depacketizer(switch_after_s=1.0)
    nal = b"\x41" + _rand(40)
    assert len(dep.push(_rtp(nal, 10, ts=0), 0.0)) == 1
    assert dep.push(_rtp(nal, 9, ts=0), 0.01) == []  # older: late
    assert dep.push(_rtp(nal, 10, ts=0), 0.01) == []  # a duplicate: late too
    assert dep.push(_rtp(nal, 500, ts=3000, ssrc=99), 0.02) == []  # another sender
    assert dep.counters["late"] == 2 and dep.counters["foreign"] == 1 and dep.ssrc == 5
    assert len(dep.push(_rtp(nal, 11, ts=6000), 0.1)) == 1
    # the followed sender silent for longer than switch_after_s: the newcomer is followed
    got = dep.push(_rtp(nal, 501, ts=9000, ssrc=99), 1.5)
    assert len(got) == 1 and dep.ssrc == 99 and dep.counters["ssrc_changes"] == 1
    for bad in (b"", b"\x80", b"\x40" + b"\x00" * 20, _rtp(b"", 12)):
        assert dep.push(bad, 2.0) == []
    assert dep.counters["not_rtp"] == 4
    assert dep.push(_rtp(b"\x1d\x80\x05", 502, ts=12000, ssrc=99), 2.0) == []  # FU-B
    assert dep.counters["unsupported"] == 1
    rng = np.random.default_rng(2)
    for _ in range(5000):  # random datagrams, some with an RTP header and our SSRC
        junk = rng.integers(0, 256, int(rng.integers(0, 1500)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:
            junk = _rtp(junk, int(rng.integers(0, 65536)), int(rng.integers(0, 1 << 32)), ssrc=99)
        for unit in dep.push(junk, 2.0):
            assert isinstance(unit.data, bytes)


def test_the_capture_times_through_seaservos_receiver_and_ffmpegs_agree(tmp_path: Path) -> None:
    """The same stream to two ports, one read by common/rtp.py, one by FFmpeg through an
    SDP: the capture time each gives a frame differs by less than a few ms (FFmpeg's parser
    hold, one frame interval, taken out), so stream.latency_s means one thing for both."""
    p1, p2 = free_udp_port(), free_udp_port()
    sdp = tmp_path / "s.sdp"
    sdp.write_text(rtp_sdp("127.0.0.1", p2), encoding="ascii")
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{p1}", f"127.0.0.1:{p2}"]))
    ours = StreamSource(f"rtp://127.0.0.1:{p1}", StreamSettings(timeout_s=1.0), 640, 480)
    theirs = StreamSource(f"sdp:{sdp}", StreamSettings(timeout_s=1.0), 640, 480)
    assert ours.receiver == "seaservo" and theirs.receiver == "ffmpeg"
    try:
        sender.start()
        assert wait_for(
            lambda: ours.counters["keyframes"] >= 2 and theirs.counters["keyframes"] >= 2
        )
        got: tuple[dict[int, tuple[float, float]], ...] = ({}, {})
        seqs = [0, 0]
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            for k, src in enumerate((ours, theirs)):
                if src.wait_packet(seqs[k], 0.02) and (f := src.latest()) is not None:
                    seqs[k] = f.seq
                    got[k][index_of(f.image)] = (f.capture, f.arrival)
        both = sorted(set(got[0]) & set(got[1]))
        assert len(both) >= 15, (got[0].keys(), got[1].keys())
        diffs = [abs(got[0][i][0] - got[1][i][0]) for i in both]
        assert max(diffs) < 0.008, diffs
        # FFmpeg had each frame a frame interval later (its parser's hold); ours did not
        later = [got[1][i][1] - got[0][i][1] for i in both]
        assert float(np.median(later)) > 0.5 / FPS, later
        assert ours.counters["rtp_lost"] == 0
    finally:
        ours.close()
        theirs.close()
        sender.close()


def test_a_port_that_cannot_be_bound_is_a_problem_retried_not_a_crash() -> None:
    port = free_udp_port()
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", port))
    source = StreamSource(
        f"rtp://127.0.0.1:{port}",
        StreamSettings(timeout_s=0.5, reconnect_min_s=0.1, reconnect_max_s=0.2),
        640,
        480,
    )
    try:
        assert wait_for(lambda: source.counters["connect_failures"] >= 2, 3.0)
        assert "cannot listen" in source.problem_now()
        holder.close()
        sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
        try:
            assert wait_for(lambda: source.latest() is not None, 10.0), source.counters
            assert source.problem_now() == ""
        finally:
            sender.close()
    finally:
        holder.close()
        source.close()


@pytest.mark.parametrize("bad", ["rtp://127.0.0.1", "rtp://:5600", "rtp://h:0", "rtp://h:70000"])
def test_an_rtp_spec_without_host_and_port_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="rtp://HOST:PORT"):
        StreamSource(bad, StreamSettings(), 640, 480)


def test_the_encoder_s_units_round_trip_through_the_packetizer() -> None:
    enc = H264Encoder(320, 240, FPS, gop=5, preset="ultrafast", crf=23)
    pk = RtpPacketizer()
    units: list[bytes] = []
    packets: list[bytes] = []
    for i in range(10):
        img = np.full((240, 320), 20 * i % 255, dtype=np.uint8)
        for f in enc.encode(img, 1.0 + i / FPS):
            units.append(f.data)
            packets += pk.packetize(f.data, f.t)
    got = _push_all(H264Depacketizer(), packets)
    assert [nal_units(a.data) for a in got] == [
        [n for n in nal_units(u) if n[0] & 0x1F != 9] for u in units
    ]


def test_a_frame_decoded_after_a_lost_packet_is_damaged_until_the_next_keyframe() -> None:
    port = free_udp_port()
    source = StreamSource(f"rtp://127.0.0.1:{port}", StreamSettings(timeout_s=2.0), 320, 240)
    enc = H264Encoder(320, 240, FPS, gop=5, preset="ultrafast", crf=23)
    pk = RtpPacketizer()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(first: int, last: int, drop: int = -1) -> None:
        for i in range(first, last):
            img = np.full((240, 320), 30 + 10 * i, dtype=np.uint8)
            for f in enc.encode(img, 5.0 + i / FPS):
                for packet in pk.packetize(f.data, f.t):
                    if i != drop:
                        tx.sendto(packet, ("127.0.0.1", port))
            time.sleep(0.01)

    try:
        assert wait_for(lambda: source.counters["connects"] == 0 and source._sock is not None)
        send(0, 5, drop=2)  # a P-frame of the first group lost
        assert wait_for(lambda: (f := source.latest()) is not None and f.seq >= 4), source.counters
        frame = source._last
        assert frame is not None and frame.damaged
        assert source.counters["rtp_lost"] >= 1 and source.counters["corrupt_packets"] == 1
        send(5, 10)  # the next group, whole
        assert wait_for(lambda: (f := source.latest()) is not None and f.seq >= 9)
        assert source._last is not None and not source._last.damaged
    finally:
        tx.close()
        source.close()


def test_rtp_through_ffmpeg_stays_selectable_and_reads_the_same_port() -> None:
    """``stream.rtp_receiver = "ffmpeg"``: the rtp:// port is read by FFmpeg through an
    SDP written for it (the path before common/rtp.py), for comparison and as a fallback."""
    port = free_udp_port()
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
    source = StreamSource(
        f"rtp://127.0.0.1:{port}", StreamSettings(timeout_s=1.0, rtp_receiver="ffmpeg"), 640, 480
    )
    try:
        assert source.receiver == "ffmpeg" and source.transport == "rtp-h264"
        assert wait_for(lambda: source.latest() is not None), source.counters
        assert "datagrams" not in source.counters and source.problem_now() == ""
    finally:
        source.close()
        sender.close()
    assert source._sdp_dir is None  # its SDP removed at close
