"""``seaservo demo --config F`` honours what the user's config sets and refuses, naming the
key, what the demo must own: it has no pilot (``mavlink.engage`` must be "auto"), it runs the
mission clock (``scenario.t0``) and the policy of ``--policy``, and it connects the two ends
of the MAVLink link (both or neither of ``mavlink.url`` / ``vehicle.url``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from common.config import ConfigError
from seaservo.demo import PILOTLESS, free_udp_port, run_config
from seaservo.procs import free_tcp_ports


def test_without_a_user_config_the_demo_picks_free_ports_and_flies_without_a_pilot() -> None:
    cfg, set_by_demo = run_config({}, "periodic", 8.0)
    assert cfg.mavlink.engage == "auto" and cfg.vehicle.fs_pilot_input == 0
    assert set(PILOTLESS) <= set(set_by_demo)
    assert cfg.trigger.policy == "periodic"
    port = int(cfg.mavlink.url.rsplit(":", 1)[1])
    assert cfg.mavlink.url.startswith("udpin:") and cfg.vehicle.url == f"udpout:127.0.0.1:{port}"


def test_what_the_user_sets_is_kept() -> None:
    ports = free_tcp_ports(4)
    udp = free_udp_port()
    table: dict[str, Any] = {
        "bus": {
            "ports": dict(zip(("simplant", "vision", "planner", "actuator"), ports, strict=True))
        },
        "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "identity": "gcs"},
        "vehicle": {"url": f"udpout:127.0.0.1:{udp}", "fs_pilot_input": 2},
    }
    cfg, set_by_demo = run_config(table, "selftriggered", 8.0)
    assert [cfg.bus.ports.simplant, cfg.bus.ports.actuator] == [ports[0], ports[3]]
    assert cfg.mavlink.url == table["mavlink"]["url"] and cfg.vehicle.url == table["vehicle"]["url"]
    assert cfg.vehicle.fs_pilot_input == 2 and cfg.mavlink.identity == "gcs"
    assert not any(k.startswith(("bus.ports.", "mavlink.url", "vehicle.")) for k in set_by_demo)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"scenario": {"t0": 12.0}}, "'scenario.t0'"),
        ({"mavlink": {"engage": "pilot"}}, "'mavlink.engage'"),
        ({"mavlink": {"url": "udpin:127.0.0.1:14551"}}, "'vehicle.url'"),
        ({"vehicle": {"url": "udpout:127.0.0.1:14551"}}, "'mavlink.url'"),
        ({"trigger": {"policy": "paper"}}, "'trigger.policy'"),
    ],
)
def test_a_key_the_demo_must_own_is_refused_by_name(table: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        run_config(table, "selftriggered", 8.0)


def test_the_command_refuses_it_with_exit_2_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "demo.toml"
    bad.write_text('[mavlink]\nengage = "pilot"\n', encoding="utf-8")
    out = tmp_path / "demo"
    done = subprocess.run(
        [sys.executable, "-m", "seaservo.cli", "demo", "--config", str(bad), "--out", str(out)],
        cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=60,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "'mavlink.engage'" in done.stderr and "no pilot" in done.stderr
    assert not out.exists()
