"""The actuator's handshake with the simulated ArduSub: succeeds in both modes, fails
cleanly (HandshakeError, thrusters never left running) when the vehicle refuses, never
arms or is absent, and ignores traffic from foreign systems and companions."""

from __future__ import annotations

import threading
import time
from typing import Any

import msgspec
import pytest
from _mavlink_support import link_and_vehicle, make_config, polled, raw_endpoint, wait_until

from common.mavlink_io import MavlinkEndpoint
from services.actuator.mavlink_link import HandshakeError, HandshakeInterruptedError, MavlinkLink
from services.simplant.vehicle import SubMode


@pytest.mark.parametrize(
    ("command_mode", "mode"),
    [("guided_velocity", SubMode.GUIDED), ("manual_control", SubMode.MANUAL)],
)
def test_handshake_arms_in_the_configured_mode(command_mode: str, mode: int) -> None:
    cfg = make_config(mavlink__command_mode=command_mode)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        t0 = time.monotonic()
        tel = link.handshake()
        assert time.monotonic() - t0 < 1.0
        assert tel.armed and tel.mode == mode and tel.sysid == 1
        assert vehicle.armed and vehicle.mode == mode
        link.send_velocity(0.1, 0.0, 0.0)
        assert wait_until(lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1))
        assert link.disarm()
        assert wait_until(lambda: not vehicle.armed)
        assert vehicle.commanded_velocity() == (0.0, 0.0, 0.0)


def test_refused_arming_is_a_clear_error() -> None:
    cfg = make_config(vehicle__prearm_ok=False, mavlink__command_mode="manual_control")
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match=r"refused to arm \(MAV_RESULT_FAILED\).*PreArm"):
            link.handshake()
        assert not vehicle.armed
        assert not link.active
        assert link.send_velocity(0.2, 0.0, 0.0) == (0.0, 0.0, 0.0)  # nothing leaves


def test_guided_without_position_estimate_is_refused() -> None:
    cfg = make_config(vehicle__has_position_estimate=False)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match=r"refused mode GUIDED.*manual_control"):
            link.handshake()
        assert not vehicle.armed and vehicle.mode == SubMode.MANUAL


def test_no_vehicle_times_out() -> None:
    cfg = make_config(mavlink__heartbeat_wait_s=0.3)
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    try:
        t0 = time.monotonic()
        with pytest.raises(HandshakeError, match="no HEARTBEAT"):
            link.handshake()
        assert 0.25 < time.monotonic() - t0 < 1.5
    finally:
        link.close()


class _FakeAutopilot:
    """A vehicle that heartbeats and ACKs every command ACCEPTED but never arms."""

    def __init__(self, port: int, compid: int = 1, autopilot: int | None = None) -> None:
        self.ep = MavlinkEndpoint(f"udpout:127.0.0.1:{port}", 1, compid)
        m = self.ep.mavlink
        self.autopilot = m.MAV_AUTOPILOT_ARDUPILOTMEGA if autopilot is None else autopilot
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.commands: list[int] = []  # the COMMAND_LONG commands received, in order

    def _run(self) -> None:
        m = self.ep.mavlink
        next_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                mtype = (
                    m.MAV_TYPE_SUBMARINE if self.ep.compid == 1 else m.MAV_TYPE_ONBOARD_CONTROLLER
                )
                self.ep.send(m.MAVLink_heartbeat_message(mtype, self.autopilot, 1, 4, 3, 3))
                next_hb = now + 0.1
            for msg in self.ep.recv(0.01):
                if msg.get_type() == "COMMAND_LONG":
                    self.commands.append(int(msg.command))
                    src = (msg.get_srcSystem(), msg.get_srcComponent())
                    self.ep.send(
                        m.MAVLink_command_ack_message(
                            msg.command, m.MAV_RESULT_ACCEPTED, 0, 0, *src
                        )
                    )

    def __enter__(self) -> _FakeAutopilot:
        self.thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.ep.close()


def test_vehicle_that_never_arms_is_a_clear_error() -> None:
    cfg = make_config()
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    try:
        with (
            _FakeAutopilot(link.local_address[1]),
            pytest.raises(HandshakeError, match="armed flag"),
        ):
            link.handshake()
        assert not link.active
    finally:
        link.endpoint.close()


def test_interrupt_ends_a_handshake_waiting_for_a_silent_vehicle() -> None:
    cfg = make_config(mavlink__heartbeat_wait_s=30.0)
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    try:
        threading.Timer(0.3, link.interrupt).start()
        t0 = time.monotonic()
        with pytest.raises(HandshakeInterruptedError):
            link.handshake()
        assert time.monotonic() - t0 < 1.5
        assert not link.active
    finally:
        link.close()


def test_interrupt_ends_a_stuck_arming_but_not_the_disarm_after_it() -> None:
    cfg = make_config(mavlink__arm_wait_s=30.0)
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    try:
        with _FakeAutopilot(link.local_address[1]) as fake:
            threading.Timer(0.5, link.interrupt).start()
            t0 = time.monotonic()
            with pytest.raises(HandshakeInterruptedError):
                link.handshake()
            assert time.monotonic() - t0 < 1.5
            assert link.disarm()  # the stop's disarm still goes out and is acknowledged
            assert fake.commands[-1] == link.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    finally:
        link.endpoint.close()


def test_companion_heartbeat_is_not_taken_for_the_autopilot() -> None:
    cfg = make_config(mavlink__heartbeat_wait_s=0.4)
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    try:
        with (
            _FakeAutopilot(link.local_address[1], compid=191),
            pytest.raises(HandshakeError, match="no HEARTBEAT"),
        ):
            link.handshake()
    finally:
        link.endpoint.close()


def test_commands_from_a_foreign_system_are_ignored() -> None:
    cfg = make_config(mavlink__command_mode="manual_control")
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()  # the vehicle now knows the GCS address; armed in MANUAL
        link.send_neutral()
        # the intruder sends to the vehicle's socket directly
        vport = vehicle.local_address[1]
        intruder = raw_endpoint(vport, sysid=200)
        m = intruder.mavlink
        try:
            before = vehicle.counters["ignored_foreign"]
            commands = vehicle.counters["commands"]
            disarm = m.MAV_CMD_COMPONENT_ARM_DISARM
            intruder.send(m.MAVLink_command_long_message(1, 1, disarm, 0, 0, 0, 0, 0, 0, 0, 0))
            intruder.send(m.MAVLink_manual_control_message(1, 1000, 0, 1000, 1000, 0))
            set_mode = m.MAV_CMD_DO_SET_MODE
            intruder.send(m.MAVLink_command_long_message(1, 1, set_mode, 0, 1, 4, 0, 0, 0, 0, 0))
            assert wait_until(lambda: vehicle.counters["ignored_foreign"] >= before + 3)
            time.sleep(0.05)
            assert vehicle.armed and vehicle.mode == SubMode.MANUAL
            assert vehicle.commanded_velocity() == (0.0, 0.0, 0.0)
            assert vehicle.counters["commands"] == commands  # not one was executed
        finally:
            intruder.close()
        assert link.active


def test_link_ignores_a_foreign_vehicle() -> None:
    cfg = make_config()
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()
        other = MavlinkEndpoint(f"udpout:127.0.0.1:{link.local_address[1]}", 2, 1)
        m = other.mavlink
        try:
            for _ in range(3):
                other.send(
                    m.MAVLink_heartbeat_message(
                        m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 19, 3, 3
                    )
                )
                other.send(m.MAVLink_attitude_message(0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0))
            assert wait_until(
                lambda: link.counters["foreign_ignored"] >= 6,
                step=lambda: link.poll(timeout_s=0.01),
            )
            assert link.telemetry.sysid == 1 and link.telemetry.armed
            assert link.telemetry.mode == SubMode.GUIDED
            assert link.telemetry.yaw != 2.0
        finally:
            other.close()


def test_handshake_again_after_the_vehicle_returns() -> None:
    cfg = make_config(mavlink__vehicle_timeout_s=0.3)
    with link_and_vehicle(cfg) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        # vehicle silent: the link declares it lost and sends only neutral
        assert wait_until(lambda: link.vehicle_lost, step=lambda: link.poll(timeout_s=0.01))
        assert not link.active
        with polled(vehicle):
            assert link.send_velocity(0.2, 0.0, 0.0) == (0.0, 0.0, 0.0)
            link.handshake()
            assert link.active and not link.vehicle_lost
            assert link.send_velocity(0.2, 0.0, 0.0) == (0.2, 0.0, 0.0)
            assert wait_until(lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.2))


def test_close_disarms() -> None:
    cfg = make_config()
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()
        assert vehicle.armed
        link.close()
        assert wait_until(lambda: not vehicle.armed)
        assert msgspec.structs.asdict(cfg.mavlink)["disarm_on_close"]
