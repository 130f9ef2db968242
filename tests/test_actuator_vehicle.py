"""The actuator process against the ArduSub-like vehicle over MAVLink, without a pilot
(``engage = "auto"``, :data:`seaservo.demo.PILOTLESS`): it arms, reports the vehicle's status
on the bus, goes neutral with an alarm when the vehicle is lost, leaves a vehicle a pilot
took alone until it is handed back, and stops at once when told to during a handshake,
never having said it is ready (tests/test_mavlink_shared_vehicle.py has the pilot)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from _bus_support import first_match
from _mavlink_support import Poller, pilot_command, wait_until

from common import keys
from common.bus import Inbox, open_session
from common.config import Config, build_config
from common.messages import Command, Commands, Health, VehicleStatus
from seaservo.demo import PILOTLESS, free_udp_port
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from services.simplant.vehicle import ArduSubVehicle, SubMode


@contextlib.contextmanager
def vehicle_for_actuator(
    tmp_path: Path, extra: dict[str, Any]
) -> Iterator[tuple[Config, Path, ArduSubVehicle, Poller]]:
    """Yield (config, its TOML file, vehicle, poller): an ArduSub-like vehicle on loopback,
    polled in the background, and the config an actuator process needs to drive it without
    a pilot (mission clock 1 s from now, :data:`PILOTLESS`, plus ``extra`` dotted
    overrides). The vehicle is stopped and closed afterwards, also on failure."""
    udp = free_udp_port()
    overrides = (
        peer_port_overrides()
        | PILOTLESS
        | {
            "scenario.t0": time.monotonic() + 1.0,
            "mavlink.url": f"udpin:127.0.0.1:{udp}",
            "vehicle.url": f"udpout:127.0.0.1:{udp}",
        }
    )
    overrides |= extra
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "a.toml", nested(overrides))
    vehicle = ArduSubVehicle(cfg.vehicle)
    poller = Poller(vehicle).start()
    try:
        yield cfg, cfg_file, vehicle, poller
    finally:
        poller.stop()
        vehicle.close()


def test_actuator_reports_vehicle_status_and_goes_neutral_when_the_vehicle_is_lost(
    tmp_path: Path,
) -> None:
    served = vehicle_for_actuator(tmp_path, {"mavlink.vehicle_timeout_s": 1.0})
    with served as (cfg, cfg_file, vehicle, poller):
        observer = open_session(cfg, "launcher", alive=False)
        status: Inbox[VehicleStatus] = Inbox(maxsize=1000)
        health: Inbox[Health] = Inbox(maxsize=1000)
        commands: Inbox[Command] = Inbox(maxsize=10_000)
        vid = cfg.bus.vehicle_id
        observer.subscribe(keys.status_key(vid), VehicleStatus, status.put)
        observer.subscribe(keys.health_key(vid, "actuator"), Health, health.put)
        observer.subscribe(
            keys.command_key(vid), Commands, lambda m: [commands.put(c) for c in m.commands]
        )
        try:
            with ProcessGroup(
                [ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path
            ) as group:
                group.wait_alive(observer, timeout=20.0)
                first = status.get(timeout=10.0)
                assert first is not None, group.log_tail("actuator")
                deadline = time.monotonic() + 5.0
                while not first.armed and time.monotonic() < deadline:
                    first = status.get(timeout=1.0) or first
                assert first.armed and first.link_ok
                assert vehicle.armed
                # The vehicle goes silent (its endpoint stops answering and sending).
                poller.stop()
                vehicle.close()
                alarm = first_match(
                    health, lambda h: any("vehicle lost" in a for a in h.alarms), timeout=5.0
                )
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
            observer.close()


def test_actuator_leaves_a_vehicle_a_pilot_disarmed_and_takes_it_back_when_handed_back(
    tmp_path: Path,
) -> None:
    """A pilot at a GCS disarms the vehicle the actuator drives: neutral, an alarm, and the
    vehicle stays disarmed; the pilot arms it in GUIDED again: the actuator handshakes
    again (reconnects) and clears the alarm."""
    extra = {
        "services.health_period_s": 0.2,
        # A pilot who holds the vehicle sends pilot input (a joystick); this one does not,
        # so without this the vehicle's pilot-input failsafe would disarm it 3 s after the
        # actuator's last keep-alive, on its own (the actuator sends none while taken over).
        "vehicle.fs_pilot_input": 0,
    }
    with vehicle_for_actuator(tmp_path, extra) as (cfg, cfg_file, vehicle, _):
        observer = open_session(cfg, "launcher", alive=False)
        health: Inbox[Health] = Inbox(maxsize=1000)
        commands: Inbox[Command] = Inbox(maxsize=10_000)
        vid = cfg.bus.vehicle_id
        observer.subscribe(keys.health_key(vid, "actuator"), Health, health.put)
        observer.subscribe(
            keys.command_key(vid), Commands, lambda m: [commands.put(c) for c in m.commands]
        )

        def taken(h: Health) -> bool:
            return any(a.startswith("vehicle taken over") for a in h.alarms)

        try:
            with ProcessGroup(
                [ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path
            ) as group:
                group.wait_alive(observer, timeout=20.0)
                assert wait_until(lambda: vehicle.armed, 10.0), group.log_tail("actuator")
                pilot_command(vehicle, "MAV_CMD_COMPONENT_ARM_DISARM", 0.0)
                alarm = first_match(health, taken, timeout=4.0)
                assert alarm is not None, group.log_tail("actuator")
                assert alarm.state == "degraded" and alarm.counters["taken_over"] == 1
                assert first_match(commands, lambda c: c.reason == "taken_over") is not None
                time.sleep(2.0)
                assert not vehicle.armed  # not re-armed behind the pilot's back
                assert all(c.neutral for c in commands.drain())
                # handed back: GUIDED and armed again
                pilot_command(vehicle, "MAV_CMD_DO_SET_MODE", 1.0, float(SubMode.GUIDED))
                pilot_command(vehicle, "MAV_CMD_COMPONENT_ARM_DISARM", 1.0)
                back = first_match(
                    health, lambda h: h.counters.get("reconnects", 0) >= 1 and not taken(h), 6.0
                )
                assert back is not None, group.log_tail("actuator")
                assert back.state == "ok" and vehicle.armed
                results = group.stop()
                assert results["actuator"].returncode == 0
        finally:
            observer.close()


def test_sigint_during_the_handshake_with_a_silent_vehicle_stops_at_once(
    tmp_path: Path,
) -> None:
    """No vehicle answers and the handshake would wait 30 s for its HEARTBEAT: the actuator
    never declares its liveliness token (it means "ready"), and SIGINT still stops it
    within a second or two, with exit code 0."""
    overrides = peer_port_overrides() | {
        "mavlink.url": f"udpin:127.0.0.1:{free_udp_port()}",
        "mavlink.heartbeat_wait_s": 30.0,
    }
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "a.toml", nested(overrides))
    observer = open_session(cfg, "launcher", alive=False)
    try:
        with ProcessGroup([ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path) as group:
            # start-up (imports, the bus) and well into the wait for the HEARTBEAT: neither
            # a token (not ready without a vehicle) nor an exit
            changed = wait_until(
                lambda: (
                    "actuator" in observer.alive_services() or group.poll("actuator") is not None
                ),
                3.0,
            )
            assert not changed, group.log_tail("actuator")
            t0 = time.monotonic()
            result = group.stop_one("actuator", sigint_timeout=5.0)
            took = time.monotonic() - t0
            assert result.stopped_by == "SIGINT", group.log_tail("actuator")
            assert result.returncode == 0, group.log_tail("actuator")
            assert took < 3.0
            assert "stopped during the handshake" in group.log_tail("actuator")
    finally:
        observer.close()
