"""``seaservo launch`` and ``seaservo certs`` on one machine (the two-host case is
tests/test_deploy_netns.py): supervision, restart policies, refusals, certificates."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import open_router, open_session
from common.config import ConfigError, build_config
from common.procs import ServiceSpec, free_tcp_ports, write_toml
from seaservo.certs import make_certs
from seaservo.launch import Supervisor, check_endpoints, role_services, router_tls

PY = sys.executable
REPO = Path(__file__).resolve().parent.parent
PEER = str(REPO / "tests" / "bus_peer.py")


def _loopback_table(port: int, **deploy: object) -> dict:
    return {
        "bus": {
            "mode": "client",
            "connect": [f"tcp/127.0.0.1:{port}"],
            "router": {"listen": [f"tcp/127.0.0.1:{port}"]},
        },
        "deploy": {"restart_delay_s": 0.1, "start_timeout_s": 10.0, **deploy},
    }


def _supervise(tmp_path: Path, specs: list[ServiceSpec], **deploy: object) -> Supervisor:
    (port,) = free_tcp_ports(1)
    table = _loopback_table(port, **deploy)
    cfg = build_config(table)
    cfg_path = write_toml(tmp_path / "config.toml", table)
    router = open_router(cfg)
    bus = open_session(cfg, "launcher", alive=False)
    sup = Supervisor(
        cfg,
        specs,
        bus,
        config_path=cfg_path,
        log_dir=tmp_path / "logs",
        stop=threading.Event(),
        report=lambda text: None,
    )
    sup._closers = [bus.close, router.close]  # type: ignore[attr-defined]
    return sup


def _close(sup: Supervisor) -> None:
    for close in sup._closers:  # type: ignore[attr-defined]
        close()


def _peer(name: str, cfg: str) -> ServiceSpec:
    return ServiceSpec(name, argv=[PY, PEER, "--config", cfg, "--service", name])


def test_required_service_that_keeps_failing_stops_the_launch_with_exit_1(tmp_path: Path) -> None:
    messages: list[str] = []
    cfg_file = tmp_path / "config.toml"
    specs = [
        _peer("vision", str(cfg_file)),
        ServiceSpec("actuator", argv=[PY, "-c", "print('no vehicle'); raise SystemExit(3)"]),
    ]
    sup = _supervise(tmp_path, specs, max_restarts=2)
    sup.report = messages.append
    try:
        t = time.monotonic()
        code = sup.run()
        elapsed = time.monotonic() - t
    finally:
        _close(sup)
    assert code == 1
    assert "actuator exited with 3 before it was alive and keeps failing" in sup.failure
    assert "2 restarts" in sup.failure and "no vehicle" in sup.failure  # the log's tail
    assert sum("restart" in m and m.startswith("seaservo launch: actuator") for m in messages) == 2
    assert sup.group.results["vision"].stopped_by == "SIGINT"  # the others stopped cleanly
    assert elapsed < 20.0


def test_optional_service_may_fail_for_good(tmp_path: Path) -> None:
    cfg_file = tmp_path / "config.toml"
    specs = [
        _peer("vision", str(cfg_file)),
        ServiceSpec("recorder", argv=[PY, "-c", "raise SystemExit(1)"]),
    ]
    sup = _supervise(tmp_path, specs, max_restarts=1, optional=["recorder"])
    try:
        timer = threading.Timer(3.0, sup.stop.set)
        timer.start()
        code = sup.run()
        timer.cancel()
    finally:
        _close(sup)
    assert code == 0
    assert sup.failure is None
    assert sup.tracks["recorder"].done and not sup.tracks["vision"].done


def test_killed_service_is_restarted_then_all_stop_on_request(tmp_path: Path) -> None:
    cfg_file = tmp_path / "config.toml"
    sup = _supervise(tmp_path, [_peer("vision", str(cfg_file)), _peer("planner", str(cfg_file))])
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(sup.run()))
    try:
        runner.start()
        assert sup.bus.wait_alive(["vision", "planner"], timeout=20.0)
        first = sup.group.pid("planner")
        sup.group.send("planner", signal.SIGKILL)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if sup.group.pid("planner") != first and sup.bus.wait_alive(["planner"], 0.1):
                break
            time.sleep(0.1)
        assert sup.group.pid("planner") != first, "planner was not restarted"
        assert len(sup.tracks["planner"].restarts) == 1
        sup.stop.set()
        runner.join(timeout=30.0)
    finally:
        sup.stop.set()
        runner.join(timeout=30.0)
        _close(sup)
    assert result == [0]
    assert {r.stopped_by for r in sup.group.results.values()} == {"SIGINT"}


def test_policy_never_does_not_restart(tmp_path: Path) -> None:
    specs = [ServiceSpec("vision", argv=[PY, "-c", "raise SystemExit(2)"])]
    sup = _supervise(tmp_path, specs, restart={"vision": "never"})
    try:
        code = sup.run()
    finally:
        _close(sup)
    assert code == 1
    assert len(sup.tracks["vision"].restarts) == 0
    assert "policy never" in (sup.failure or "")


def test_placement_is_configuration() -> None:
    cfg = build_config({"deploy": {"roles": {"vehicle": ["vision", "planner", "actuator"]}}})
    assert role_services(cfg, "vehicle") == ["vision", "planner", "actuator"]
    assert role_services(build_config(), "topside") == ["planner"]
    with pytest.raises(ConfigError, match="unknown role"):
        role_services(cfg, "boat")
    with pytest.raises(ConfigError, match="twice"):
        build_config({"deploy": {"roles": {"sim": ["vision", "vision"]}}})


def test_nothing_listens_beyond_loopback_in_the_clear() -> None:
    clear = build_config({"bus": {"router": {"listen": ["tcp/192.168.2.2:7448"]}}})
    with pytest.raises(ConfigError, match="without TLS"):
        check_endpoints(clear)
    no_identity = build_config({"bus": {"router": {"listen": ["tls/192.168.2.2:7448"]}}})
    with pytest.raises(ConfigError, match="identity is empty"):
        check_endpoints(no_identity)
    check_endpoints(build_config())  # loopback only: fine


def test_shipped_role_configs_load_and_are_secured() -> None:
    import tomllib

    for role in ("vehicle", "topside", "sim"):
        table = tomllib.loads((REPO / "deploy" / f"{role}.toml").read_text(encoding="utf-8"))
        table.get("deploy", {}).pop("router_zenoh_config", None)
        cfg = build_config(table)
        check_endpoints(cfg)
        assert cfg.bus.mode == "client"
        for endpoint in cfg.bus.router.listen:
            assert endpoint.startswith(("tcp/127.0.0.1:", "tls/")), endpoint
    assert (REPO / "deploy" / "systemd" / "seaservo-vehicle.service").is_file()
    assert (REPO / "deploy" / "systemd" / "seaservo-topside.service").is_file()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    make_certs(out, {"vehicle": ["vehicle", "10.1.2.3"], "topside": ["topside"]})
    return out


def test_certs_are_signed_by_the_ca_with_the_identity_as_common_name(certs: Path) -> None:
    for name in ("vehicle", "topside"):
        verify = subprocess.run(
            ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / f"{name}.pem")],
            capture_output=True,
            text=True,
            check=False,
        )
        assert verify.returncode == 0, verify.stderr
        text = subprocess.run(
            ["openssl", "x509", "-in", str(certs / f"{name}.pem"), "-noout", "-text"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert f"CN = {name}" in text
        assert "TLS Web Server Authentication, TLS Web Client Authentication" in text
        assert stat.S_IMODE(os.stat(certs / f"{name}.key").st_mode) == 0o600
    vehicle = subprocess.run(
        ["openssl", "x509", "-in", str(certs / "vehicle.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "IP Address:10.1.2.3" in vehicle and "DNS:vehicle" in vehicle


def test_router_tls_names_the_identity_files(certs: Path) -> None:
    cfg = build_config({"deploy": {"identity": "vehicle", "certs_dir": str(certs)}})
    tls = router_tls(cfg)["transport/link/tls"]
    assert tls["listen_certificate"].endswith("vehicle.pem") and tls["enable_mtls"] is True
    missing = build_config({"deploy": {"identity": "ghost", "certs_dir": str(certs)}})
    with pytest.raises(ConfigError, match="seaservo certs"):
        router_tls(missing)


def test_launch_command_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    (port,) = free_tcp_ports(1)
    table = _loopback_table(port, roles={"sim": ["vision"]})
    cfg = write_toml(tmp_path / "sim.toml", table)
    proc = subprocess.Popen(
        [PY, "-m", "seaservo.cli", "launch", "--role", "sim", "--config", str(cfg),
         "--run-dir", str(tmp_path / "run")],
        stderr=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        lines: list[str] = []
        assert proc.stderr is not None
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            lines.append(line)
            if "up: vision" in line:
                break
        assert any("up: vision" in ln for ln in lines), "".join(lines)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=20.0)
        rest = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, rest
    assert "vision stopped (SIGINT, exit 0)" in rest
    assert (tmp_path / "run" / "config.toml").is_file()
