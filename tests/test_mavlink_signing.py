"""MAVLink 2 signing: with a key on the vehicle, only correctly signed commands act."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import msgspec
import pytest
from _mavlink_support import link_and_vehicle, make_config, polled, raw_endpoint, wait_until

from common.mavlink_io import SigningKeyError, load_signing_key
from services.actuator.mavlink_link import HandshakeError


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


def test_signed_link_controls_a_signed_vehicle_and_unsigned_commands_do_nothing(
    tmp_path: Path,
) -> None:
    key = _key_file(tmp_path, "correct horse battery staple")
    cfg = make_config(
        mavlink__signing_key_file=key,
        vehicle__signing_key_file=key,
        mavlink__command_mode="manual_control",
    )
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        link.handshake()
        assert vehicle.armed
        link.send_neutral()
        vport = vehicle.local_address[1]
        unsigned = raw_endpoint(vport, sysid=255)  # the right system id, but no signature
        wrong = raw_endpoint(vport, sysid=255, key=hashlib.sha256(b"wrong").digest())
        m = unsigned.mavlink
        try:
            commands = vehicle.counters["commands"]
            rejected = vehicle.endpoint.rejected_signature
            for ep in (unsigned, wrong):
                ep.send(
                    m.MAVLink_command_long_message(
                        1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                )
                ep.send(m.MAVLink_manual_control_message(1, 1000, 0, 0, 1000, 0))
            assert wait_until(lambda: vehicle.endpoint.rejected_signature >= rejected + 4)
            time.sleep(0.05)
            assert vehicle.armed
            assert vehicle.counters["commands"] == commands
            assert vehicle.commanded_velocity() == (0.0, 0.0, 0.0)
        finally:
            unsigned.close()
            wrong.close()
        # the signed link still commands it
        link.send_velocity(0.1, 0.0, 0.0)
        assert wait_until(lambda: vehicle.commanded_velocity()[0] == pytest.approx(0.1, abs=1e-3))


def test_unsigned_link_cannot_arm_a_signed_vehicle(tmp_path: Path) -> None:
    key = _key_file(tmp_path, "f" * 64)
    cfg = make_config(vehicle__signing_key_file=key)
    with link_and_vehicle(cfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match="no COMMAND_ACK"):
            link.handshake()  # it hears the vehicle, but its commands are dropped
        assert not vehicle.armed and vehicle.endpoint.rejected_signature > 0


def test_link_with_a_wrong_key_ignores_a_signed_vehicle(tmp_path: Path) -> None:
    cfg = make_config(
        mavlink__signing_key_file=_key_file(tmp_path, "one", "a"),
        mavlink__heartbeat_wait_s=0.5,
    )
    vcfg = msgspec.structs.replace(cfg.vehicle, signing_key_file=_key_file(tmp_path, "two", "b"))
    with link_and_vehicle(cfg, vehicle_cfg=vcfg) as (link, vehicle), polled(vehicle):
        with pytest.raises(HandshakeError, match="no HEARTBEAT"):
            link.handshake()
        assert link.endpoint.rejected_signature > 0 and not vehicle.armed
