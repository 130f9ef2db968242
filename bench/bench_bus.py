"""Benchmark of the communication layer: msgpack codec cost and one-host Zenoh latency.

``python -m bench.bench_bus`` prints the figures; ``run() -> dict`` returns them (times in
microseconds / milliseconds as the keys say). Latency is measured as a ping-pong between
this process and an echo process (``--echo``) that decodes each message with
:meth:`common.bus.Bus.subscribe` and publishes it back with :meth:`Bus.publish`; the
one-way figure is half the round trip, so it includes one encode, one Zenoh hop over
loopback TCP and one validated decode. Peer to peer with explicit endpoints, and the
Plan once more through a router opened from Python (both ends clients).
"""

from __future__ import annotations

import argparse
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.bus import Bus, open_router, open_session
from common.config import build_config, load_config
from common.messages import (
    Command,
    Estimate,
    Frame,
    Health,
    Message,
    Plan,
    PowerCommand,
    Truth,
    VehicleStatus,
    decode,
    encode,
)
from seaservo.procs import ProcessGroup, ServiceSpec, free_tcp_ports, nested, write_toml

REPO = Path(__file__).resolve().parents[1]
N_SMALL = 300  # pings per small message type
N_FRAME = 60  # pings per frame type
N_CODEC = 2000  # encode/decode repetitions per message type (small types)


def sample_messages() -> dict[str, Message]:
    """Return one representative message per type, keyed by a short name."""
    N = 20
    plan = Plan(
        stamp=1.0, k=10, plan_id=3, k_start=11, dt=0.15,
        controls=[[0.2, -0.1, 0.05]] * N, states=[[-1.2, 0.45, 0.1, 0.4]] * (N + 1),
        d_i=5, solve_ms=3.2, status="optimal", J=1.25,
    )  # fmt: skip
    return {
        "plan_N20": plan,
        "estimate": Estimate(
            stamp=1.0,
            k=10,
            ok=True,
            wake_id=4,
            frame_stamp=0.98,
            state=[-1.2, 0.45, 0.1, 0.401],
            covariance=[1e-4] * 16,
            reproj_px=0.3,
            n_corners=4,
            range_m=1.3,
        ),
        "power": PowerCommand(stamp=1.0, k=10, target="vision", state="awake", wake_id=4),
        "command": Command(stamp=1.0, k=10, u=0.2, w=-0.1, r=0.05, mode="guided", neutral=False),
        "status": VehicleStatus(
            stamp=1.0,
            k=10,
            armed=True,
            mode="GUIDED",
            attitude=[0.0, 0.0, 1.0],
            depth=2.0,
            link_ok=True,
            engaged=True,
        ),
        "health": Health(
            stamp=1.0,
            k=10,
            service="planner",
            state="ok",
            counters={f"c{i}": i for i in range(10)},
        ),
        "truth": Truth(stamp=1.0, k=10, state=[-1.2, 0.45, 0.1, 0.4]),
        "frame_gray8_640x480": Frame(
            stamp=1.0,
            k=10,
            seq=1,
            camera_stamp=0.99,
            width=640,
            height=480,
            encoding="gray8",
            data=bytes(640 * 480),
        ),
        "frame_bgr8_640x480": Frame(
            stamp=1.0,
            k=10,
            seq=1,
            camera_stamp=0.99,
            width=640,
            height=480,
            encoding="bgr8",
            data=bytes(640 * 480 * 3),
        ),
    }


def _per_call_us(fn: Any, n: int) -> float:
    """Return the median over 5 batches of the per-call time of ``fn()`` in us."""
    batches = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(batches)


def codec_costs() -> dict[str, dict[str, float]]:
    """Return, per message type, its payload size (B) and encode / decode time (us)."""
    out: dict[str, dict[str, float]] = {}
    for name, msg in sample_messages().items():
        data, cls = encode(msg), type(msg)
        n = N_CODEC if len(data) < 10_000 else 50
        out[name] = {
            "bytes": len(data),
            "encode_us": round(_per_call_us(lambda m=msg: encode(m), n), 2),
            "decode_us": round(_per_call_us(lambda d=data, c=cls: decode(d, c), n), 2),
        }
    return out


def _ping_key(vid: str, name: str) -> str:
    return f"seaservo/{vid}/bench/ping/{name}"


def _pong_key(vid: str, name: str) -> str:
    return f"seaservo/{vid}/bench/pong/{name}"


def _republisher(bus: Bus, key: str) -> Callable[[Message], None]:
    """Return a callback that publishes each message it gets on ``key``."""

    def republish(msg: Message) -> None:
        bus.publish(key, msg)

    return republish


def _echo(config: str) -> int:
    """Echo every benchmark message back (the ``--echo`` process); return the exit code."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = load_config(config)
    with open_session(cfg, "echo") as bus:
        for name, msg in sample_messages().items():
            pong = _pong_key(bus.vehicle_id, name)
            bus.has_subscribers(pong, type(msg))  # declares the publisher outside callbacks
            bus.subscribe(_ping_key(bus.vehicle_id, name), type(msg), _republisher(bus, pong))
        stop.wait()
    return 0


def _ping_pong(bus: Bus, name: str, msg: Message, n: int) -> dict[str, float]:
    """Return one-way latency figures (ms) of ``n`` ping-pongs of ``msg`` via the echo."""
    got = threading.Event()
    arrivals: list[float] = []

    def on_pong(_m: Message) -> None:
        arrivals.append(time.perf_counter())
        got.set()

    ping = _ping_key(bus.vehicle_id, name)
    sub = bus.subscribe(_pong_key(bus.vehicle_id, name), type(msg), on_pong)
    deadline = time.monotonic() + 10
    while not bus.has_subscribers(ping, type(msg)) and time.monotonic() < deadline:
        time.sleep(0.01)
    rtts: list[float] = []
    lost = 0
    for i in range(n + 5):  # the first 5 warm up
        got.clear()
        t0 = time.perf_counter()
        bus.publish(ping, msg)
        if not got.wait(1.0):
            lost += 1
            continue
        if i >= 5:
            rtts.append(arrivals[-1] - t0)
        time.sleep(0.002)
    sub.undeclare()
    if not rtts:
        return {"lost": lost}
    rtts.sort()
    one_way = [r / 2 * 1e3 for r in rtts]
    return {
        "one_way_median_ms": round(statistics.median(one_way), 3),
        "one_way_p95_ms": round(one_way[int(0.95 * (len(one_way) - 1))], 3),
        "rtt_median_ms": round(statistics.median(rtts) * 1e3, 3),
        "n": len(rtts),
        "lost": lost,
    }


def latencies(client_via_router: bool = False) -> dict[str, dict[str, float]]:
    """Return ping-pong latency figures per message type against an echo process."""
    port, rport = free_tcp_ports(2)
    if client_via_router:
        overrides: dict[str, Any] = {
            "bus.mode": "client",
            "bus.router.listen": [f"tcp/127.0.0.1:{rport}"],
        }
        mine: dict[str, Any] = overrides
    else:
        overrides = {"bus.listen": [], "bus.connect": [f"tcp/127.0.0.1:{port}"]}
        mine = {"bus.listen": [f"tcp/127.0.0.1:{port}"], "bus.connect": []}
    messages = sample_messages()
    if client_via_router:
        messages = {"plan_N20": messages["plan_N20"]}
    with tempfile.TemporaryDirectory() as tmp:
        cfg_file = write_toml(Path(tmp) / "echo.toml", nested(overrides))
        cfg = build_config(None, mine)
        router = open_router(cfg) if client_via_router else None
        try:
            with open_session(cfg, "bench") as bus:
                argv = [sys.executable, "-m", "bench.bench_bus", "--echo", str(cfg_file)]
                group = ProcessGroup([ServiceSpec("echo", argv)], log_dir=Path(tmp), cwd=REPO)
                with group:
                    group.wait_alive(bus, timeout=20.0)
                    return {
                        name: _ping_pong(bus, name, msg, N_FRAME if "frame" in name else N_SMALL)
                        for name, msg in messages.items()
                    }
        finally:
            if router is not None:
                router.close()


def run() -> dict[str, Any]:
    """Measure and return codec costs and loopback latencies (see the module docstring)."""
    return {
        "codec": codec_costs(),
        "latency_peer": latencies(),
        "latency_via_router": latencies(client_via_router=True),
    }


def report(result: dict[str, Any]) -> str:
    """Return the figures of :func:`run` as a short table."""
    lines = [
        f"{'message':22s} {'bytes':>8s} {'enc us':>8s} {'dec us':>8s} "
        f"{'1-way med ms':>12s} {'p95 ms':>8s} {'lost':>5s}"
    ]
    peer = result["latency_peer"]
    for name, c in result["codec"].items():
        lat = peer.get(name, {})
        lines.append(
            f"{name:22s} {c['bytes']:8d} {c['encode_us']:8.2f} {c['decode_us']:8.2f} "
            f"{lat.get('one_way_median_ms', float('nan')):12.3f} "
            f"{lat.get('one_way_p95_ms', float('nan')):8.3f} {lat.get('lost', 0):5d}"
        )
    for name, lat in result["latency_via_router"].items():
        lines.append(
            f"{name + ' (router)':22s} {'':8s} {'':8s} {'':8s} "
            f"{lat.get('one_way_median_ms', float('nan')):12.3f} "
            f"{lat.get('one_way_p95_ms', float('nan')):8.3f} {lat.get('lost', 0):5d}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its report (or, with ``--echo F``, be the echo)."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_bus", description=__doc__)
    ap.add_argument("--echo", metavar="CONFIG", help="run as the echo process")
    args = ap.parse_args(argv)
    if args.echo:
        return _echo(args.echo)
    print(report(run()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
