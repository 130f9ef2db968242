"""The vehicle shared with its pilot, at the link: seaservo as a companion computer (the
vehicle's system id, component 191) next to a QGroundControl-like GCS (255 / 190), both on
the vehicle's channel 0 through one router. The link never arms the vehicle and never
changes its mode; it drives exactly while the pilot has it armed in GUIDED; it never takes
an ACK meant for the GCS; it leaves the telemetry rates the GCS asked for as they are; and
the pilot hears every change of state."""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import msgspec
import pytest
from _mavlink_support import (
    Poller,
    ScriptedGcs,
    UdpRouter,
    make_config,
    polled,
    wait_until,
)

from common.config import ConfigError, build_config
from common.mavlink_io import dialect
from services.actuator.mavlink_link import MavlinkLink
from services.simplant.vehicle import ArduSubVehicle, SubMode

M = dialect()


@dataclass
class Shared:
    link: MavlinkLink
    vehicle: ArduSubVehicle
    gcs: ScriptedGcs
    router: UdpRouter
    poller: Poller


@contextlib.contextmanager
def shared_vehicle(
    drop_from_link: threading.Event | None = None, **over: object
) -> Iterator[Shared]:
    """Yield the link (engage = "pilot", companion), a scripted GCS and the simulated vehicle
    behind one router; with ``drop_from_link`` set, the router drops the link's
    COMMAND_LONGs. Everything is closed afterwards, also on failure."""
    cfg = make_config(
        mavlink__engage="pilot", vehicle__fs_pilot_input=2, mavlink__vehicle_timeout_s=1.5, **over
    )
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    mav = M.MAVLink(None, 0, 0)
    mav.robust_parsing = True

    def drop(source: int, data: bytes) -> bool:
        if drop_from_link is None or not drop_from_link.is_set() or source != 1:
            return False
        return any(m.get_type() == "COMMAND_LONG" for m in mav.parse_buffer(data) or ())

    try:
        with (
            ScriptedGcs() as gcs,
            UdpRouter([link.local_address[1], gcs.port], drop=drop) as router,
        ):
            vcfg = msgspec.structs.replace(
                cfg.vehicle, url=f"udpout:127.0.0.1:{router.master_port}"
            )
            with ArduSubVehicle(vcfg) as vehicle, polled(vehicle) as poller:
                # the router knows the vehicle once it heard it (as mavlink-router does)
                assert wait_until(lambda: gcs.heartbeats.get((1, 1), 0) > 0, 3.0)
                yield Shared(link, vehicle, gcs, router, poller)
    finally:
        link.endpoint.close()


def _drive(link: MavlinkLink, seconds: float, u: float = 0.1) -> None:
    """Ask for surge ``u`` and poll the link every 20 ms for ``seconds`` (what the actuator
    service does), handshaking again when the vehicle was handed to it."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send_velocity(u, 0.0, 0.0)
        link.poll(timeout_s=0.02)
        if not link.active and not link.taken_over and not link.vehicle_lost:
            link.handshake()


def _until(link: MavlinkLink, cond, timeout_s: float = 4.0) -> bool:  # type: ignore[no-untyped-def]
    return wait_until(cond, timeout_s, lambda: _drive(link, 0.02))


def _texts(sv: Shared) -> list[str]:
    return sv.gcs.texts_from(*sv.link.cfg.identity_ids())


def test_the_link_waits_for_the_pilot_and_never_arms_or_changes_the_mode() -> None:
    with shared_vehicle() as sv:
        sv.link.handshake()
        assert sv.link.ready and not sv.link.active
        assert sv.link.taken_over.startswith("waiting for the pilot to arm in GUIDED")
        _drive(sv.link, 2.0)
        assert not sv.vehicle.armed and sv.vehicle.mode == SubMode.MANUAL
        assert sv.vehicle.counters["setpoints"] == 0
        # the only commands it sent: telemetry requests (to it, not the GCS)
        assert {c for c, *_ in sv.gcs.acks_others} <= {M.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert _until(sv.link, lambda: any("seaservo ready" in t for t in _texts(sv)))
        assert sv.vehicle.counters["ignored_foreign"] == 0  # no MANUAL_CONTROL from it


def test_it_drives_exactly_while_the_pilot_has_it_armed_in_guided() -> None:
    with shared_vehicle() as sv:
        link, vehicle, gcs = sv.link, sv.vehicle, sv.gcs
        link.handshake()
        assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
        assert gcs.arm() == M.MAV_RESULT_ACCEPTED  # the pilot arms, in GUIDED
        assert _until(link, lambda: link.active)
        assert _until(link, lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1))
        # the pilot takes over: MANUAL, and drives with the sticks
        assert gcs.set_mode(SubMode.MANUAL) == M.MAV_RESULT_ACCEPTED
        assert _until(link, lambda: bool(link.taken_over))
        before = vehicle.counters["setpoints"]
        gcs.set_sticks(x=500)
        _drive(link, 1.5)
        assert vehicle.counters["setpoints"] == before  # nothing from seaservo
        assert vehicle.commanded_velocity()[0] == pytest.approx(0.25, abs=0.01)  # the sticks
        gcs.set_sticks()
        # handed back: GUIDED, still armed
        assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
        assert _until(link, lambda: link.active)
        assert _until(link, lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1))
        # the pilot disarms: disengaged, and it stays disarmed
        assert gcs.arm(False) == M.MAV_RESULT_ACCEPTED
        assert _until(link, lambda: not link.active)
        _drive(link, 2.0)
        assert not vehicle.armed and vehicle.mode == SubMode.GUIDED
        assert link.counters["taken_over"] == 2
        texts = _texts(sv)
        for said in ("seaservo ready", "seaservo engaged", "seaservo disengaged (MANUAL)",
                     "seaservo disengaged (disarmed)"):  # fmt: skip
            assert any(t.startswith(said) for t in texts), (said, texts)
        assert vehicle.counters["ignored_foreign"] == 0  # never a MANUAL_CONTROL from it


def test_statustexts_to_the_pilot_are_rate_limited() -> None:
    with shared_vehicle(mavlink__statustext_interval_s=0.5) as sv:
        link = sv.link
        link.handshake()
        for i in range(6):
            link.notify(f"seaservo: test {i}")
        assert _until(link, lambda: len(_texts(sv)) >= 7, 6.0)  # ready + 6
        with sv.gcs._lock:
            times = [t for t, s, c, _ in sv.gcs.texts if (s, c) == link.cfg.identity_ids()]
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert min(gaps) >= 0.5 - 0.05, gaps
        link.send_named_values({"SS_PosErr": 0.25, "SS_NextTrg": 7.0, "too_long_a_name": 1.0})
        assert _until(link, lambda: {"SS_PosErr", "SS_NextTrg", "too_long_a"} <= set(sv.gcs.named))
        assert sv.gcs.named["SS_PosErr"] == pytest.approx(0.25)


def test_no_ack_meant_for_the_gcs_satisfies_the_links_wait_and_vice_versa() -> None:
    """The router floods every ACK to every peer. The link's own SET_MESSAGE_INTERVAL never
    reaches the vehicle while the GCS's do, and are acknowledged: the link waits in vain
    (ACKs for 255 / 190 are counted, not taken). Then the GCS waits for a command the link
    got acknowledged in the meantime: the ACK addressed to 1 / 191 is not the GCS's."""
    drop = threading.Event()
    with shared_vehicle(drop_from_link=drop) as sv:
        link, gcs = sv.link, sv.gcs
        link.handshake()
        drop.set()
        stop = threading.Event()

        def gcs_asks() -> None:
            while not stop.is_set():
                gcs.command("MAV_CMD_SET_MESSAGE_INTERVAL", float(M.MAVLINK_MSG_ID_ATTITUDE), 2e5)

        asker = threading.Thread(target=gcs_asks, daemon=True)
        asker.start()
        try:
            interval = [float(M.MAVLINK_MSG_ID_ATTITUDE), 1e5]
            result = link.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, interval, retries=1)
        finally:
            stop.set()
            asker.join(timeout=5)
        assert result is None
        assert link.counters["acks_not_ours"] >= 2
        assert sum(c == M.MAV_CMD_SET_MESSAGE_INTERVAL for c, _ in gcs.acks_ours) >= 2
        # vice versa: the link's ACKs reach the GCS addressed to 1 / 191
        drop.clear()
        before = len(gcs.acks_ours)
        assert link.command_long(M.MAV_CMD_REQUEST_MESSAGE, [0.0]) == M.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: (M.MAV_CMD_REQUEST_MESSAGE, 1, 191) in gcs.acks_others)
        assert len(gcs.acks_ours) == before


def test_telemetry_the_gcs_asked_for_keeps_its_rates() -> None:
    """The GCS asked for ATTITUDE at 4 Hz and SYS_STATUS at 2 Hz (REQUEST_DATA_STREAM, as
    QGroundControl does): the link asks only for the depth messages that do not arrive, and
    the GCS's rates on the shared channel stay as they were."""
    with shared_vehicle(mavlink__telemetry_wait_s=1.0) as sv:
        gcs = sv.gcs
        for stream, hz in ((M.MAV_DATA_STREAM_EXTRA1, 4), (M.MAV_DATA_STREAM_EXTENDED_STATUS, 2)):
            gcs._send(M.MAVLink_request_data_stream_message(1, 1, stream, hz, 1))
        att, sys_status = M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_SYS_STATUS
        assert wait_until(lambda: sv.vehicle.intervals().get(sys_status) == 0.5)
        asked = sv.link.request_telemetry()
        assert sorted(asked) == sorted(
            [M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_SCALED_PRESSURE2]
        )
        intervals = sv.vehicle.intervals()
        assert intervals[att] == 0.25 and intervals[sys_status] == 0.5
        assert intervals[M.MAVLINK_MSG_ID_VFR_HUD] == pytest.approx(1.0 / sv.link.cfg.depth_hz)


def test_a_reboot_while_engaged_leaves_the_vehicle_disarmed() -> None:
    with shared_vehicle() as sv:
        link, vehicle, gcs = sv.link, sv.vehicle, sv.gcs
        link.handshake()
        assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
        assert gcs.arm() == M.MAV_RESULT_ACCEPTED
        assert _until(link, lambda: link.active)
        sv.poller.call(vehicle.reboot)
        assert _until(link, lambda: not link.active)
        _drive(link, 2.5)
        assert not vehicle.armed and vehicle.mode == SubMode.MANUAL and not link.active


def test_after_a_link_loss_it_re_engages_only_a_vehicle_still_armed_in_guided() -> None:
    with shared_vehicle() as sv:
        link, vehicle, gcs, router = sv.link, sv.vehicle, sv.gcs, sv.router
        link.handshake()
        assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
        assert gcs.arm() == M.MAV_RESULT_ACCEPTED
        assert _until(link, lambda: link.active)
        router.paused.set()
        assert _until(link, lambda: link.vehicle_lost, 3.0)
        router.paused.clear()
        assert _until(link, lambda: link.active, 5.0)  # armed in GUIDED: the pilot's choice
        assert _until(link, lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1))
        assert _until(link, lambda: "seaservo: vehicle link restored" in _texts(sv))
        # lost again, and the pilot disarmed meanwhile (here: before the link hears it)
        router.paused.set()
        assert _until(link, lambda: link.vehicle_lost, 3.0)
        sv.poller.call(lambda: vehicle._disarm(vehicle.clock(), "GCS command"))
        router.paused.clear()
        _drive(link, 3.0)
        assert not vehicle.armed and not link.active and link.taken_over


@pytest.mark.parametrize(
    ("overrides", "names"),
    [
        ({"mavlink.command_mode": "manual_control"}, ["'mavlink.command_mode'", "identity", "gcs"]),
        ({"mavlink.vehicle_sysid": 0}, ["'mavlink.vehicle_sysid'", "companion"]),
        ({"mavlink.identity": "gcs", "mavlink.gcs_sysid": 1}, ["'mavlink.gcs_sysid'"]),
    ],
)
def test_an_identity_arducsub_would_not_obey_is_refused_with_what_to_do(
    overrides: dict[str, object], names: list[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        build_config(None, overrides)
    for name in names:
        assert name in str(info.value)
    assert build_config(None, {"mavlink.command_mode": "manual_control", "mavlink.identity": "gcs"})
