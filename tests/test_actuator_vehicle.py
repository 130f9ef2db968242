"""The actuator process against the ArduSub-like vehicle over MAVLink: it arms, reports
the vehicle's status on the bus, and goes neutral with an alarm when the vehicle is lost."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from _bus_support import first_match

from common import keys
from common.bus import Inbox, open_session
from common.config import build_config
from common.messages import Command, Health, VehicleStatus
from common.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from seaservo.demo import free_udp_port
from services.simplant.vehicle import ArduSubVehicle


def test_actuator_reports_vehicle_status_and_goes_neutral_when_the_vehicle_is_lost(
    tmp_path: Path,
) -> None:
    udp = free_udp_port()
    overrides = peer_port_overrides() | {
        "scenario.t0": time.monotonic() + 1.0,
        "mavlink.url": f"udpin:127.0.0.1:{udp}",
        "vehicle.url": f"udpout:127.0.0.1:{udp}",
        "mavlink.vehicle_timeout_s": 1.0,
    }
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "a.toml", nested(overrides))
    vehicle = ArduSubVehicle(cfg.vehicle)
    stop_vehicle = threading.Event()

    def serve() -> None:
        while not stop_vehicle.is_set():
            vehicle.poll(timeout_s=0.01)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    observer = open_session(cfg, "launcher", alive=False)
    status: Inbox[VehicleStatus] = Inbox(maxsize=1000)
    health: Inbox[Health] = Inbox(maxsize=1000)
    commands: Inbox[Command] = Inbox(maxsize=10_000)
    vid = cfg.bus.vehicle_id
    observer.subscribe(keys.status_key(vid), VehicleStatus, status.put)
    observer.subscribe(keys.health_key(vid, "actuator"), Health, health.put)
    observer.subscribe(keys.command_key(vid), Command, commands.put)
    try:
        with ProcessGroup([ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(observer, timeout=20.0)
            first = status.get(timeout=10.0)
            assert first is not None, group.log_tail("actuator")
            deadline = time.monotonic() + 5.0
            while not first.armed and time.monotonic() < deadline:
                first = status.get(timeout=1.0) or first
            assert first.armed and first.link_ok
            assert vehicle.armed
            # The vehicle goes silent (its endpoint stops answering and sending).
            stop_vehicle.set()
            server.join(timeout=2.0)
            vehicle.close()
            t_lost = time.monotonic()
            alarm = None
            while time.monotonic() - t_lost < 5.0 and alarm is None:
                h = health.get(timeout=0.5)
                if h is not None and any("vehicle lost" in a for a in h.alarms):
                    alarm = h
            assert alarm is not None, group.log_tail("actuator")
            assert alarm.state == "degraded"
            # Zenoh orders messages per key, not across keys and priorities: the neutral
            # Command and the VehicleStatus published before this Health may arrive after it.
            lost_cmd = first_match(commands, lambda c: c.reason == "vehicle_lost")
            assert lost_cmd is not None and lost_cmd.neutral
            assert all(c.neutral for c in commands.drain() if c.reason == "vehicle_lost")
            assert first_match(status, lambda s: not s.link_ok) is not None
            results = group.stop()
            assert results["actuator"].returncode == 0
    finally:
        stop_vehicle.set()
        observer.close()
        vehicle.close()
