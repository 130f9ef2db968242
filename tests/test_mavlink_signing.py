"""MAVLink 2 signing as ArduPilot does it, and what it really protects: with a key on the
vehicle, its channel 0 (on a BlueROV2 the link to BlueOS's MAVLink router, or a Pixhawk's
USB) still takes unsigned commands; only its further channels (a second MAVLink port, e.g.
a tether-side endpoint) act on correctly signed commands alone. The vehicle signs what it
sends on every channel."""

from __future__ import annotations

import contextlib
import hashlib
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
from _mavlink_support import link_and_vehicle, make_config, polled, raw_endpoint, wait_until

from common.config import Config
from common.mavlink_io import MavlinkEndpoint, SigningKeyError, load_signing_key
from seaservo.demo import free_udp_port
from services.actuator.mavlink_link import HandshakeError, MavlinkLink
from services.simplant.vehicle import ArduSubVehicle


def _key_file(tmp_path: Path, text: str, name: str = "key") -> str:
    p = tmp_path / name
    p.write_text(text + "\n")
    return str(p)


def test_key_file_hex_or_passphrase(tmp_path: Path) -> None:
    hexkey = "ab" * 32
    assert load_signing_key(_key_file(tmp_path, hexkey, "h")) == bytes.fromhex(hexkey)
    assert (
        load_signing_key(_key_file(tmp_path, "sea servo", "p"))
        == hashlib.sha256(b"sea servo").digest()
    )
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")
    with pytest.raises(SigningKeyError, match="empty"):
        load_signing_key(_key_file(tmp_path, "", "e"))


@contextlib.contextmanager
def _on_channel_1(cfg: Config) -> Iterator[tuple[MavlinkLink, ArduSubVehicle]]:
    """Yield (link, vehicle) connected through the vehicle's channel 1 (``extra_urls``: a
    second MAVLink port of the autopilot, e.g. a tether-side endpoint); its channel 0 goes to
    a port nobody listens on. Both are closed afterwards."""
    link = MavlinkLink(cfg.mavlink, cfg.limits)
    vehicle = None
    try:
        vcfg = msgspec.structs.replace(
            cfg.vehicle,
            url=f"udpout:127.0.0.1:{free_udp_port()}",
            extra_urls=[f"udpout:127.0.0.1:{link.local_address[1]}"],
        )
        vehicle = ArduSubVehicle(vcfg)
        yield link, vehicle
    finally:
        link.endpoint.close()
        if vehicle is not None:
            vehicle.close()


def _intruders(port: int) -> list[MavlinkEndpoint]:
    """Return an unsigned and a wrongly signed sender of the GCS's system id to ``port``."""
    return [
        raw_endpoint(port, sysid=255),  # the right system id, but no signature
        raw_endpoint(port, sysid=255, key=hashlib.sha256(b"wrong").digest()),
    ]


def _disarm_and_stick(ep: MavlinkEndpoint) -> None:
    m = ep.mavlink
    ep.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, *[0.0] * 7))
    ep.send(m.MAVLink_manual_control_message(1, 1000, 0, 0, 1000, 0))


def test_channel_0_accepts_unsigned_commands_even_with_a_key_as_ardupilot_does(
    tmp_path: Path,
) -> None:
    """Channel 0 (on a BlueROV2: BlueOS's router link to ArduSub) takes unsigned and wrongly
    signed packets although the vehicle has a key (GCS_Signing.cpp accept_unsigned_callback):
    an unsigned link arms it, and an unsigned intruder disarms it. Signing there protects
    nothing; whatever can reach the router can command the vehicle."""
    key = _key_file(tmp_path, "correct horse battery staple")
    cfg = make_config(vehicle__signing_key_file=key)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()  # unsigned, yet acknowledged and armed
        assert vehicle.armed and vehicle.endpoint.rejected_signature == 0
        unsigned, wrong = _intruders(vehicle.local_address[1])
        try:
            _disarm_and_stick(unsigned)
            assert wait_until(lambda: not vehicle.armed)
            m = wrong.mavlink
            arm = m.MAV_CMD_COMPONENT_ARM_DISARM
            wrong.send(m.MAVLink_command_long_message(1, 1, arm, 0, 1.0, *[0.0] * 6))
            assert wait_until(lambda: vehicle.armed)  # a wrong signature is no better
        finally:
            unsigned.close()
            wrong.close()
        assert vehicle.endpoint.rejected_signature == 0


def test_a_signed_link_controls_the_vehicle_on_a_signed_channel_and_intruders_do_nothing(
    tmp_path: Path,
) -> None:
    """On a further channel (channel 1) the vehicle's key is enforced: the signed link arms
    and drives it; unsigned and wrongly signed commands there are dropped."""
    key = _key_file(tmp_path, "correct horse battery staple")
    cfg = make_config(
        mavlink__signing_key_file=key,
        vehicle__signing_key_file=key,
        mavlink__command_mode="manual_control",
    )
    with _on_channel_1(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()
        assert vehicle.armed
        link.send_neutral()
        channel = vehicle.channels[1].endpoint
        intruders = _intruders(channel.local_address[1])
        try:
            commands = vehicle.counters["commands"]
            rejected = channel.rejected_signature
            for ep in intruders:
                _disarm_and_stick(ep)
            assert wait_until(lambda: channel.rejected_signature >= rejected + 4)
            time.sleep(0.05)
            assert vehicle.armed
            assert vehicle.counters["commands"] == commands
            assert vehicle.commanded_velocity() == (0.0, 0.0, 0.0)
        finally:
            for ep in intruders:
                ep.close()
        # the signed link still commands it
        link.send_velocity(0.1, 0.0, 0.0)
        assert wait_until(lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1, abs=1e-3))


def test_unsigned_link_cannot_arm_a_signed_vehicle_on_a_signed_channel(tmp_path: Path) -> None:
    key = _key_file(tmp_path, "f" * 64)
    cfg = make_config(vehicle__signing_key_file=key)
    with _on_channel_1(cfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match="no COMMAND_ACK"):
            link.handshake()  # it hears the vehicle, but its commands are dropped
        assert not vehicle.armed and vehicle.channels[1].endpoint.rejected_signature > 0


def test_link_with_a_wrong_key_ignores_a_signed_vehicle(tmp_path: Path) -> None:
    """The vehicle signs what it sends on every channel: a link with another key drops it."""
    cfg = make_config(
        mavlink__signing_key_file=_key_file(tmp_path, "one", "a"),
        mavlink__heartbeat_wait_s=0.5,
    )
    vcfg = msgspec.structs.replace(cfg.vehicle, signing_key_file=_key_file(tmp_path, "two", "b"))
    with link_and_vehicle(cfg, vehicle_cfg=vcfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match="no HEARTBEAT"):
            link.handshake()
        assert link.endpoint.rejected_signature > 0 and not vehicle.armed
