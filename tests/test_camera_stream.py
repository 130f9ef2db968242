"""The camera stream as a BlueROV2 sends it: simplant's H.264 over RTP / RTSP, read by
vision's stream source (RTP on a UDP port by common/rtp.py, RTSP and SDP through FFmpeg,
decoded by FFmpeg), power-down included.

Every stream here runs on loopback between a sender in this process and a receiver thread;
each test picks free ports.
"""

from __future__ import annotations

import itertools
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench.bench_stream import index_of
from common.config import parse_hostport
from common.video import StreamSettings, StreamSource, rtp_sdp
from seaservo.procs import free_tcp_ports, free_udp_port
from services.simplant.stream import CameraStreamer, RtpPacketizer, nal_units
from services.vision.estimator import NoEstimate, PoseEstimate, PoseEstimator, Reason
from tests._camera_support import CFG, FPS, GOP, Sender, X, streamer, wait_for


@pytest.fixture
def rtp_pair() -> Iterator[tuple[Sender, StreamSource]]:
    port = free_udp_port()
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"]))
    source = StreamSource(f"rtp://127.0.0.1:{port}", StreamSettings(timeout_s=1.0), 640, 480)
    try:
        yield sender.start(), source
    finally:
        source.close()
        sender.close()


def test_rtp_packets_split_large_nal_units_into_fu_a_and_mark_the_end_of_the_frame() -> None:
    rng = np.random.default_rng(3)
    sps, pps = bytes([0x67, 1, 2, 3]), bytes([0x68, 4, 5])
    idr = bytes([0x65]) + rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    au = b"\x00\x00\x00\x01" + sps + b"\x00\x00\x00\x01" + pps + b"\x00\x00\x01" + idr
    assert nal_units(au) == [sps, pps, idr]
    pk = RtpPacketizer(ssrc=0x1234, max_packet=1400)
    packets = pk.packetize(au, t=10.0)
    assert all(len(p) <= 1400 for p in packets)
    heads = [struct.unpack("!BBHII", p[:12]) for p in packets]
    assert all(h[0] == 0x80 and h[1] & 0x7F == 96 and h[4] == 0x1234 for h in heads)
    assert [h[1] >> 7 for h in heads] == [0] * (len(packets) - 1) + [1]  # marker at the end
    seqs = [h[2] for h in heads]
    assert all((b - a) % 65536 == 1 for a, b in itertools.pairwise(seqs))
    assert len({h[3] for h in heads}) == 1  # one timestamp per frame
    assert packets[0][12:] == sps and packets[1][12:] == pps
    # the FU-A fragments of the IDR reassemble to it (RFC 6184 5.8)
    frags = [p[12:] for p in packets[2:]]
    assert all(f[0] & 0x1F == 28 and f[1] & 0x1F == 5 for f in frags)
    assert frags[0][1] & 0x80 and frags[-1][1] & 0x40
    assert not any(f[1] & 0xC0 for f in frags[1:-1])
    rebuilt = bytes([(frags[0][0] & 0xE0) | 5]) + b"".join(f[2:] for f in frags)
    assert rebuilt == idr
    assert pk.sprop_parameter_sets()  # known from the in-band SPS / PPS
    assert pk.timestamp(11.0) - pk.timestamp(10.0) == 90_000  # 90 kHz clock


def test_a_stream_over_rtp_gives_the_newest_frame_decoded_from_its_keyframe(
    rtp_pair: tuple[Sender, StreamSource],
) -> None:
    sender, source = rtp_pair
    assert wait_for(lambda: source.counters["keyframes"] >= 2), source.counters
    time.sleep(0.3)
    assert source.counters["decoded_frames"] == 0  # nothing is decoded until asked
    before = sender.sent
    frame = source.latest()
    after = sender.sent
    assert frame is not None and frame.image.shape == (480, 640)
    # the newest frame there was (complete at its marker bit), or one the sender sent
    # meanwhile
    recent = {i % 50 for i in range(before - 1, after)}
    assert index_of(frame.image) in recent, (index_of(frame.image), before, after)
    assert 1 <= frame.decoded <= GOP  # from the keyframe of its group, never more
    assert frame.capture <= frame.arrival
    # while awake, only what came since is decoded
    assert source.wait_packet(frame.seq, 2.0)
    nxt = source.latest()
    assert nxt is not None and nxt.seq > frame.seq and nxt.decoded == nxt.seq - frame.seq
    # asked again when nothing new came, nothing more is decoded
    sender.pause()
    time.sleep(0.3)
    last = source.latest()
    decoded = source.counters["decoded_frames"]
    again = source.latest()
    assert again is not None and last is not None and again.seq == last.seq
    assert source.counters["decoded_frames"] == decoded
    est = PoseEstimator(CFG).estimate(nxt.image)
    assert isinstance(est, PoseEstimate), est
    assert np.linalg.norm(est.x[:3] - np.array(X[:3])) < 0.01  # through the codec


def test_a_resting_caller_puts_the_receiver_back_to_keeping_and_the_next_ask_is_fresh(
    rtp_pair: tuple[Sender, StreamSource],
) -> None:
    """After an ask the receiver depacketizes each datagram as it comes (for a second);
    after :meth:`StreamSource.rest` it keeps them raw again at once, and the next ask still
    gives the newest frame."""
    sender, source = rtp_pair
    assert wait_for(lambda: source.counters["keyframes"] >= 2), source.counters
    assert source.latest() is not None
    passes = source.counters["awake_passes"]
    time.sleep(0.5)
    awake = source.counters["awake_passes"] - passes
    assert awake >= 0.5 * FPS * 0.5, awake  # about one pass a frame while awake
    source.rest()
    time.sleep(0.1)  # the pass in flight ends
    passes = source.counters["awake_passes"]
    time.sleep(0.5)
    assert source.counters["awake_passes"] == passes  # resting: none
    before = sender.sent
    frame = source.latest()
    after = sender.sent
    assert frame is not None
    assert index_of(frame.image) in {i % 50 for i in range(before - 1, after)}


def test_rtsp_server_serves_ffmpegs_client_over_tcp_and_udp() -> None:
    port = free_tcp_ports(1)[0]
    sender = Sender(streamer(rtsp=f"127.0.0.1:{port}/video0")).start()
    try:
        for transport in ("tcp", "udp"):
            source = StreamSource(
                f"rtsp://127.0.0.1:{port}/video0",
                StreamSettings(timeout_s=1.0, rtsp_transport=transport),
                640,
                480,
            )
            try:
                assert wait_for(lambda s=source: s.latest() is not None), (
                    transport,
                    source.counters,
                )
                assert source.transport == "rtsp" and source.problem_now() == ""
            finally:
                source.close()
        assert sender.streamer.rtsp is not None
        assert wait_for(lambda: sender.streamer.rtsp.playing == 0)  # type: ignore[union-attr]
        # a request for another path is refused, the server goes on
        with socket.create_connection(("127.0.0.1", port), timeout=2.0) as s:
            s.sendall(b"DESCRIBE rtsp://127.0.0.1/nope RTSP/1.0\r\nCSeq: 1\r\n\r\n")
            assert s.recv(200).startswith(b"RTSP/1.0 404")
            s.sendall(b"garbage\r\n\r\n")
            assert s.recv(200).startswith(b"RTSP/1.0 400")
    finally:
        sender.close()


def test_a_stream_that_stops_is_reported_lost_and_comes_back_when_it_returns(
    rtp_pair: tuple[Sender, StreamSource],
) -> None:
    sender, source = rtp_pair
    assert wait_for(lambda: source.latest() is not None)
    assert source.problem_now() == ""
    sender.pause()
    assert wait_for(lambda: source.problem_now() != "", 3.0)  # within about timeout_s
    assert "lost" in source.problem_now()
    assert wait_for(lambda: source.counters["losses"] >= 1, 6.0), source.counters
    sender.start()
    assert wait_for(lambda: source.problem_now() == "" and source.latest() is not None, 15.0), (
        source.counters,
        source.problem,
    )
    assert source.counters["connects"] >= 2


def test_garbage_on_the_port_is_skipped_and_the_stream_goes_on(
    rtp_pair: tuple[Sender, StreamSource],
) -> None:
    _sender, source = rtp_pair
    assert wait_for(lambda: source.latest() is not None)
    before = source.latest() or source._last
    assert before is not None
    port = int(source.spec.rsplit(":", 1)[1])
    rng = np.random.default_rng(7)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for n in range(200):
            junk = rng.integers(0, 256, int(rng.integers(1, 1400)), dtype=np.uint8).tobytes()
            if n % 2:  # an RTP header with our payload type and a broken payload
                junk = struct.pack("!BBHII", 0x80, 96, n, 0, 0x42) + junk
            s.sendto(junk, ("127.0.0.1", port))
    print("after garbage:", source.counters)
    # the stream goes on: newer frames decode and give a pose
    assert source.wait_packet(before.seq + 20, 5.0)
    assert wait_for(lambda: source.latest() is not None and source.problem_now() == "")
    after = source._last
    assert after is not None and after.seq > before.seq
    est = PoseEstimator(CFG).estimate(after.image)
    assert isinstance(est, PoseEstimate), est


def test_frames_of_another_size_are_counted_and_refused_by_the_estimator() -> None:
    port = free_udp_port()
    small = CameraStreamer(320, 240, FPS, gop=GOP, preset="ultrafast", crf=23,
                           rtp_to=[f"127.0.0.1:{port}"])  # fmt: skip
    sender = Sender(small, shape=(240, 320)).start()
    source = StreamSource(f"rtp://127.0.0.1:{port}", StreamSettings(), 640, 480)
    try:
        assert wait_for(lambda: source.latest() is not None)
        frame = source.latest() or source._last
        assert frame is not None and frame.image.shape == (240, 320)
        assert source.counters["wrong_size"] >= 1
        est = PoseEstimator(CFG).estimate(frame.image)
        assert isinstance(est, NoEstimate) and est.reason == Reason.WRONG_SIZE
    finally:
        source.close()
        sender.close()


def test_a_user_sdp_file_describes_an_rtp_stream(tmp_path: Path) -> None:
    port = free_udp_port()
    sdp = tmp_path / "camera.sdp"
    sdp.write_text(rtp_sdp("0.0.0.0", port), encoding="ascii")
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
    source = StreamSource(f"sdp:{sdp}", StreamSettings(), 640, 480)
    try:
        assert wait_for(lambda: source.latest() is not None)
        assert source.transport == "rtp-h264"
    finally:
        source.close()
        sender.close()
    with pytest.raises(FileNotFoundError):
        StreamSource(f"sdp:{tmp_path / 'missing.sdp'}", StreamSettings(), 640, 480)
    with pytest.raises(ValueError, match="rtp://HOST:PORT"):
        StreamSource("rtp://127.0.0.1", StreamSettings(), 640, 480)


def test_a_stream_nobody_sends_is_a_clear_problem_not_a_crash() -> None:
    source = StreamSource(
        f"rtp://127.0.0.1:{free_udp_port()}", StreamSettings(timeout_s=0.5), 640, 480
    )
    try:
        assert source.latest() is None
        assert source.problem_now() != ""
        assert not source.wait_packet(0, 0.3)
    finally:
        source.close()
    assert parse_hostport("127.0.0.1:5600", "x") == ("127.0.0.1", 5600)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_hostport("5600", "simplant.stream_rtp entry")
