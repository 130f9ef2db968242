"""simplant answers what an independent GCS asks as ArduSub does (GCS_Common.cpp,
GCS_MAVLink_Sub.cpp; docs/vehicle.md cites the lines): the heading in GLOBAL_POSITION_INT
(centidegrees) and VFR_HUD (degrees), BATTERY_STATUS, REQUEST_MESSAGE (ACCEPTED and sent;
FAILED for a message it has none of), SET_MESSAGE_INTERVAL (streamed at that rate; DENIED
for an unknown id or a non-zero param3), an unknown command UNSUPPORTED, each ACK addressed
to the sender."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

import msgspec
import pytest
from _mavlink_support import Poller, make_config, polled

from common.mavlink_io import MavlinkEndpoint
from services.simplant.vehicle import ArduSubVehicle

PSI = 0.3  # the plant's heading in G, rad (positive to port)


@pytest.fixture
def gcs_and_vehicle() -> Iterator[tuple[MavlinkEndpoint, ArduSubVehicle, Poller]]:
    """Yield a GCS endpoint (255 / 190, listening) and the vehicle sending to it, polled,
    its plant at heading PSI."""
    cfg = make_config()
    gcs = MavlinkEndpoint("udpin:127.0.0.1:0", 255, 190)
    vcfg = msgspec.structs.replace(cfg.vehicle, url=f"udpout:127.0.0.1:{gcs.local_address[1]}")
    try:
        with ArduSubVehicle(vcfg) as vehicle, polled(vehicle) as poller:
            poller.call(lambda: vehicle.set_state([-1.0, 0.0, 0.5, PSI]))
            assert _first(gcs, "HEARTBEAT") is not None  # the vehicle knows where we are
            yield gcs, vehicle, poller
    finally:
        _heard.pop(id(gcs), None)
        gcs.close()


_heard: dict[int, deque[Any]] = {}  # per endpoint: messages received, not yet looked at


def _first(gcs: MavlinkEndpoint, mtype: str, timeout_s: float = 2.0, **match: Any) -> Any:
    """Return the first ``mtype`` message with the fields ``match`` heard within
    ``timeout_s`` (the others stay for later calls), or None."""
    backlog = _heard.setdefault(id(gcs), deque())
    deadline = time.monotonic() + timeout_s
    while True:
        for msg in list(backlog):
            if msg.get_type() == mtype and all(getattr(msg, k) == v for k, v in match.items()):
                backlog.remove(msg)
                return msg
        if time.monotonic() >= deadline:
            return None
        backlog.extend(gcs.recv(0.02))


def _command(gcs: MavlinkEndpoint, command: int, *params: float) -> int | None:
    """Send COMMAND_LONG to the vehicle and return the result of its ACK addressed to us."""
    m = gcs.mavlink
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    gcs.send(m.MAVLink_command_long_message(1, 1, command, 0, *p))
    ack = _first(gcs, "COMMAND_ACK", command=command, target_system=255, target_component=190)
    return None if ack is None else int(ack.result)


def test_the_heading_arrives_in_global_position_int_and_vfr_hud(
    gcs_and_vehicle: tuple[MavlinkEndpoint, ArduSubVehicle, Poller],
) -> None:
    gcs, vehicle, _ = gcs_and_vehicle
    m = gcs.mavlink
    yaw_deg = math.degrees(-PSI) % 360.0  # heading_of_chi 0: yaw = -psi (NED, clockwise)
    gpi = m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert _command(gcs, m.MAV_CMD_REQUEST_MESSAGE, float(gpi)) == m.MAV_RESULT_ACCEPTED
    pos = _first(gcs, "GLOBAL_POSITION_INT")
    assert pos is not None and pos.hdg == int(yaw_deg * 100)
    assert pos.relative_alt == round(-(vehicle.cfg.target_depth_m + 0.5) * 1000)  # mm, up
    vfr_id = m.MAVLINK_MSG_ID_VFR_HUD
    assert _command(gcs, m.MAV_CMD_REQUEST_MESSAGE, float(vfr_id)) == m.MAV_RESULT_ACCEPTED
    vfr = _first(gcs, "VFR_HUD")
    assert vfr is not None and vfr.heading == int(yaw_deg)


def test_battery_status_is_answered_and_streamed_at_the_asked_rate(
    gcs_and_vehicle: tuple[MavlinkEndpoint, ArduSubVehicle, Poller],
) -> None:
    gcs, vehicle, _ = gcs_and_vehicle
    m = gcs.mavlink
    bid = float(m.MAVLINK_MSG_ID_BATTERY_STATUS)
    assert _command(gcs, m.MAV_CMD_REQUEST_MESSAGE, bid) == m.MAV_RESULT_ACCEPTED
    bat = _first(gcs, "BATTERY_STATUS")
    assert bat is not None and bat.voltages[0] == round(vehicle.cfg.battery_v * 1000)
    assert list(bat.voltages[1:]) == [0xFFFF] * 9 and bat.battery_remaining == 90
    assert _command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, bid, 2e5) == m.MAV_RESULT_ACCEPTED
    _heard.pop(id(gcs), None)
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 1.0:
        n += sum(msg.get_type() == "BATTERY_STATUS" for msg in gcs.recv(0.02))
    assert 4 <= n <= 6  # 5 Hz
    assert vehicle.intervals()[int(bid)] == pytest.approx(0.2)


def test_what_it_has_no_message_or_command_for_is_answered_as_ardupilot_does(
    gcs_and_vehicle: tuple[MavlinkEndpoint, ArduSubVehicle, Poller],
) -> None:
    gcs, _, _ = gcs_and_vehicle
    m = gcs.mavlink
    version = float(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)  # not simulated
    assert _command(gcs, m.MAV_CMD_REQUEST_MESSAGE, version) == m.MAV_RESULT_FAILED
    assert _command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, version, 1e6) == m.MAV_RESULT_DENIED
    att = float(m.MAVLINK_MSG_ID_ATTITUDE)
    assert _command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, att, 1e5, 1.0) == m.MAV_RESULT_DENIED
    assert _command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, att, -2.0) == m.MAV_RESULT_DENIED
    assert _command(gcs, m.MAV_CMD_USER_1) == m.MAV_RESULT_UNSUPPORTED
