"""Test helpers for the MAVLink tests: a switchable clock, a link + simulated vehicle pair
on free loopback ports that always cleans up, a background poller, a raw MAVLink sender
and a tiny UDP relay standing in for a MAVLink router (mavproxy / mavlink-router)."""

from __future__ import annotations

import contextlib
import queue
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec

from common.config import Config, default_config
from common.mavlink_io import MavlinkEndpoint
from services.actuator.mavlink_link import MavlinkLink
from services.simplant.vehicle import ArduSubVehicle


class SwitchableClock:
    """Monotonic time from 0 until :meth:`freeze`; afterwards only :meth:`set` moves it."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._frozen: float | None = None

    def __call__(self) -> float:
        return time.monotonic() - self._t0 if self._frozen is None else self._frozen

    def freeze(self) -> float:
        """Stop following real time; return the frozen time (s)."""
        self._frozen = self()
        return self._frozen

    def set(self, t: float) -> None:
        """Set the frozen time to ``t`` (s)."""
        self._frozen = t


class Poller:
    """Polls a vehicle (or anything with ``poll(timeout_s=...)``) in a background thread."""

    def __init__(self, target: Any) -> None:
        self.target = target
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.errors: list[BaseException] = []

        self._calls: queue.Queue[tuple[Callable[[], Any], threading.Event]] = queue.Queue()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.target.poll(timeout_s=0.002)
                while not self._calls.empty():
                    fn, done = self._calls.get_nowait()
                    try:
                        fn()
                    finally:
                        done.set()
            except BaseException as exc:  # surfaced by stop()
                self.errors.append(exc)
                return

    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0, wait: bool = True) -> None:
        """Run ``fn`` in the polling thread between two polls (what changes the target's
        state must not race with its poll) and, with ``wait``, wait until it ran."""
        done = threading.Event()
        self._calls.put((fn, done))
        if wait:
            assert done.wait(timeout_s), "the poller did not run the call"

    def start(self) -> Poller:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        assert not self.errors, self.errors


def make_config(**overrides: Any) -> Config:
    """Return the default Config with short handshake timeouts and dotted overrides
    (``section__key=value``), for a link and a vehicle without a pilot
    (:data:`seaservo.demo.PILOTLESS`: the link arms it, its pilot-input failsafe is off)
    unless the overrides say otherwise. ``manual_control`` gets the GCS identity it needs
    (ArduSub takes MANUAL_CONTROL only from its GCS) unless an identity is given."""
    from common.config import build_config
    from seaservo.demo import PILOTLESS

    base = {
        "mavlink.url": "udpin:127.0.0.1:0",
        "mavlink.heartbeat_wait_s": 2.0,
        "mavlink.ack_timeout_s": 0.3,
        "mavlink.arm_wait_s": 0.5,
        "mavlink.command_retries": 1,
        "mavlink.telemetry_wait_s": 0.2,
        **PILOTLESS,
    }
    dotted = {k.replace("__", "."): v for k, v in overrides.items()}
    if dotted.get("mavlink.command_mode") == "manual_control":
        dotted.setdefault("mavlink.identity", "gcs")
    base.update(dotted)
    return build_config(None, base)


@contextlib.contextmanager
def link_and_vehicle(
    cfg: Config | None = None,
    clock: Callable[[], float] | None = None,
    vehicle_cfg: Any = None,
) -> Iterator[tuple[MavlinkLink, ArduSubVehicle]]:
    """Yield (link, vehicle) connected on loopback (vehicle udpout -> link udpin on a free
    port); both are closed afterwards, also on failure."""
    cfg = cfg or make_config()
    kw = {} if clock is None else {"clock": clock}
    link = MavlinkLink(cfg.mavlink, cfg.limits, **kw)
    vehicle = None
    try:
        port = link.local_address[1]
        vcfg = vehicle_cfg or cfg.vehicle
        vehicle = ArduSubVehicle(
            msgspec.structs.replace(vcfg, url=f"udpout:127.0.0.1:{port}"), **kw
        )
        yield link, vehicle
    finally:
        try:
            link.endpoint.close()  # no disarm dance on teardown: the vehicle may be gone
        finally:
            if vehicle is not None:
                vehicle.close()


@contextlib.contextmanager
def polled(vehicle: Any) -> Iterator[Poller]:
    """Poll ``vehicle`` in a background thread for the duration of the block."""
    p = Poller(vehicle).start()
    try:
        yield p
    finally:
        p.stop()


def raw_endpoint(port: int, sysid: int, compid: int = 190, key: bytes | None = None) -> Any:
    """Return a raw MavlinkEndpoint (system ``sysid``) that sends to 127.0.0.1:``port``."""
    return MavlinkEndpoint(f"udpout:127.0.0.1:{port}", sysid, compid, key=key)


def pilot_command(vehicle: ArduSubVehicle, command: str, *params: float) -> None:
    """Send COMMAND_LONG ``command`` (a MAV_CMD name) with ``params`` to ``vehicle`` from a
    GCS of system 255, as a pilot at the topside would (the vehicle must have sent
    something already, so that its socket has a port)."""
    pilot = raw_endpoint(vehicle.local_address[1], sysid=255)
    try:
        m = pilot.mavlink
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        pilot.send(m.MAVLink_command_long_message(1, 1, getattr(m, command), 0, *p))
    finally:
        pilot.close()


def wait_until(
    cond: Callable[[], bool], timeout_s: float = 2.0, step: Callable[[], Any] | None = None
) -> bool:
    """Return True once ``cond()`` holds (calling ``step`` between checks), else False."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        if step is not None:
            step()
        else:
            time.sleep(0.005)
    return cond()


class UdpRelay:
    """A MAVLink router stand-in: listens for the vehicle on a free port (like mavproxy's
    ``--master=udp:...``) and forwards to ``out_port`` (like ``--out=udpout:...``), both
    ways. ``tap`` sees every datagram going to the vehicle. While ``paused`` is set,
    datagrams are dropped both ways (a link outage)."""

    def __init__(self, out_port: int, tap: Callable[[bytes], None] | None = None) -> None:
        self.master = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.master.bind(("127.0.0.1", 0))
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.out.bind(("127.0.0.1", 0))
        self.out_addr = ("127.0.0.1", out_port)
        self.vehicle_addr: tuple[str, int] | None = None
        self.tap = tap
        self.forwarded = 0
        self.dropped = 0
        self.paused = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def master_port(self) -> int:
        return int(self.master.getsockname()[1])

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master, self.out], [], [], 0.01)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if self.paused.is_set():
                    self.dropped += 1
                    continue
                if s is self.master:
                    self.vehicle_addr = addr
                    self.out.sendto(data, self.out_addr)
                elif self.vehicle_addr is not None:
                    if self.tap is not None:
                        self.tap(data)
                    self.master.sendto(data, self.vehicle_addr)
                self.forwarded += 1

    def __enter__(self) -> UdpRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.master.close()
        self.out.close()


__all__ = [
    "Poller",
    "SwitchableClock",
    "UdpRelay",
    "default_config",
    "link_and_vehicle",
    "make_config",
    "polled",
    "raw_endpoint",
    "wait_until",
]
