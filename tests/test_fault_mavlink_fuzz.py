"""10,000 random and malformed MAVLink 2 frames at the actuator's MAVLink port during a
mission (docs/failure-modes.md): no crash, no command outside the input box, the mission
converges.

The distributed mission (``seaservo.demo.run_distributed``) flies with a relay between
simplant's vehicle and the actuator (as the vehicle's MAVLink router sits there) that
decodes every set-point on its way to the vehicle. A few seconds into the mission a
fuzzer sends 10,000 datagrams to the actuator's ``udpin`` port from its own socket, of
eight kinds: random bytes, MAVLink 2 frames with a wrong checksum, valid frames cut short,
frames with a length field that lies, MAVLink 1 frames, frames flagged as signed with a
garbage signature, oversized datagrams of frames back to back, and frames with a valid
checksum and random content of every message type of the dialect, from foreign system
ids and, for telemetry, the vehicle's own ids. A HEARTBEAT of the vehicle's own ids is not
sent: an unsigned link cannot tell a forged one from the autopilot's (MAVLink signing is
the answer to that, docs/vehicle.md).
"""

from __future__ import annotations

import random
import socket
import struct
import threading
import time
from collections.abc import Collection
from pathlib import Path
from typing import Any

from _mavlink_support import UdpRelay
from pymavlink.generator.mavcrc import x25crc
from test_mavlink_router import _Sniffer

from common.clock import now
from common.config import build_config
from common.mavlink_io import dialect
from seaservo.demo import DistributedRun, run_distributed
from seaservo.procs import ProcessGroup, free_udp_port, peer_port_overrides

N_FRAMES = 10_000
T_FUZZ = 6.0  # mission time the fuzz begins, s
DURATION = 30.0
#: telemetry the actuator reads from the vehicle (its own ids may carry nonsense values)
TELEMETRY = ("ATTITUDE", "VFR_HUD", "SYS_STATUS", "GLOBAL_POSITION_INT", "COMMAND_ACK",
             "SCALED_PRESSURE2", "STATUSTEXT", "SYSTEM_TIME", "BATTERY_STATUS")  # fmt: skip


def _frame(rng: random.Random, msgid: int, payload: bytes, sysid: int, compid: int,
           crc_extra: int | None, incompat: int = 0) -> bytes:  # fmt: skip
    """Return a MAVLink 2 frame; with ``crc_extra`` None its checksum is random."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), incompat, 0, rng.randrange(256), sysid,
                      compid, msgid & 0xFFFF, msgid >> 16)  # fmt: skip
    if crc_extra is None:
        return hdr + payload + rng.randbytes(2)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def fuzz_frames(n: int, seed: int, vehicle_sysid: int) -> tuple[list[bytes], dict[str, int]]:
    """Return ``n`` datagrams of the eight kinds (see the module docstring) and the count
    of each kind."""
    rng = random.Random(seed)
    m = dialect()
    every = list(m.mavlink_map.values())
    no_heartbeat = [t for t in every if t.msgname != "HEARTBEAT"]
    telemetry = [t for t in every if t.msgname in TELEMETRY]
    foreign_ids = [s for s in range(2, 251) if s != vehicle_sysid]

    def valid(foreign: bool = True, incompat: int = 0) -> bytes:
        """A frame with a valid checksum and random content (a shortened payload is
        MAVLink 2's zero truncation)."""
        if foreign:
            cls, sysid = rng.choice(every), rng.choice(foreign_ids)
        else:
            cls, sysid = (
                rng.choice(telemetry if rng.random() < 0.8 else no_heartbeat),
                vehicle_sysid,
            )
        size = cls.unpacker.size
        payload = rng.randbytes(rng.randint(max(1, size // 2), size))
        return _frame(rng, cls.id, payload, sysid, 1, cls.crc_extra, incompat)

    def lying_length() -> bytes:
        f = valid()
        return f[:1] + bytes([rng.randrange(256)]) + f[2:]

    kinds = {
        "random_bytes": lambda: rng.randbytes(rng.randint(1, 300)),
        "bad_checksum": lambda: _frame(rng, rng.randrange(1 << 24), rng.randbytes(
            rng.randint(0, 255)), rng.randrange(256), rng.randrange(256), None),
        "truncated": lambda: valid()[: rng.randint(1, 20)],
        "lying_length": lying_length,
        "mavlink1": lambda: bytes([0xFE, rng.randrange(256)]) + rng.randbytes(
            rng.randint(4, 260)),
        "signed_garbage": lambda: valid(incompat=0x01) + rng.randbytes(13),
        "oversized": lambda: b"".join(valid() for _ in range(rng.randint(200, 400))),
        "valid_random": lambda: valid(foreign=rng.random() < 0.6),
    }  # fmt: skip
    names = list(kinds)
    out, counts = [], dict.fromkeys(names, 0)
    for i in range(n):
        name = names[i] if i < len(names) else rng.choice(names)
        if name == "oversized" and i >= len(names) and rng.random() < 0.95:  # a few only
            name = "valid_random"
        out.append(kinds[name]())
        counts[name] += 1
    return out, counts


class Fuzzer:
    """The ``during`` hook: at mission time T_FUZZ, send every datagram to ``port`` from a
    thread (in chunks of 50, 20 ms apart: the rate a saturated radio link might bring)."""

    def __init__(self, port: int, frames: list[bytes]) -> None:
        self.port, self.frames = port, frames
        self.sent = 0
        self.started: float | None = None
        self.ended: float | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.started = now()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i, data in enumerate(self.frames):
                s.sendto(data, ("127.0.0.1", self.port))
                self.sent += 1
                if i % 50 == 49:
                    time.sleep(0.02)
        self.ended = now()

    def __call__(self, group: ProcessGroup, t_mission: float) -> Collection[str]:
        if t_mission >= T_FUZZ and self.started is None and not self._thread.is_alive():
            self._thread.start()
        return set()


def _counter(rec: DistributedRun, service: str, name: str) -> int:
    with rec.lock:
        h = rec.health.get(service)
    return 0 if h is None else int(h.counters.get(name, 0))


def test_10000_malformed_mavlink_frames_at_the_actuator_leave_the_mission_safe(
    tmp_path: Path,
) -> None:
    port = free_udp_port()
    pre = build_config(None, peer_port_overrides())
    frames, kinds = fuzz_frames(N_FRAMES, seed=18, vehicle_sysid=pre.vehicle.sysid)
    sniffer = _Sniffer(pre.limits.u_bar, pre.limits.w_bar, pre.limits.r_bar)
    relay = UdpRelay(port, tap=sniffer)
    table: dict[str, Any] = {
        "mavlink": {"url": f"udpin:127.0.0.1:{port}"},
        "vehicle": {"url": f"udpout:127.0.0.1:{relay.master_port}"},
    }
    fuzzer = Fuzzer(port, frames)
    rec = DistributedRun()
    with relay:
        summary = run_distributed(table, tmp_path, "selftriggered", duration_s=DURATION,
                                  recording=False, record=rec, during=fuzzer)  # fmt: skip
    assert fuzzer.started is not None and fuzzer.ended is not None
    sent_bytes = sum(map(len, frames))
    print(f"fuzz: {fuzzer.sent} datagrams ({sent_bytes / 1e6:.1f} MB) in "
          f"{fuzzer.ended - fuzzer.started:.1f} s, by kind {kinds}")  # fmt: skip
    act = {k: v for k, v in rec.health["actuator"].counters.items() if k.startswith("link.")}
    print("actuator's link counters:", act)
    with sniffer.lock:
        during = len(sniffer.setpoints) + len(sniffer.manual)
        violations = list(sniffer.violations)
    print(f"set-points decoded at the relay: {during}, outside the box: {len(violations)}")
    # no crash: every service lived through it and stopped cleanly
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    # no command outside the box ever reached the vehicle
    assert not violations, violations[:5]
    assert during > 0.9 * DURATION / pre.scenario.dt
    # the actuator read the garbage as garbage, not as its vehicle
    assert act.get("link.bad_data", 0) > 0.1 * N_FRAMES, act
    assert act.get("link.foreign_ignored", 0) > 0, act
    # it kept commanding from plans during and after the fuzz, and the mission converged
    with rec.lock:
        planned = [c for c in rec.command_log if c.reason == "plan" and c.stamp > fuzzer.ended]
        fuzzed = [c for c in rec.command_log if fuzzer.started <= c.stamp <= fuzzer.ended]
    print(
        f"commands during the fuzz by reason: "
        f"{ {r: sum(c.reason == r for c in fuzzed) for r in {c.reason for c in fuzzed}} }"
    )
    assert planned, "no plan command after the fuzz"
    sim = rec.health["simplant"].counters
    assert sim.get("vehicle.event.guided_timeout", 0) == 0, sim  # the set-points never stopped
    assert summary["max_state_violation"] == 0.0 and summary["max_input_violation"] == 0.0
    assert summary["converged"], (summary["final_error"], summary["settled_error"])
    print(f"mission: final error {summary['final_error']:.3f} m, settled "
          f"{summary['settled_error']:.3f} m, solves {summary['solves']}")  # fmt: skip
