"""Vision on a camera that streams all the time: CPU asleep vs awake, wake -> estimate latency
(issue 13).

A sender process streams simplant's camera as a BlueROV2 does (rendered frames of the
target at 0.9 m, H.264 by libx264 ``ultrafast``, RTP over UDP on loopback, 15 fps, a
keyframe every 15 frames = a 1 s GOP), each frame numbered in a corner patch, and prints
its capture times. In this process vision's stream source (common/video.py) and
the pose estimator read it as the vision service does:

- **asleep**: nothing is asked of the source for ``--asleep`` s; the receiver thread keeps
  the compressed packets of the current group of pictures. CPU per s of this process.
- **awake**: every new frame is decoded and estimated for ``--awake`` s (vision awake all
  the time, as a periodic MPC keeps it). CPU per s.
- **wakes**: ``--wakes`` wakes at random phases of the GOP (0.3-1.7 s apart, asleep in
  between): the time from the wake to an ok estimate, keyframe wait included (a wake
  before the first keyframe waits for it), and how many packets each wake decoded.
- **latency of a frame**: exposure (the sender's capture time) to arrival of its packet
  here, from the numbered frames: the minimum is what ``stream.latency_s`` stands
  for; and the position error through the codec against the raw rendered frame.

``python -m bench.bench_stream [--asleep 10] [--awake 10] [--wakes 60]``; nothing asserts.
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import time
from typing import Any

import numpy as np

from bench.util import stats
from common.config import default_config
from seaservo.procs import free_udp_port

FPS = 15.0
GOP = 15
#: The pose the target is seen from (m, rad): 0.9 m, a little off-axis.
POSE = [-0.9, 0.1, 0.05, 0.1]


def marked(image: np.ndarray, index: int) -> np.ndarray:
    """Return a grey ``image`` with ``index`` (mod 50) written as the grey level of a
    32x32 corner patch (survives the codec: a flat block)."""
    out = image.copy()
    out[:32, :32] = (index % 50) * 5
    return out


def index_of(image: np.ndarray) -> int:
    """Return the index (mod 50) :func:`marked` wrote into ``image``."""
    return round(float(image[8:24, 8:24].mean()) / 5.0) % 50


def sender(port: int, duration_s: float) -> None:
    """Stream numbered frames to 127.0.0.1:``port`` for ``duration_s``; print "i t" per
    frame (index, capture monotonic s) and the streamer's counters at the end."""
    import cv2

    from services.simplant.camera import UnderwaterCamera
    from services.simplant.stream import CameraStreamer

    cfg = default_config()
    cam = UnderwaterCamera(cfg, 1)
    st = CameraStreamer(
        640, 480, FPS, gop=GOP, preset=cfg.simplant.stream_preset, crf=cfg.simplant.stream_crf,
        rtp_to=[f"127.0.0.1:{port}"],
    )  # fmt: skip
    t_end = time.monotonic() + duration_s
    t_next = time.monotonic()
    i = 0
    render_s = 0.0
    while time.monotonic() < t_end:
        t = time.monotonic()
        grey = cv2.cvtColor(cam.render(POSE, i), cv2.COLOR_BGR2GRAY)
        render_s += time.monotonic() - t
        st.push(marked(grey, i), t)
        print(f"{i} {t:.6f}", flush=True)
        i += 1
        t_next += 1.0 / FPS
        time.sleep(max(0.0, t_next - time.monotonic()))
    c = st.counters
    print(f"counters {c['frames']} {c['keyframes']} {c['bytes']} {c['encode_us']} {render_s:.4f}")
    st.close()


def _cpu_rate(fn: Any, seconds: float) -> float:
    """Return ms of this process's CPU per s of wall time while ``fn(deadline)`` runs."""
    c0, w0 = time.process_time(), time.monotonic()
    fn(w0 + seconds)
    return 1e3 * (time.process_time() - c0) / (time.monotonic() - w0)


def run(asleep_s: float = 10.0, awake_s: float = 10.0, wakes: int = 60) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring)."""
    from common.video import StreamSettings, StreamSource
    from services.vision.estimator import PoseEstimate, PoseEstimator, use_one_opencv_thread

    use_one_opencv_thread()
    cfg = default_config()
    port = free_udp_port()
    total = 3.0 + asleep_s + awake_s + wakes * 1.1 + 5.0
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.bench_stream", "--sender", str(port), str(total)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    src = StreamSource(f"rtp://127.0.0.1:{port}", StreamSettings.from_config(cfg.stream), 640, 480)
    est = PoseEstimator(cfg)
    arrivals: dict[int, float] = {}  # packet seq -> arrival, of decoded frames' indices
    decoded_index: list[tuple[int, float]] = []  # (frame index, arrival)
    errors: list[float] = []
    try:
        deadline = time.monotonic() + 10.0
        while src.latest() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        src.latest()

        def sleep_until(deadline: float) -> None:
            time.sleep(max(0.0, deadline - time.monotonic()))

        def awake(deadline: float) -> None:
            seq = 0
            while time.monotonic() < deadline:
                if not src.wait_packet(seq, 0.2):
                    continue
                f = src.latest()
                if f is None or f.seq == seq:
                    continue
                seq = f.seq
                r = est.estimate(f.image)
                decoded_index.append((index_of(f.image), f.arrival))
                arrivals[f.seq] = f.arrival
                if isinstance(r, PoseEstimate):
                    errors.append(float(np.linalg.norm(r.x[:3] - np.array(POSE[:3]))))

        decoded_before = src.counters["decoded_frames"]
        asleep_rate = _cpu_rate(sleep_until, asleep_s)
        decoded_asleep = src.counters["decoded_frames"] - decoded_before
        awake_rate = _cpu_rate(awake, awake_s)
        latency_ms: list[float] = []
        per_wake: list[int] = []
        rng = random.Random(5)
        last_seq = 0
        for _ in range(wakes):
            time.sleep(rng.uniform(0.3, 1.7))
            t0 = time.monotonic()
            while True:
                f = src.latest()
                if f is not None and f.seq > last_seq:
                    r = est.estimate(f.image)
                    if isinstance(r, PoseEstimate):
                        break
                src.wait_packet(last_seq if f is None else f.seq, 0.2)
            latency_ms.append(1e3 * (time.monotonic() - t0))
            per_wake.append(f.decoded)
            last_seq = f.seq
        counters = dict(src.counters)
    finally:
        src.close()
        out, _ = proc.communicate(timeout=total + 30)
    captures: dict[int, list[float]] = {}
    enc: dict[str, float] = {}
    for line in out.splitlines():
        parts = line.split()
        if parts[0] == "counters":
            frames, keys, nbytes, enc_us, render_s = parts[1:]
            enc = {
                "frames": int(frames), "keyframes": int(keys),
                "kbit_per_s": round(8 * int(nbytes) / 1e3 / max(int(frames) / FPS, 1e-9), 1),
                "encode_ms_per_frame": round(int(enc_us) / 1e3 / max(int(frames), 1), 3),
                "render_ms_per_frame": round(1e3 * float(render_s) / max(int(frames), 1), 3),
            }  # fmt: skip
        else:
            captures.setdefault(int(parts[0]) % 50, []).append(float(parts[1]))
    delays = []
    for index, arrival in decoded_index:
        before = [c for c in captures.get(index, []) if c <= arrival]
        if before:
            delays.append(1e3 * (arrival - max(before)))
    return {
        "fps": FPS,
        "gop_frames": GOP,
        "encoder": enc | {"preset": cfg.simplant.stream_preset, "crf": cfg.simplant.stream_crf},
        "cpu_ms_per_s": {"asleep": round(asleep_rate, 2), "awake": round(awake_rate, 2)},
        "asleep_over_awake": round(asleep_rate / awake_rate, 4) if awake_rate else float("nan"),
        "decoded_while_asleep": decoded_asleep,
        "wake_to_estimate_ms": stats(latency_ms, 2),
        "packets_decoded_per_wake": stats(per_wake, 1),
        "exposure_to_arrival_ms": stats(delays, 2)
        | {"min": round(min(delays), 2) if delays else float("nan")},
        "position_error_mm": stats([1e3 * e for e in errors], 3),
        "stream_latency_s_config": cfg.stream.latency_s,
        "counters": counters,
    }


def report(res: dict[str, Any]) -> str:
    """Return the figures as a few lines of text."""
    c, w, d = res["cpu_ms_per_s"], res["wake_to_estimate_ms"], res["exposure_to_arrival_ms"]
    e = res["encoder"]
    return "\n".join(
        [
            f"H.264 {e.get('preset')} crf {e.get('crf')}, {res['fps']:g} fps,"
            f" GOP {res['gop_frames']}: encode {e.get('encode_ms_per_frame')} ms/frame,"
            f" render {e.get('render_ms_per_frame')} ms/frame, {e.get('kbit_per_s')} kbit/s",
            f"vision CPU asleep {c['asleep']:.2f} ms/s, awake {c['awake']:.1f} ms/s:"
            f" asleep / awake {res['asleep_over_awake']:.4f} (decoded while asleep:"
            f" {res['decoded_while_asleep']})",
            f"wake -> estimate median {w['median']:.1f} ms, p95 {w['p95']:.1f}, max {w['max']:.1f}"
            f" ({w['n']} wakes; packets decoded per wake median"
            f" {res['packets_decoded_per_wake']['median']:g})",
            f"exposure -> arrival min {d['min']:.1f} ms, median {d['median']:.1f}"
            f" (stream.latency_s = {res['stream_latency_s_config']:g} s)",
            f"position error through the codec median {res['position_error_mm']['median']:.2f} mm",
        ]
    )


def main() -> None:
    """Command line: run and print the figures (or be the sender)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--asleep", type=float, default=10.0)
    ap.add_argument("--awake", type=float, default=10.0)
    ap.add_argument("--wakes", type=int, default=60)
    ap.add_argument("--sender", nargs=2, metavar=("PORT", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sender:
        sender(int(args.sender[0]), float(args.sender[1]))
        return
    print(report(run(args.asleep, args.awake, args.wakes)))


if __name__ == "__main__":
    main()
