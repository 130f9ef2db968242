"""Test helpers for the MAVLink tests: a switchable clock, a link + simulated vehicle pair
on free loopback ports that always cleans up, a background poller, a raw MAVLink sender,
a UDP router standing in for BlueOS's mavlink-router (or mavproxy) and a scripted
QGroundControl-like GCS."""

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


class UdpRouter:
    """A MAVLink router on loopback standing in for BlueOS's mavlink-router (or mavproxy):
    the vehicle sends to :attr:`master_port` (the router is on the vehicle's channel 0, as
    BlueOS's is), and the router sends to each of ``out_ports`` from a socket of its own
    (UDP client endpoints, like mavproxy's ``--out=udpout:...``). Every datagram is forwarded
    to every other endpoint, the vehicle's and the clients': stricter than mavlink-router,
    which sends a targeted message only where its target was seen, so every peer hears every
    COMMAND_ACK. ``tap`` sees every datagram going to the vehicle; ``drop(source, data)``
    (source 0 = the vehicle, i = the client of ``out_ports[i - 1]``) drops what it returns
    True for; while ``paused`` is set, datagrams are dropped both ways (a link outage)."""

    def __init__(
        self,
        out_ports: list[int],
        tap: Callable[[bytes], None] | None = None,
        drop: Callable[[int, bytes], bool] | None = None,
    ) -> None:
        self.master = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.master.bind(("127.0.0.1", 0))
        self.outs: list[socket.socket] = []
        for _ in out_ports:
            out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            out.bind(("127.0.0.1", 0))
            self.outs.append(out)
        self.out_addrs = [("127.0.0.1", port) for port in out_ports]
        self.vehicle_addr: tuple[str, int] | None = None
        self.tap = tap
        self.drop = drop
        self.forwarded = 0
        self.dropped = 0
        self.paused = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def master_port(self) -> int:
        return int(self.master.getsockname()[1])

    def _to_vehicle(self, data: bytes) -> None:
        if self.vehicle_addr is not None:
            if self.tap is not None:
                self.tap(data)
            self.master.sendto(data, self.vehicle_addr)

    def _run(self) -> None:
        socks = [self.master, *self.outs]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.01)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                source = socks.index(s)
                if self.paused.is_set() or (self.drop is not None and self.drop(source, data)):
                    self.dropped += 1
                    continue
                if s is self.master:
                    self.vehicle_addr = addr
                else:
                    self._to_vehicle(data)
                for i, out in enumerate(self.outs):
                    if out is not s:
                        with contextlib.suppress(OSError):  # a client not up yet
                            out.sendto(data, self.out_addrs[i])
                self.forwarded += 1

    def __enter__(self) -> UdpRouter:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.master.close()
        for out in self.outs:
            out.close()


class UdpRelay(UdpRouter):
    """A router with one client: the vehicle on :attr:`master_port`, the link on
    ``out_port`` (both ways)."""

    def __init__(self, out_port: int, tap: Callable[[bytes], None] | None = None) -> None:
        super().__init__([out_port], tap=tap)


class ScriptedGcs:
    """A QGroundControl-like ground station for tests: system 255, component 190 (QGC's
    identity) on ``udpin:127.0.0.1:PORT`` (it listens, as QGC does on 14550), sending
    HEARTBEAT (MAV_TYPE_GCS) at 1 Hz and MANUAL_CONTROL at ``sticks_hz`` (neutral, or what
    :meth:`set_sticks` says: a joystick at rest or moved), arming and switching modes with
    COMMAND_LONG and waiting for its own COMMAND_ACK (addressed to 255 / 190). It keeps what
    it hears: STATUSTEXTs and NAMED_VALUE_FLOATs with their senders, the ACKs addressed to
    it and to others. Run it with ``with``; :meth:`silence` stops its sending."""

    def __init__(self, sysid: int = 255, compid: int = 190, sticks_hz: float = 4.0) -> None:
        self.ep = MavlinkEndpoint("udpin:127.0.0.1:0", sysid, compid)
        self.m = self.ep.mavlink
        self.sysid, self.compid = sysid, compid
        self.sticks_period = 1.0 / sticks_hz
        self.sticks = (0, 0, 500, 0)
        self.texts: list[tuple[float, int, int, str]] = []  # (time, system, component, text)
        self.named: dict[str, float] = {}
        self.named_times: list[tuple[float, str]] = []  # (time, name) of each one heard
        self.acks_ours: list[tuple[int, int]] = []  # (command, result)
        self.acks_others: list[tuple[int, int, int]] = []  # (command, target sys, target comp)
        self.heartbeats: dict[tuple[int, int], int] = {}  # (system, component) -> count
        self.sent_commands: list[int] = []
        self.silent = threading.Event()
        self._lock = threading.Lock()
        self._acked = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def port(self) -> int:
        """Return the UDP port it listens on."""
        return self.ep.local_address[1]

    def _send(self, msg: Any) -> None:
        with self._lock:
            self.ep.send(msg)

    def _run(self) -> None:
        m = self.m
        next_hb = next_sticks = 0.0
        while not self._stop.is_set():
            t = time.monotonic()
            if not self.silent.is_set():
                if t >= next_hb:
                    self._send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, 8, 0, 0, 4, 3))
                    next_hb = t + 1.0
                if t >= next_sticks:
                    x, y, z, r = self.sticks
                    self._send(m.MAVLink_manual_control_message(1, x, y, z, r, 0))
                    next_sticks = t + self.sticks_period
            for msg in self.ep.recv(0.005):
                self._heard(msg, time.monotonic())

    def _heard(self, msg: Any, t: float) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._lock:
            if mtype == "HEARTBEAT":
                self.heartbeats[src] = self.heartbeats.get(src, 0) + 1
            elif mtype == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode()
                self.texts.append((t, *src, text.rstrip("\x00")))
            elif mtype == "NAMED_VALUE_FLOAT":
                name = msg.name if isinstance(msg.name, str) else bytes(msg.name).decode()
                self.named[name.rstrip("\x00")] = float(msg.value)
                self.named_times.append((t, name.rstrip("\x00")))
            elif mtype == "COMMAND_ACK":
                target = (msg.target_system, msg.target_component)
                if target == (self.sysid, self.compid):
                    self.acks_ours.append((int(msg.command), int(msg.result)))
                    self._acked.notify_all()
                else:
                    self.acks_others.append((int(msg.command), *target))

    def set_sticks(self, x: int = 0, z: int = 500, r: int = 0) -> None:
        """Hold the joystick at MANUAL_CONTROL x, z, r (y 0) from now on."""
        self.sticks = (x, 0, z, r)

    def command(self, name: str, *params: float, timeout_s: float = 3.0) -> int | None:
        """Send COMMAND_LONG ``name`` (a MAV_CMD name) with ``params`` to vehicle 1 /
        component 1 and return the MAV_RESULT of its COMMAND_ACK addressed to this GCS
        (None if none came within ``timeout_s``)."""
        m = self.m
        cmd = int(getattr(m, name))
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        with self._lock:
            start = len(self.acks_ours)
            self.sent_commands.append(cmd)
            self.ep.send(m.MAVLink_command_long_message(1, 1, cmd, 0, *p))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                for c, result in self.acks_ours[start:]:
                    if c == cmd:
                        return result
                self._acked.wait(max(0.0, deadline - time.monotonic()))
        return None

    def set_mode(self, mode: int) -> int | None:
        """Switch the vehicle to ArduSub mode ``mode`` (MAV_CMD_DO_SET_MODE); the result."""
        return self.command("MAV_CMD_DO_SET_MODE", 1.0, float(mode))

    def arm(self, on: bool = True) -> int | None:
        """Arm (or disarm) the vehicle (MAV_CMD_COMPONENT_ARM_DISARM); the result."""
        return self.command("MAV_CMD_COMPONENT_ARM_DISARM", 1.0 if on else 0.0)

    def texts_from(self, system: int, component: int) -> list[str]:
        """Return the STATUSTEXTs heard from (``system``, ``component``), in order."""
        with self._lock:
            return [x for _, s_, c, x in self.texts if (s_, c) == (system, component)]

    def __enter__(self) -> ScriptedGcs:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.ep.close()


__all__ = [
    "Poller",
    "ScriptedGcs",
    "SwitchableClock",
    "UdpRelay",
    "UdpRouter",
    "default_config",
    "link_and_vehicle",
    "make_config",
    "polled",
    "raw_endpoint",
    "wait_until",
]
