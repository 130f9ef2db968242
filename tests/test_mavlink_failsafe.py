"""Failsafes of both ends fire at their timeouts (+- one step), on a frozen clock.

Vehicle (ArduSub model): guided set-point timeout 3 s -> stop; pilot-input timeout 3 s ->
neutral (and disarm with FS_PILOT_INPUT = 2); GCS heartbeat failsafe 5 s -> disarm,
counting only the GCS's system id. Link: a stale command -> neutral after
``command_timeout_s``; no vehicle HEARTBEAT for ``vehicle_timeout_s`` -> vehicle lost.
"""

from __future__ import annotations

import pytest
from _mavlink_support import SwitchableClock, link_and_vehicle, make_config, polled, raw_endpoint

from services.simplant.vehicle import SubMode

DT = 0.05  # one step of the stepped loops below, s


def _up(command_mode: str, **over: object):  # type: ignore[no-untyped-def]
    clock = SwitchableClock()
    cfg = make_config(mavlink__command_mode=command_mode, **over)
    return clock, cfg


def _step_both(link, vehicle, clock, t: float, send: tuple[float, float, float] | None):  # type: ignore[no-untyped-def]
    clock.set(t)
    if send is not None:
        link.send_velocity(*send, now=t)
    link.poll(now=t)
    vehicle.poll(now=t, timeout_s=0.002)


def _first_time(times_values, pred) -> float:  # type: ignore[no-untyped-def]
    for t, v in times_values:
        if pred(v):
            return float(t)
    raise AssertionError("never happened")


@pytest.mark.parametrize("command_mode", ["guided_velocity", "manual_control"])
def test_vehicle_stops_when_the_actuator_goes_silent(command_mode: str) -> None:
    """Guided set-point timeout (GUIDED) or pilot-input timeout (MANUAL): 3 s."""
    clock, cfg = _up(command_mode, vehicle__fs_pilot_input=1, vehicle__fs_gcs_enable=0)
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        _step_both(link, vehicle, clock, t0, (0.15, 0.0, 0.0))
        last_cmd = t0
        assert vehicle.commanded_velocity(t0)[0] == pytest.approx(0.15)
        # the actuator (link) is dead from now on: only the vehicle runs
        trace = []
        t = t0
        while t < t0 + 4.0:
            t += DT
            vehicle.poll(now=t, timeout_s=0.0)
            trace.append((t, vehicle.commanded_velocity(t)[0]))
        stop = _first_time(trace, lambda u: u == 0.0)
        assert stop - last_cmd == pytest.approx(3.0, abs=DT + 1e-9)
        assert vehicle.body_velocity(t)[0] < 0.01  # the thrust decayed too
        assert vehicle.armed  # FS_PILOT_INPUT = 1 / guided timeout: neutral, not disarmed


def test_pilot_failsafe_disarms_with_fs_pilot_input_2() -> None:
    clock, cfg = _up("manual_control", vehicle__fs_pilot_input=2, vehicle__fs_gcs_enable=0)
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        _step_both(link, vehicle, clock, t0, (0.1, 0.0, 0.1))
        t, trace = t0, []
        while t < t0 + 4.0:
            t += DT
            vehicle.poll(now=t)
            trace.append((t, vehicle.armed))
        assert _first_time(trace, lambda armed: not armed) - t0 == pytest.approx(3.0, abs=DT)
        assert any(e.kind == "pilot_failsafe" for e in vehicle.events)


def test_gcs_heartbeat_failsafe_counts_only_the_gcs_system() -> None:
    """Set-points keep coming, but no HEARTBEAT from SYSID_MYGCS: disarm after 5 s; a
    foreign system's heartbeats do not keep the vehicle alive."""
    clock, cfg = _up(
        "guided_velocity",
        mavlink__identity="gcs",
        vehicle__fs_gcs_enable=2,
        vehicle__fs_pilot_input=0,
    )
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        link.poll(now=t0)  # last GCS heartbeat at t0
        vehicle.poll(now=t0, timeout_s=0.002)
        gcs = raw_endpoint(vehicle.local_address[1], sysid=255)
        foreign = raw_endpoint(vehicle.local_address[1], sysid=42)
        m = gcs.mavlink
        try:
            t, trace = t0, []
            while t < t0 + 6.0:
                t += DT
                sp = m.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, m.MAV_FRAME_BODY_NED, 0x5C7, 0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0
                )
                gcs.send(sp)  # a set-point is not a heartbeat
                foreign.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, 8, 0, 0, 4, 3))
                vehicle.poll(now=t, timeout_s=0.002)
                trace.append((t, vehicle.armed))
        finally:
            gcs.close()
            foreign.close()
        assert _first_time(trace, lambda armed: not armed) - t0 == pytest.approx(5.0, abs=DT)
        assert any(e.kind == "gcs_failsafe" for e in vehicle.events)


def test_gcs_failsafe_depth_hold_changes_mode_instead() -> None:
    clock, cfg = _up(
        "guided_velocity",
        mavlink__identity="gcs",
        vehicle__fs_gcs_enable=3,
        vehicle__fs_pilot_input=0,
    )
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        t = t0
        while t < t0 + 5.5:
            t += DT
            vehicle.poll(now=t)
        assert vehicle.armed and vehicle.mode == SubMode.ALT_HOLD
        assert vehicle.commanded_velocity(t) == (0.0, 0.0, 0.0)


def test_a_companions_heartbeat_does_not_keep_the_gcs_failsafe_quiet() -> None:
    """The pilot's GCS (system 255) goes silent while the companion link (the vehicle's own
    system id, component 191) heartbeats and streams set-points: ArduSub counts only its
    GCS's traffic, so its GCS failsafe disarms 5 s after the GCS's last HEARTBEAT."""
    clock, cfg = _up("guided_velocity", vehicle__fs_gcs_enable=2, vehicle__fs_pilot_input=0)
    assert cfg.mavlink.identity == "companion" and cfg.mavlink.identity_ids() == (1, 191)
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        gcs = raw_endpoint(vehicle.local_address[1], sysid=255)
        m = gcs.mavlink
        try:
            gcs.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, 8, 0, 0, 4, 3))  # then silent
            vehicle.poll(now=t0, timeout_s=0.01)
            t, trace = t0, []
            while t < t0 + 6.0:
                t += DT
                _step_both(link, vehicle, clock, t, (0.1, 0.0, 0.0))
                trace.append((t, vehicle.armed))
        finally:
            gcs.close()
        assert link.counters["commands_sent"] > 100  # the companion kept driving
        assert _first_time(trace, lambda armed: not armed) - t0 == pytest.approx(5.0, abs=DT)
        assert any(e.kind == "gcs_failsafe" for e in vehicle.events)


@pytest.mark.parametrize("command_mode", ["guided_velocity", "manual_control"])
def test_link_sends_neutral_when_commands_go_stale(command_mode: str) -> None:
    clock, cfg = _up(command_mode, mavlink__command_timeout_s=1.0)
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        _step_both(link, vehicle, clock, t0, (0.1, -0.1, 0.2))
        t, trace = t0, []
        while t < t0 + 2.0:
            t += DT
            _step_both(link, vehicle, clock, t, None)  # the planner stopped feeding us
            trace.append((t, vehicle.commanded_velocity(t)))
        stop = _first_time(trace, lambda v: v == (0.0, 0.0, 0.0))
        assert stop - t0 == pytest.approx(1.0, abs=DT + 1e-9)
        assert link.counters["stale_neutral"] == 1
        assert vehicle.armed  # the link's own failsafe is neutral, not disarm


def test_link_refresh_keeps_a_steady_command_alive_past_the_guided_timeout() -> None:
    clock, cfg = _up("guided_velocity")
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        t = t0
        while t < t0 + 8.0:
            t += 0.15  # the paper's dt: the actuator streams one control per step
            _step_both(link, vehicle, clock, t, (0.1, 0.0, 0.0))
            assert vehicle.commanded_velocity(t)[0] == pytest.approx(0.1)
        assert vehicle.armed and not vehicle.failsafe_gcs and not vehicle.failsafe_pilot


def test_link_detects_vehicle_loss_at_its_timeout() -> None:
    clock, cfg = _up("guided_velocity", mavlink__vehicle_timeout_s=3.0)
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        with polled(vehicle):
            link.handshake()
        t0 = clock.freeze()
        vehicle.poll(now=t0)  # the vehicle's last HEARTBEAT goes out at t0 (1 Hz)
        vehicle._next_heartbeat = t0
        vehicle.poll(now=t0)
        link.poll(now=t0, timeout_s=0.01)
        t, trace = t0, []
        while t < t0 + 4.0:
            t += DT
            link.poll(now=t)  # the vehicle is gone: nothing is polled there
            trace.append((t, link.vehicle_lost))
        assert _first_time(trace, bool) - t0 == pytest.approx(3.0, abs=DT + 1e-9)
        assert link.send_velocity(0.2, 0.0, 0.0, now=t) == (0.0, 0.0, 0.0)
