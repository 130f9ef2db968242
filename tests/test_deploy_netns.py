"""Vehicle and topside as two hosts: two network namespaces joined by a veth pair.

The vehicle namespace runs ``seaservo launch --role vehicle`` (simplant as the vehicle's
world, vision, actuator, and its router with mutual TLS on 10.77.0.1), the topside one
``seaservo launch --role topside`` (the planner and its router, which dials the vehicle's
over the veth). The reference mission is flown across them, then again with the link
impaired (20 ms each way through a delaying relay, 5 % loss each way by nftables), and
the routers are probed: no certificate, a foreign CA or clear TCP cannot connect; a valid
but unlisted certificate connects and cannot make the actuator move.

Needs root (``ip netns``); it skips, with the reason, only where a namespace cannot be
made. Namespaces, processes and nft rules are removed also on failure. Slow by nature:
two real-time missions of 45 s each.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from common.clock import now
from common.procs import ProcessGroup, ServiceSpec, write_toml
from seaservo.certs import make_ca, make_certs

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
DURATION = 45.0
STARTUP = 15.0
VEH_ADDR, TOP_ADDR = "10.77.0.1", "10.77.0.2"
TLS_PORT, RELAY_PORT = 7448, 7449


@dataclass(frozen=True)
class Tether:
    """Two namespaces and the veth between them."""

    vehicle: str
    topside: str
    veth_vehicle: str
    veth_topside: str
    certs: Path


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=False)


def _delete_namespace(name: str) -> None:
    """Kill what still runs in ``name`` (our processes only) and delete it."""
    pids = _ip("netns", "pids", name).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    for _ in range(50):
        if _ip("netns", "del", name).returncode == 0 or name not in _ip("netns").stdout:
            return
        time.sleep(0.1)


def _in(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


@pytest.fixture(scope="module")
def tether(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Tether]:
    """Make the two namespaces (skip where that is impossible) and the certificates."""
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    tag = f"{os.getpid() % 100000}"
    t = Tether(f"ssv{tag}v", f"ssv{tag}t", f"ssv{tag}v0", f"ssv{tag}t0", Path())
    made = _ip("netns", "add", t.vehicle)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
    try:
        steps = [
            ("netns", "add", t.topside),
            ("link", "add", t.veth_vehicle, "type", "veth", "peer", "name", t.veth_topside),
            ("link", "set", t.veth_vehicle, "netns", t.vehicle),
            ("link", "set", t.veth_topside, "netns", t.topside),
            ("-n", t.vehicle, "addr", "add", f"{VEH_ADDR}/24", "dev", t.veth_vehicle),
            ("-n", t.topside, "addr", "add", f"{TOP_ADDR}/24", "dev", t.veth_topside),
            ("-n", t.vehicle, "link", "set", "lo", "up"),
            ("-n", t.topside, "link", "set", "lo", "up"),
            ("-n", t.vehicle, "link", "set", t.veth_vehicle, "up"),
            ("-n", t.topside, "link", "set", t.veth_topside, "up"),
        ]
        for step in steps:
            res = _ip(*step)
            assert res.returncode == 0, f"ip {' '.join(step)}: {res.stderr}"
        certs = tmp_path_factory.mktemp("certs")
        make_certs(
            certs,
            {
                "vehicle": ["vehicle", VEH_ADDR, "127.0.0.1"],
                "topside": ["topside", TOP_ADDR, "127.0.0.1"],
                "intruder": ["intruder", TOP_ADDR],
            },
        )
        foreign = certs / "foreign"
        make_ca(foreign, name="foreign-ca")
        make_certs(foreign, {"topside": ["topside", TOP_ADDR]})
        yield Tether(t.vehicle, t.topside, t.veth_vehicle, t.veth_topside, certs)
    finally:
        _delete_namespace(t.vehicle)
        _delete_namespace(t.topside)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _role_config(t: Tether, role: str, out: Path, t0: float, **extra: Any) -> Path:
    """Write the shipped ``deploy/<role>.toml`` with this test's addresses, certificates,
    simulated vehicle and mission clock; return its path."""
    table = tomllib.loads((REPO / "deploy" / f"{role}.toml").read_text(encoding="utf-8"))
    addr = VEH_ADDR if role == "vehicle" else TOP_ADDR
    over: dict[str, Any] = {
        "scenario": {"t0": t0},
        "bus": {"router": {"listen": ["tcp/127.0.0.1:7447", f"tls/{addr}:{TLS_PORT}"]}},
        "deploy": {
            "certs_dir": str(t.certs),
            "router_zenoh_config": str(REPO / "deploy" / f"{role}-router.json5"),
            "start_timeout_s": 20.0,
        },
    }
    if role == "vehicle":
        over["deploy"]["roles"] = {"vehicle": ["simplant", "vision", "actuator"]}
        # simplant streams its camera on the vehicle's loopback, as BlueOS's camera would
        over["vision"] = {"source": "rtp://127.0.0.1:5600"}
        over["simplant"] = {"stream_rtp": ["127.0.0.1:5600"]}
        # the simulated vehicle has no pilot: the actuator arms it (PILOTLESS)
        over["mavlink"] = {"url": "udpin:127.0.0.1:14551", "engage": "auto"}
        over["vehicle"] = {"url": "udpout:127.0.0.1:14551", "fs_pilot_input": 0}
    table = _merge(_merge(table, over), extra)
    out.mkdir(parents=True, exist_ok=True)
    return write_toml(out / f"{role}.toml", table)


def _launch_spec(t: Tether, role: str, cfg: Path, run_dir: Path) -> ServiceSpec:
    ns = t.vehicle if role == "vehicle" else t.topside
    argv = _in(
        ns, PY, "-m", "seaservo.cli", "launch", "--role", role, "--config", str(cfg),
        "--run-dir", str(run_dir),
    )  # fmt: skip
    return ServiceSpec(f"launch-{role}", argv=argv)


def _probe(ns: str, *args: str, timeout: float = 60.0) -> dict[str, Any]:
    proc = subprocess.run(
        _in(ns, PY, str(REPO / "tests" / "deploy_probe.py"), *args),
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def _wait_file(path: Path, timeout: float, group: ProcessGroup) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        for name in group.procs:
            code = group.poll(name)
            assert code is None, f"{name} exited with {code}:\n{group.log_tail(name)}"
        assert time.monotonic() < deadline, f"{path} not written in {timeout} s"
        time.sleep(0.1)


def _impair(t: Tether, loss_pct: int) -> None:
    """Drop ``loss_pct`` % of the packets each way on the vehicle's veth (nftables)."""
    rules = f"""
table inet ssv_impair {{
  chain in {{ type filter hook input priority 0; policy accept;
    iifname "{t.veth_vehicle}" numgen random mod 100 < {loss_pct} drop; }}
  chain out {{ type filter hook output priority 0; policy accept;
    oifname "{t.veth_vehicle}" numgen random mod 100 < {loss_pct} drop; }}
}}
"""
    res = subprocess.run(
        _in(t.vehicle, "nft", "-f", "-"), input=rules, capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, f"nft: {res.stderr}"


def _unimpair(t: Tether) -> None:
    subprocess.run(
        _in(t.vehicle, "nft", "delete", "table", "inet", "ssv_impair"),
        capture_output=True,
        check=False,
    )


def _fly(t: Tether, out: Path, *, impaired: bool) -> dict[str, Any]:
    """Fly the mission across the tether; return the vehicle-side observer's summary with
    the launchers' exit codes and the router probes (taken while both were up)."""
    t0 = now() + STARTUP
    dial = f"tls/{VEH_ADDR}:{RELAY_PORT if impaired else TLS_PORT}"
    veh_cfg = _role_config(t, "vehicle", out, t0)
    top_cfg = _role_config(t, "topside", out, t0, bus={"router": {"connect": [dial]}})
    specs = [
        _launch_spec(t, "vehicle", veh_cfg, out / "run-vehicle"),
        _launch_spec(t, "topside", top_cfg, out / "run-topside"),
    ]
    if impaired:
        relay = _in(
            t.vehicle, PY, str(REPO / "tests" / "tether_relay.py"),
            "--listen", f"{VEH_ADDR}:{RELAY_PORT}", "--to", f"{VEH_ADDR}:{TLS_PORT}",
            "--delay-ms", "20",
        )  # fmt: skip
        specs.insert(0, ServiceSpec("relay", argv=relay))
    summary_path = out / "summary.json"
    observer = _in(
        t.vehicle, PY, "-m", "seaservo.observe", "--config", str(out / "run-vehicle/config.toml"),
        "--duration", str(DURATION), "--out", str(summary_path),
        "--wait-for", "simplant,vision,actuator,planner", "--wait", str(STARTUP - 1.0),
    )  # fmt: skip
    group = ProcessGroup([*specs, ServiceSpec("observer", argv=observer)], log_dir=out / "logs")
    probes: dict[str, Any] = {}
    try:
        if impaired:
            _impair(t, 5)
        for spec in specs:
            group.start_one(spec.name)
        _wait_file(out / "run-vehicle" / "config.toml", 20.0, group)
        group.start_one("observer")
        deadline = time.monotonic() + STARTUP + DURATION + 30.0
        while group.poll("observer") is None:
            for spec in specs:
                code = group.poll(spec.name)
                assert code is None, f"{spec.name} exited with {code}:\n{group.log_tail(spec.name)}"
            assert time.monotonic() < deadline, "observer did not finish"
            time.sleep(0.2)
        assert group.poll("observer") == 0, group.log_tail("observer")
        if not impaired:
            probes = _router_probes(t)
        results = group.stop()
    finally:
        group.stop()
        if impaired:
            _unimpair(t)
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    summary["exit_codes"] = {n: r.returncode for n, r in results.items() if n != "observer"}
    summary["probes"] = probes
    summary["logs"] = {n: group.log_tail(n, 1500) for n in group.procs}
    (out / "result.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _router_probes(t: Tether) -> dict[str, Any]:
    """Try to reach both routers without a valid certificate; return the probe results."""
    certs = str(t.certs)
    out: dict[str, Any] = {}
    for name, addr, ns in (("vehicle", VEH_ADDR, t.topside), ("topside", TOP_ADDR, t.vehicle)):
        tls = f"tls/{addr}:{TLS_PORT}"
        out[f"{name}/no-cert"] = _probe(ns, "connect", "--endpoint", tls, "--certs", certs)
        out[f"{name}/foreign-ca"] = _probe(
            ns, "connect", "--endpoint", tls, "--certs", f"{certs}/foreign", "--cert", "topside"
        )
        out[f"{name}/clear-tcp"] = _probe(ns, "connect", "--endpoint", f"tcp/{addr}:{TLS_PORT}")
        out[f"{name}/clear-tcp-7447"] = _probe(ns, "connect", "--endpoint", f"tcp/{addr}:7447")
        out[f"{name}/valid-cert"] = _probe(
            ns, "connect", "--endpoint", tls, "--certs", certs, "--cert", "intruder"
        )
    return out


@pytest.fixture(scope="module")
def mission(tether: Tether, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The reference mission across the unimpaired tether."""
    return _fly(tether, tmp_path_factory.mktemp("tether"), impaired=False)


@pytest.fixture(scope="module")
def impaired_mission(tether: Tether, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The reference mission across a tether with 20 ms delay and 5 % loss each way."""
    if shutil.which("nft") is None:
        pytest.skip("nft (Debian package nftables) is not installed; .ci/run installs it")
    return _fly(tether, tmp_path_factory.mktemp("impaired"), impaired=True)


def _figures(s: dict[str, Any]) -> str:
    def ms(stats: dict[str, float]) -> str:
        return f"median {1e3 * stats['median']:.0f} / p95 {1e3 * stats['p95']:.0f} ms"

    return (
        f"converged {s['converged']}, final error {s['final_error']:.3f} m, settled"
        f" {s['settled_error']:.3f} m, solves {s['solves']}, trigger latency"
        f" {ms(s['trigger_latency_s'])}, plan transport {ms(s['plan_transport_s'])}, plan"
        f" margin {ms(s['plan_margin_s'])}, plans lost {s['plans_lost']}, late"
        f" {s['plans_late']}, commands {s['command_reasons']}"
    )


def test_mission_across_two_hosts_converges_without_violation(mission: dict[str, Any]) -> None:
    print("tether:", _figures(mission))
    assert mission["converged"], _figures(mission)
    assert mission["max_state_violation"] == 0.0
    assert mission["max_input_violation"] == 0.0
    assert mission["truth_steps"] >= mission["steps"] - 1
    assert mission["plans_lost"] == 0
    assert all(code == 0 for code in mission["exit_codes"].values()), mission["exit_codes"]


def test_routers_refuse_clients_without_a_valid_certificate(mission: dict[str, Any]) -> None:
    probes = mission["probes"]
    for router in ("vehicle", "topside"):
        for kind in ("no-cert", "foreign-ca", "clear-tcp", "clear-tcp-7447"):
            assert not probes[f"{router}/{kind}"]["connected"], (router, kind, probes)
        # the positive control: a certificate of our CA connects (and is then filtered)
        assert probes[f"{router}/valid-cert"]["connected"], probes[f"{router}/valid-cert"]


def test_mission_over_an_impaired_tether_converges_or_stops_safely(
    impaired_mission: dict[str, Any],
) -> None:
    s = impaired_mission
    print("impaired tether (20 ms each way, 5 % loss each way):", _figures(s))
    assert s["max_state_violation"] == 0.0
    assert s["max_input_violation"] == 0.0
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    # converged, or stopped safely: the actuator fell back to neutral (underrun, planner
    # lost) instead of flying stale plans, and no constraint was violated (above)
    assert s["converged"] or s["neutral_commands"] > 0, _figures(s)
    assert s["commands_sent"] >= 0.95 * s["steps"], s["commands_sent"]


def test_valid_but_unlisted_certificate_cannot_move_the_actuator(
    tether: Tether, tmp_path_factory: pytest.TempPathFactory
) -> None:
    out = tmp_path_factory.mktemp("rogue")
    t0 = now() + 6.0
    start = t0 + 1.5  # the first round: the actuator streams from t0
    veh_cfg = _role_config(tether, "vehicle", out, t0)
    spec = _launch_spec(tether, "vehicle", veh_cfg, out / "run-vehicle")
    endpoint = f"tls/{VEH_ADDR}:{TLS_PORT}"
    certs = str(tether.certs)
    with ProcessGroup([spec], log_dir=out / "logs") as group:
        results = {}
        for cert in ("intruder", "topside"):  # the topside run is the positive control
            watcher = subprocess.Popen(
                _in(tether.vehicle, PY, str(REPO / "tests" / "deploy_probe.py"), "watch",
                    "--endpoint", "tcp/127.0.0.1:7447", "--duration", "5"),
                stdout=subprocess.PIPE, text=True, cwd=REPO,
            )  # fmt: skip
            try:
                while now() < start:
                    time.sleep(0.1)
                rogue = _probe(
                    tether.topside, "rogue", "--endpoint", endpoint, "--certs", certs,
                    "--cert", cert, "--t0", str(t0), "--dt", "0.15", "--duration", "3",
                )  # fmt: skip
                stdout, _ = watcher.communicate(timeout=60)
            finally:
                if watcher.poll() is None:
                    watcher.kill()
                    watcher.wait()
            assert group.poll(spec.name) is None, group.log_tail(spec.name)
            results[cert] = (rogue, json.loads(stdout.strip().splitlines()[-1]))
            start = now() + 1.0  # the next round; the mission clock t0 stays
    print("rogue rounds:", results)
    intruder, control = results["intruder"][1], results["topside"][1]
    assert intruder["actuator_alive"] and control["actuator_alive"]
    assert results["intruder"][0]["published"] > 10
    assert intruder["reasons"].get("plan", 0) == 0, intruder
    assert intruder["max_u"] == 0.0, intruder
    assert control["reasons"].get("plan", 0) > 5, control  # the same plans, allowed identity
    assert control["max_u"] > 0.1, control
