"""``seaservo launch`` and ``seaservo certs`` on one machine (the two-host case is
tests/test_deploy_netns.py): supervision, restart policies, refusals, certificates."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.bus import open_router, open_session
from common.config import ConfigError, build_config
from seaservo.certs import make_certs
from seaservo.launch import Supervisor, check_endpoints, role_services, router_tls
from seaservo.procs import ServiceSpec, free_tcp_ports, write_toml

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


def test_shipped_mavlink_ends_listen_where_blueos_sends_and_never_on_qgcs_port() -> None:
    """The actuator's MAVLink end in each shipped role config: on the companion, loopback
    (a BlueOS endpoint to 127.0.0.1); topside, every interface, since BlueOS forwards to
    the topside's tether address 192.168.2.1 (a loopback listener there hears nothing);
    never 14550, which QGroundControl holds."""
    import tomllib

    from common.mavlink_io import _split_url

    def mavlink_end(role: str) -> tuple[str, str, int]:
        table = tomllib.loads((REPO / "deploy" / f"{role}.toml").read_text(encoding="utf-8"))
        table.get("deploy", {}).pop("router_zenoh_config", None)
        return _split_url(build_config(table).mavlink.url)

    assert mavlink_end("vehicle") == ("udpin", "127.0.0.1", 14551)
    assert mavlink_end("topside") == ("udpin", "0.0.0.0", 14551)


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


# -- certificates: adding, refusing ------------------------------------------------------


def _certs_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "seaservo.cli", "certs", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=False,
        timeout=60,
    )


def _digests(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.suffix in (".pem", ".key")}


def test_certs_adds_an_identity_without_touching_the_others_and_refuses_a_reissue(
    tmp_path: Path,
) -> None:
    out = tmp_path / "ca"
    made = _certs_cli("--out", str(out), "--vehicle", "192.168.2.2", "--topside", "192.168.2.1")
    assert made.returncode == 0, made.stdout + made.stderr
    before = _digests(out)
    assert set(before) == {"ca.pem", "ca.key", "vehicle.pem", "vehicle.key", "topside.pem",
                           "topside.key"}  # fmt: skip
    added = _certs_cli("--out", str(out), "--identity", "laptop:192.168.2.10")
    assert added.returncode == 0, added.stdout
    after = _digests(out)
    assert {k: after[k] for k in before} == before  # CA, vehicle and topside byte for byte
    assert "laptop.pem" in after and "ACL rule" in added.stdout
    again = _certs_cli("--out", str(out))  # vehicle and topside by default: they exist
    assert again.returncode == 1
    assert "already in" in again.stderr and "--renew vehicle" in again.stderr  # an error
    assert _digests(out) == after  # nothing written
    renewed = _certs_cli("--out", str(out), "--renew", "vehicle")
    assert renewed.returncode == 0, renewed.stdout
    final = _digests(out)
    assert final["vehicle.pem"] != after["vehicle.pem"]
    assert {k: v for k, v in final.items() if not k.startswith("vehicle")} == {
        k: v for k, v in after.items() if not k.startswith("vehicle")
    }
    (out / "ca.key").rename(tmp_path / "ca.key.offline")  # the CA key kept offline
    lonely = _certs_cli("--out", str(out), "--identity", "spare:10.0.0.9")
    assert lonely.returncode == 1 and "ca.key" in lonely.stderr
    assert not (out / "spare.pem").exists() and (out / "ca.pem").read_bytes() == final["ca.pem"]


# -- run config, clock ---------------------------------------------------------------------


def test_overlays_merge_in_order_with_paths_taken_from_each_files_directory(
    tmp_path: Path,
) -> None:
    from seaservo.launch import prepare_run_config

    (tmp_path / "etc").mkdir()
    (tmp_path / "over").mkdir()
    base = write_toml(
        tmp_path / "etc" / "role.toml",
        {"deploy": {"router_zenoh_config": "role-router.json5"}, "scenario": {"seed": 4}},
    )
    over = write_toml(
        tmp_path / "over" / "sim.toml",
        {"scenario": {"seed": 9}, "vision": {"source": "sim"}, "bus": {"zenoh_config": ""}},
    )
    cfg, path = prepare_run_config([base, over], tmp_path / "run", t0=12.5)
    assert cfg.scenario.seed == 9 and cfg.vision.source == "sim"  # the overlay wins
    assert cfg.deploy.router_zenoh_config == str(tmp_path / "etc" / "role-router.json5")
    assert cfg.scenario.t0 == 12.5
    assert path == tmp_path / "run" / "config.toml" and path.is_file()


def test_start_in_is_refused_for_a_role_whose_mission_needs_two_launchers(
    tmp_path: Path,
) -> None:
    proc = subprocess.run(
        [PY, "-m", "seaservo.cli", "launch", "--role", "topside", "--config",
         str(REPO / "deploy" / "topside.toml"), "--start-in", "5", "--run-dir",
         str(tmp_path / "run")],
        capture_output=True, text=True, cwd=REPO, check=False, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "--start-at" in proc.stderr and "planner and actuator" in proc.stderr


# -- the access control over loopback, refusals ----------------------------------------------


def test_an_acl_subject_that_trusts_an_interface_for_tls_is_refused(tmp_path: Path) -> None:
    from seaservo.launch import check_acl

    for role in ("vehicle", "topside"):
        check_acl(str(REPO / "deploy" / f"{role}-router.json5"))  # the shipped ones pass
    text = (REPO / "deploy" / "vehicle-router.json5").read_text(encoding="utf-8")
    trusting = text.replace(', link_protocols: ["tcp"]', "")
    assert trusting != text
    (tmp_path / "lo.json5").write_text(trusting, encoding="utf-8")
    with pytest.raises(ConfigError, match="bypass the certificate checks"):
        check_acl(str(tmp_path / "lo.json5"))
    tls_too = text.replace('link_protocols: ["tcp"]', 'link_protocols: ["tcp", "tls"]')
    (tmp_path / "tls.json5").write_text(tls_too, encoding="utf-8")
    with pytest.raises(ConfigError, match="bypass the certificate checks"):
        check_acl(str(tmp_path / "tls.json5"))


def _probe(*args: str) -> dict:
    import json

    proc = subprocess.run(
        [PY, str(REPO / "tests" / "deploy_probe.py"), *args],
        capture_output=True, text=True, cwd=REPO, check=False, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


@contextlib.contextmanager
def _launched(role: str, configs: list[Path], run_dir: Path) -> Iterator[subprocess.Popen[str]]:
    """Run ``seaservo launch --role ROLE --config ...`` (stderr piped); kill it at the end
    if it still runs."""
    argv = [PY, "-m", "seaservo.cli", "launch", "--role", role, "--run-dir", str(run_dir)]
    for config in configs:
        argv += ["--config", str(config)]
    proc = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _interrupt(proc: subprocess.Popen[str]) -> tuple[int, str]:
    """Stop the launcher with SIGINT; return its exit code and the rest of its stderr."""
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout=30.0)
    assert proc.stderr is not None
    return code, proc.stderr.read()


def _wait_line(proc: subprocess.Popen[str], needle: str, timeout: float) -> list[str]:
    """Read ``proc``'s stderr until a line holds ``needle``; return the lines read."""
    assert proc.stderr is not None
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"no {needle!r} within {timeout} s:\n{''.join(lines)}")


def test_a_tether_over_loopback_is_judged_by_its_certificate_and_every_refusal_is_reported(
    tmp_path: Path,
) -> None:
    """One machine, distinct ports: the vehicle role's router with its TLS port on 127.0.0.1.
    An unlisted certificate over lo is not trusted as local; the launcher names every
    refusal and counts it in its Health."""
    import json

    from common.bus import Inbox
    from common.keys import health_key, plan_key
    from common.messages import Health, Plan
    from tests._bus_support import first_match

    certs = tmp_path / "certs"
    make_certs(certs, {"vehicle": ["vehicle", "127.0.0.1"], "topside": ["topside", "127.0.0.1"],
                       "laptop": ["laptop", "127.0.0.1"]})  # fmt: skip
    from seaservo.certs import make_ca

    make_ca(tmp_path / "foreign", name="foreign-ca")
    make_certs(tmp_path / "foreign", {"topside": ["topside", "127.0.0.1"]})
    local, tether = free_tcp_ports(2)
    over = write_toml(
        tmp_path / "one-machine.toml",
        {
            "bus": {
                "connect": [f"tcp/127.0.0.1:{local}"],
                "router": {"listen": [f"tcp/127.0.0.1:{local}", f"tls/127.0.0.1:{tether}"]},
            },
            "deploy": {
                "certs_dir": str(certs),
                "status_period_s": 0.0,
                "roles": {"vehicle": ["vision"]},
            },
            "vision": {"source": "sim"},
        },
    )
    run_dir = tmp_path / "run"
    cfg = build_config({"bus": {"mode": "client", "connect": [f"tcp/127.0.0.1:{local}"]}})
    with _launched("vehicle", [REPO / "deploy" / "vehicle.toml", over], run_dir) as proc:
        _wait_line(proc, "up: vision", 30.0)
        with open_session(cfg, "observer", alive=False) as bus:
            plans: Inbox[Plan] = Inbox()
            health: Inbox[Health] = Inbox()
            bus.subscribe(plan_key("rov1"), Plan, plans.put)
            bus.subscribe(health_key("rov1", "router-vehicle"), Health, health.put)
            ep = f"tls/127.0.0.1:{tether}"
            assert not _probe("connect", "--endpoint", ep, "--certs", str(certs))["connected"]
            foreign = _probe("connect", "--endpoint", ep, "--certs", str(tmp_path / "foreign"),
                             "--cert", "topside")  # fmt: skip
            assert not foreign["connected"]
            assert not _probe("connect", "--endpoint", f"tcp/127.0.0.1:{tether}")["connected"]
            rogue = ("rogue", "--endpoint", ep, "--certs", str(certs), "--duration", "1.0")
            assert _probe(*rogue, "--cert", "laptop")["published"] > 3
            assert first_match(plans, lambda p: True, timeout=1.0) is None  # not trusted on lo
            assert _probe(*rogue, "--cert", "topside")["published"] > 3  # the positive control
            assert first_match(plans, lambda p: True, timeout=2.0) is not None
            _probe("put", "--endpoint", ep, "--certs", str(certs), "--cert", "topside",
                   "--key", "seaservo/rov1/actuator/command")  # fmt: skip
            counted = first_match(
                health, lambda h: h.counters.get("acl_denied", 0) >= 3, timeout=5.0
            )
            assert counted is not None
        code, err = _interrupt(proc)
    assert code == 0, err
    for said in (
        "refused a TLS connection: no client certificate",
        "refused a TLS connection: a certificate of another CA",
        "refused a TLS connection: not TLS",
        "certificate 'laptop' from tls/127.0.0.1:",
        "is in no ACL subject",
        "denied Put (ingress) on seaservo/rov1/actuator/command from certificate 'topside'",
        "TLS link up",
    ):
        assert said in err, (said, err)
    c = counted.counters
    assert c["tls_refused.no_certificate"] >= 1 and c["tls_refused.unknown_ca"] >= 1, c
    assert c["tls_refused.not_tls"] >= 1 and c["acl_unlisted"] >= 1, c
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["ended"] == "stopped" and summary["router_counters"]["router-vehicle"]


def test_the_shipped_topside_role_records_into_its_run_directory(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    make_certs(certs, {"topside": ["topside", "127.0.0.1"]})
    local, tether = free_tcp_ports(2)
    over = write_toml(
        tmp_path / "loopback.toml",
        {
            "bus": {
                "connect": [f"tcp/127.0.0.1:{local}"],
                "router": {"listen": [f"tcp/127.0.0.1:{local}", f"tls/127.0.0.1:{tether}"],
                           "connect": []},
            },
            "deploy": {"certs_dir": str(certs), "status_period_s": 1.0},
        },
    )  # fmt: skip
    run_dir = tmp_path / "run"
    with _launched("topside", [REPO / "deploy" / "topside.toml", over], run_dir) as proc:
        _wait_line(proc, "up: planner, recorder", 60.0)
        _wait_line(proc, "waiting for step 0", 10.0)  # the status line before any plan
        code, err = _interrupt(proc)
    assert code == 0, err
    assert (run_dir / "recording.rrd").is_file()
    assert "recorder stopped (SIGINT, exit 0)" in err
    assert (run_dir / "summary.json").is_file()


# -- the mission as a host sees it -------------------------------------------------------------


def test_monitor_reports_the_mission_from_the_actuators_steps_and_ends_at_its_duration() -> None:
    from common.messages import Command, Estimate, Health, Plan, VehicleStatus
    from seaservo.observe import MissionMonitor

    cfg = build_config({"scenario": {"duration_s": 1.5}})  # 10 steps, no shared clock
    mon = MissionMonitor(cfg)
    rec = mon.rec
    assert mon.step() is None and "waiting for step 0" in mon.status_line()
    rec.on_plan(Plan(stamp=1.0, k=40, plan_id=3, k_start=40, dt=0.15,
                     controls=[[0.1, 0.0, 0.0]] * 6, d_i=6, solve_ms=2.0, status="optimal",
                     J=0.4))  # fmt: skip
    for k in range(40, 46):
        rec.on_command(Command(stamp=1.0, k=k, u=0.1, w=0.0, r=0.0, mode="guided",
                               neutral=False, plan_id=3, reason="plan"))  # fmt: skip
    rec.on_estimate(Estimate(stamp=1.0, k=41, ok=True, frame_stamp=1.0,
                             state=[-0.66, 0.0, 0.0, 0.0], covariance=[1e-4] * 4))  # fmt: skip
    rec.on_status(VehicleStatus(stamp=1.0, k=45, armed=True, mode="GUIDED",
                                attitude=[0.0, 0.0, 0.0], depth=3.0, link_ok=True,
                                engaged=True))  # fmt: skip
    rec.on_health(Health(stamp=1.0, k=45, service="planner", state="ok", counters={"solves": 7}))
    line = mon.status_line()
    assert mon.step() == 5  # the first plan command (step 40) is mission step 0
    for part in ("step 5/10", "error 0.060 m (estimate)", "solves 7", "open loop 1 steps left",
                 "vehicle armed GUIDED, engaged, link ok"):  # fmt: skip
        assert part in line, (part, line)
    assert "truth" not in line and not mon.ended()
    for k in range(46, 52):
        rec.on_command(Command(stamp=1.0, k=k, u=0.0, w=0.0, r=0.0, mode="guided",
                               neutral=True, reason="underrun"))  # fmt: skip
    assert mon.ended()
    summary = mon.summary(ended=True)
    assert summary["ended"] == "duration" and summary["first_step"] == 40
    assert summary["ground_truth"] is False and "final_error" not in summary  # no truth
    assert abs(summary["estimate"]["final_error"] - 0.06) < 1e-9
    assert summary["estimate"]["converged"] is True  # 0.06 m <= tolerance 0.10 m
    assert summary["vehicle"]["mode"] == "GUIDED"


def test_truth_goes_on_the_mission_steps_of_its_own_clock_whatever_the_arrival_jitter() -> None:
    from seaservo.observe import _truth_on_mission_steps

    dt, start = 0.15, 100.0
    rng = np.random.default_rng(4)
    # simplant's step 500 closes at mission step 0; each truth arrives 5-350 ms late (the
    # shared machine's load, the tether): binned by arrival, some steps got two, some none
    arrivals = [
        (start + (k + 1) * dt + rng.uniform(0.005, 0.35), 500 + k, [float(k), 0.0, 0.0, 0.0])
        for k in range(200)
    ]
    # then simplant restarts: its steps begin at 0 again, at mission step 210
    arrivals += [
        (start + (210 + j + 1) * dt + rng.uniform(0.005, 0.35), j, [float(210 + j), 0, 0, 0])
        for j in range(30)
    ]
    binned = {math.floor((t - start) / dt) for t, _, _ in arrivals}
    assert len(binned) < 230  # the old way lost steps to jitter (the control)
    truth = _truth_on_mission_steps(arrivals, start, dt)
    assert len(truth) == 230  # every truth on a step of its own
    # placed by its typical arrival (the step after it closed, or the one after that), by
    # one shift per run of simplant's clock: consecutive steps stay consecutive
    shifts = {k - int(state[0]) for k, state in truth.items()}
    assert len(shifts) == 1 and shifts <= {1, 2}, shifts


def test_tether_figures_hold_across_hosts_whose_clocks_differ_by_two_days() -> None:
    from common.messages import Plan, PowerCommand
    from seaservo.observe import ObservedRun, tether_figures

    cfg = build_config({})
    ahead = 172_800.0  # the planner's clock, two days ahead of this host's
    rec = ObservedRun()
    for i in range(5):
        wake = 100.0 + 2.0 * i
        rec.power.append(PowerCommand(stamp=ahead + wake, k=i, target="vision",
                                      state="awake", wake_id=i + 1))  # fmt: skip
        made = wake + 0.020 + 0.001 * i  # wake -> plan on the planner: 20-24 ms
        rec.plans.append(Plan(stamp=ahead + made, k=i, plan_id=i, k_start=i + 1, dt=0.15,
                              controls=[[0.0, 0.0, 0.0]] * 3, d_i=3, solve_ms=1.0,
                              status="optimal", J=1.0))  # fmt: skip
        rec.plan_arrivals.append(made + 0.005 + 0.002 * (i % 2))  # 5 or 7 ms on the tether
    fig = tether_figures(cfg, rec, t0=-1.0)
    trig, transport = fig["trigger_latency_s"], fig["plan_transport_s"]
    assert abs(trig["median"] - 0.022) < 1e-6 and abs(trig["max"] - 0.024) < 1e-6
    # above the fastest plan's 5 ms: 0 or 2 ms, not two days
    assert transport["median"] >= 0.0 and transport["max"] < 0.0021


# -- systemd units ---------------------------------------------------------------------------


def _unit(role: str) -> dict[str, list[str]]:
    entries: dict[str, list[str]] = {}
    for raw in (REPO / "deploy" / "systemd" / f"seaservo-{role}.service").read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            key, _, value = line.partition("=")
            entries.setdefault(key, []).append(value)
    return entries


def test_systemd_units_run_the_documented_launch_as_the_documented_user() -> None:
    import shlex

    from tests._deploy_support import doc_steps, expanded_argv

    steps = doc_steps()
    variables = steps["all:variables"]
    for role, step in (("vehicle", "vehicle:launch-hardware"), ("topside", "topside:launch")):
        unit = _unit(role)
        ((user, *argv),) = expanded_argv(steps[step], variables)
        assert unit["User"] == [user] and unit["Group"] == [user], (role, unit["User"])
        assert shlex.split(unit["ExecStart"][0]) == argv, (role, unit["ExecStart"], argv)
        assert "2" in unit["RestartPreventExitStatus"][0].split()  # a refused config
        assert unit["Restart"] == ["on-failure"] and unit["KillSignal"] == ["SIGINT"]
        run_dir = argv[argv.index("--run-dir") + 1]
        assert unit["StateDirectory"] == [run_dir.removeprefix("/var/lib/")]
        assert unit["WorkingDirectory"] == [run_dir]
        assert f"seaservo-{role}.service" in steps[f"{role}:systemd"]


# -- what the router refused, from Zenoh's log lines -------------------------------------------


def test_router_watch_counts_denied_messages_not_the_judgement_of_a_declared_key() -> None:
    from types import SimpleNamespace

    import zenoh

    from seaservo.router_watch import RouterWatch

    said: list[str] = []
    watch = RouterWatch(said.append)
    acl = "zenoh::net::routing::interceptor::access_control"
    head = f"2026-12-14T23:12:32.852258Z TRACE rx-0 ThreadId(09) {acl}:"
    zid, sub = "c21b8596", "Interface(veth0)+CertCommonName(topside)+Transport(Tls)+c21b8596"
    key = "seaservo/rov1/actuator/command"
    lines = [f"{head} ACL (ingress): caching permissions for `{key}` ..."]
    for action, verdict in (("Query", "un"), ("Put", "un"), ("Delete", "un"),
                            ("Declare/Undeclare Subscriber", "")):  # fmt: skip
        lines.append(f"{head} {zid} on {sub} is {verdict}authorized to {action} (ingress) on {key}")
    shown = [watch.on_line(line) for line in lines]
    assert shown == [False] * len(lines)  # the judgement of a declared key: not shown
    assert watch.counters()["acl_denied"] == 0
    other = sub.replace(zid, "99aa77ee")  # another peer's put, judged per message
    for _ in range(3):
        assert watch.on_line(
            f"{head} 99aa77ee on {other} is unauthorized to Put (ingress) on {key}"
        )
    assert watch.counters()["acl_denied"] == 3 and watch.counters()["acl_denied.put"] == 3
    assert sum("denied Put (ingress) on seaservo/rov1/actuator/command" in s for s in said) == 1
    tls = "2026-12-14T23:12:33Z  WARN acc-0 ThreadId(04) zenoh_link_tls::unicast:"
    watch.on_line(f"{tls} peer sent no certificates. Hint: increase the system open file limit.")
    watch.on_line(
        f"{tls} received fatal alert: UnknownCA. Hint: increase the system open file limit."
    )
    info = f"2026-12-14T23:12:34Z  INFO acc-0 ThreadId(04) rt{{zid=3fa7}}: {acl}:"
    watch.on_line(f"{info} 38585586aa did not match any configured ACL subject. Default permission")
    assert not any("laptop" in s for s in said)  # its link is not known yet
    link = SimpleNamespace(zid="38585586aa", dst="tls/192.168.2.1:52028", auth_identifier="laptop")
    watch.on_link_event(SimpleNamespace(link=link, kind=zenoh.SampleKind.PUT))
    c = watch.counters()
    assert c["tls_refused.no_certificate"] == 1 and c["tls_refused.unknown_ca"] == 1
    assert c["acl_unlisted"] == 1
    assert any("certificate 'laptop' from tls/192.168.2.1:52028" in s for s in said), said
    assert any("no client certificate" in a for a in watch.alarms())
    # a message on a key the peer declared: judged from the cache, named from its link
    cached = f"{head} Using cached result: 38585586aa is unauthorized to Put (ingress) on {key}"
    assert watch.on_line(cached)
    assert not watch.on_line(cached.replace("unauthorized", "authorized"))  # allowed: hidden
    assert watch.counters()["acl_denied.put"] == 4
    assert any(
        f"denied Put (ingress) on {key} from certificate 'laptop' from tls/192.168.2.1" in s
        for s in said
    ), said
