"""Someone else takes the vehicle while the link drives it (a pilot at a GCS disarms it or
switches its mode, or the autopilot reboots faster than ``vehicle_timeout_s``): the link
notices at the next HEARTBEAT, sends nothing but its own HEARTBEAT, never re-arms or
re-modes the vehicle, does not disarm it on close, and takes it back only after a pilot
armed it in our mode again and a new handshake."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from _mavlink_support import (
    Poller,
    link_and_vehicle,
    make_config,
    pilot_command,
    polled,
    wait_until,
)

from services.actuator.mavlink_link import MavlinkLink
from services.simplant.vehicle import ArduSubVehicle, SubMode

HEARTBEAT_WAIT_S = 3.0  # the vehicle's HEARTBEAT comes at 1 Hz


def _sent_to(vehicle: ArduSubVehicle) -> int:
    """Return how many set-points and MANUAL_CONTROLs the vehicle has received."""
    return vehicle.counters["setpoints"] + vehicle.counters["manual_controls"]


def _drive_for(link: MavlinkLink, seconds: float) -> None:
    """Command a forward velocity and poll the link every 20 ms for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send_velocity(0.1, 0.0, 0.0)
        link.poll(timeout_s=0.02)


Driven = tuple[MavlinkLink, ArduSubVehicle, Poller]


@pytest.fixture(params=["guided_velocity", "manual_control"])
def driven(request: pytest.FixtureRequest) -> Iterator[Driven]:
    """Yield (link, vehicle, poller) after the handshake, the vehicle polled in the
    background by the poller."""
    cfg = make_config(mavlink__command_mode=request.param, vehicle__fs_pilot_input=1)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle) as poller:
        link.handshake()
        _drive_for(link, 0.2)
        assert vehicle.armed and not link.taken_over and link.active
        yield link, vehicle, poller


def _ours(link: MavlinkLink) -> SubMode:
    """Return the mode the link drives the vehicle in."""
    return SubMode.GUIDED if link.cfg.command_mode == "guided_velocity" else SubMode.MANUAL


def _noticed(link: MavlinkLink, taken: bool) -> bool:
    """Return True once the link's ``taken_over`` is set (``taken``) or cleared, driving
    it meanwhile; False if not within HEARTBEAT_WAIT_S."""
    return wait_until(
        lambda: bool(link.taken_over) == taken, HEARTBEAT_WAIT_S, lambda: _drive_for(link, 0.02)
    )


def test_a_pilot_disarming_the_vehicle_is_noticed_and_not_overridden(
    driven: Driven,
) -> None:
    link, vehicle, _ = driven
    pilot_command(vehicle, "MAV_CMD_COMPONENT_ARM_DISARM", 0.0)
    assert _noticed(link, taken=True)
    assert link.taken_over.startswith("vehicle disarmed")
    assert not link.active and link.counters["taken_over"] == 1
    before = _sent_to(vehicle)
    _drive_for(link, 1.5)  # the actuator keeps asking; nothing leaves
    assert _sent_to(vehicle) == before
    assert not vehicle.armed and not link.vehicle_lost
    # the pilot hands it back: armed in our mode; commands need a new handshake
    pilot_command(vehicle, "MAV_CMD_DO_SET_MODE", 1.0, float(_ours(link)))
    pilot_command(vehicle, "MAV_CMD_COMPONENT_ARM_DISARM", 1.0)
    assert _noticed(link, taken=False)
    assert not link.active
    link.handshake()
    _drive_for(link, 0.3)
    assert link.active and vehicle.commanded_velocity()[0] == pytest.approx(0.1)


def test_a_pilot_switching_the_mode_gets_the_vehicle_and_keeps_it_on_close(
    driven: Driven,
) -> None:
    link, vehicle, _ = driven
    other = SubMode.MANUAL if _ours(link) == SubMode.GUIDED else SubMode.STABILIZE
    pilot_command(vehicle, "MAV_CMD_DO_SET_MODE", 1.0, float(other))
    assert _noticed(link, taken=True)
    assert link.taken_over.startswith("vehicle switched to")
    before = _sent_to(vehicle)
    _drive_for(link, 1.5)  # no set-point, no neutral keep-alive fights the pilot's sticks
    assert _sent_to(vehicle) == before
    link.close()  # disarm_on_close: not a vehicle a pilot is driving
    time.sleep(0.2)
    assert vehicle.armed and vehicle.mode == other


def test_a_fast_reboot_is_noticed_and_the_vehicle_is_not_re_armed(
    driven: Driven,
) -> None:
    link, vehicle, poller = driven
    poller.call(vehicle.reboot)  # back within a second: shorter than vehicle_timeout_s (3 s)
    assert _noticed(link, taken=True)
    assert not link.vehicle_lost and link.counters["vehicle_lost"] == 0
    _drive_for(link, 2.0)
    assert not vehicle.armed and vehicle.mode == SubMode.MANUAL


def test_a_take_over_outlives_a_link_loss() -> None:
    """Taken over, then silent for longer than vehicle_timeout_s, then heard again still
    disarmed: the vehicle is still the pilot's (no handshake may re-arm it)."""
    cfg = make_config(mavlink__vehicle_timeout_s=1.5, vehicle__fs_pilot_input=1)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle) as poller:
        link.handshake()
        _drive_for(link, 0.2)
        pilot_command(vehicle, "MAV_CMD_COMPONENT_ARM_DISARM", 0.0)
        assert _noticed(link, taken=True)
        poller.call(lambda: time.sleep(2.5), wait=False)  # the vehicle is silent 2.5 s
        assert wait_until(lambda: link.vehicle_lost, 2.5, lambda: _drive_for(link, 0.02))
        assert wait_until(
            lambda: not link.vehicle_lost, HEARTBEAT_WAIT_S, lambda: _drive_for(link, 0.02)
        )
        assert link.taken_over.startswith("vehicle disarmed") and not link.active
        assert not vehicle.armed
