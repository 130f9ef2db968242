"""The [bus] section: defaults for the embedded loopback mesh, and refusal of bad values."""

from __future__ import annotations

import pytest

from common.config import ConfigError, build_config, default_config


def test_bus_defaults_are_loopback_peer_mesh_without_multicast_or_shm() -> None:
    bus = default_config().bus
    assert bus.mode == "peer"
    assert bus.vehicle_id == "rov1"
    assert not bus.multicast_scouting
    assert not bus.shared_memory
    assert all(ep.startswith("tcp/127.0.0.1:") for ep in bus.router.listen)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"bus.vehicle_id": "rov/1"}, r"bus\.vehicle_id"),
        ({"bus.vehicle_id": ""}, r"bus\.vehicle_id"),
        ({"bus.ports.vision": 7451}, r"bus\.ports"),
        ({"bus.ports.planner": 80}, r"bus\.ports\.planner"),
        ({"bus.listen": ["127.0.0.1:7447"]}, r"bus\.listen"),
        ({"bus.lease_ms": 10}, r"bus\.lease_ms"),
        ({"bus.mode": "router"}, r"\$\.bus\.mode"),
        ({"bus.zenoh_config": "no-such-file.json5"}, r"bus\.zenoh_config"),
        ({"bus.mode": "client", "bus.router.listen": []}, r"client"),
    ],
)
def test_bad_bus_values_are_refused_with_their_key(overrides: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_config(None, overrides)


def test_unknown_bus_key_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"bus\.multicast"):
        build_config({"bus": {"multicast": True}})
