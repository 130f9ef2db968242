"""Benchmark: the actuator's per-step MAVLink work (``MavlinkLink.send_velocity``).

Measures, against the simulated ArduSub on loopback UDP, the wall time of one
``send_velocity`` call (clamp, map, pack, sign when enabled, send) in both command modes,
unsigned and signed, and the round trip from ``send_velocity`` to the vehicle having
applied the command. Run ``python -m bench.bench_actuator``; ``run()`` returns the figures.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import msgspec

from common.config import build_config
from seaservo.demo import PILOTLESS
from services.actuator.mavlink_link import MavlinkLink
from services.simplant.vehicle import ArduSubVehicle


def _pair(command_mode: str, key_file: str) -> tuple[MavlinkLink, ArduSubVehicle]:
    cfg = build_config(
        None,
        PILOTLESS  # no pilot: the link arms the vehicle (engage = "auto")
        | {
            "mavlink.url": "udpin:127.0.0.1:0",
            "mavlink.command_mode": command_mode,
            # ArduSub takes MANUAL_CONTROL only from its GCS ids
            "mavlink.identity": "gcs" if command_mode == "manual_control" else "companion",
            "mavlink.signing_key_file": key_file,
            "vehicle.signing_key_file": key_file,
        },
    )
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    vcfg = msgspec.structs.replace(cfg.vehicle, url=f"udpout:127.0.0.1:{link.local_address[1]}")
    return link, ArduSubVehicle(vcfg)


def _handshake(link: MavlinkLink, vehicle: ArduSubVehicle) -> None:
    import threading

    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            vehicle.poll(timeout_s=0.002)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        link.handshake()
    finally:
        stop.set()
        th.join()


def _measure(command_mode: str, key_file: str, n: int) -> dict[str, float]:
    link, vehicle = _pair(command_mode, key_file)
    try:
        _handshake(link, vehicle)
        per_call: list[float] = []
        for k in range(n):
            u = 0.15 * ((k % 7) / 3.0 - 1.0)
            t0 = time.perf_counter_ns()
            link.send_velocity(u, 0.1, -0.2)
            per_call.append((time.perf_counter_ns() - t0) * 1e-3)
            if k % 50 == 0:
                vehicle.poll()  # keep the vehicle's socket drained
                link.poll()
        rtt: list[float] = []
        for k in range(200):
            target = 0.1 if k % 2 else -0.1
            t0 = time.perf_counter_ns()
            link.send_velocity(target, 0.0, 0.0)
            while abs(vehicle.commanded_velocity()[0] - target) > 1e-3:
                vehicle.poll(timeout_s=0.001)
            rtt.append((time.perf_counter_ns() - t0) * 1e-3)
        per_call.sort()
        return {
            "send_velocity_median_us": statistics.median(per_call),
            "send_velocity_p95_us": per_call[int(0.95 * len(per_call))],
            "to_vehicle_median_us": statistics.median(rtt),
        }
    finally:
        link.endpoint.close()
        vehicle.close()


def run(n: int = 5000) -> dict[str, Any]:
    """Return the figures (microseconds) per command mode and signing, plus the target."""
    out: dict[str, Any] = {"target_send_velocity_median_us": 100.0, "calls": n}
    with tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "key"
        key.write_text("bench signing passphrase\n")
        for mode in ("guided_velocity", "manual_control"):
            for signed in (False, True):
                name = f"{mode}{'_signed' if signed else ''}"
                out[name] = _measure(mode, str(key) if signed else "", n)
    return out


def main() -> None:
    """Print the figures of :func:`run`."""
    res = run()
    print(
        f"actuator per-step MAVLink work ({res['calls']} calls each; target median "
        f"<= {res['target_send_velocity_median_us']:.0f} us)"
    )
    for name, fig in res.items():
        if isinstance(fig, dict):
            print(
                f"  {name:28s} send_velocity median {fig['send_velocity_median_us']:6.1f} us"
                f"  p95 {fig['send_velocity_p95_us']:6.1f} us"
                f"  to vehicle median {fig['to_vehicle_median_us']:7.1f} us"
            )


if __name__ == "__main__":
    main()
