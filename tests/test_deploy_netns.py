"""Vehicle and topside as two hosts, installed and flown exactly as docs/deploy.md says.

The document's ``bash deploy:HOST:STEP`` blocks are run as they are (``bash -e``, after
its variables block), with the variables pointed at a temporary directory: the one-machine
recipe makes two network namespaces at the tether's addresses (192.168.2.2 vehicle,
192.168.2.1 topside), the install makes a system user (a unique name) and a venv from
Debian's Python, the trusted machine's steps make the certificates (and add one more
identity), each host's steps configure it and launch its role, the vehicle's with the
documented simulated-vehicle overlay; the topside's status step runs during the mission.
Both launchers must end the mission by themselves and summarise it; the truth must have
converged. Meanwhile the routers are probed: no certificate, a foreign CA or clear TCP
cannot connect; every refusal is reported and counted. Then, with the test's own
configs on the same hosts: a valid but unlisted certificate cannot make the actuator
move, and the mission is flown again over an impaired link (20 ms each way through a
delaying relay, 5 % loss each way by nftables).

Needs root (``ip netns``, ``useradd``); it skips, with the reason, only where a namespace
cannot be made. The service user, the namespaces, every process, the nft rules and the
temporary directory are removed also when a test fails. Slow by nature: an install and two
real-time missions (60 s and 45 s).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pwd
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from common.clock import now
from common.config import default_config
from seaservo.certs import make_ca, make_certs
from seaservo.procs import ProcessGroup, ServiceSpec, write_toml
from tests._deploy_support import doc_steps

REPO = Path(__file__).resolve().parent.parent
CLOCKSHIFT = REPO / "tests" / "clockshift"
PY = sys.executable
VEH_ADDR, TOP_ADDR = "192.168.2.2", "192.168.2.1"
TLS_PORT, RELAY_PORT = 7448, 7449
#: What the test does with each step of docs/deploy.md: run it, or check it (systemd).
RUN_STEPS = {
    "all:variables", "all:install", "trusted:certificates", "trusted:add-identity",
    "vehicle:configure", "topside:configure", "vehicle:launch-sim", "topside:launch",
    "topside:status", "machine:namespaces", "machine:namespaces-remove",
}  # fmt: skip
CHECKED_STEPS = {"vehicle:launch-hardware", "vehicle:systemd", "topside:systemd"}
#: The documented mission (scenario.duration_s of common/default.toml) and its start-up.
DOC_MISSION_S = 60.0
IMPAIRED_S = 45.0
STARTUP = 15.0
#: The tether drop: a mission of TETHER_S s, the veth down for DROP_S s from about DROP_STEP;
#: KILL_AFTER_S after it is back the topside's planner is SIGKILLed (its launcher restarts it)
TETHER_S = 60.0
DROP_S = 10.0
DROP_STEP = 100
KILL_AFTER_S = 6.0
#: The topside's clocks in that mission: two days more uptime, its wall clock 0.8 s behind
TOPSIDE_CLOCK = "mono=172800,wall=-0.8"


@dataclass
class Hosts:
    """The two namespaces, the install and the certificates made by the document's steps."""

    root: Path
    env: dict[str, str]  # the variables common to every host
    steps: dict[str, str]
    user: str
    vehicle: str  # namespace names
    topside: str
    veth_vehicle: str
    certs: Path  # the trusted machine's directory: ca, vehicle, topside, laptop
    foreign: Path  # another CA's topside certificate
    digests: dict[str, dict[str, str]] = field(default_factory=dict)

    def host_env(self, host: str) -> dict[str, str]:
        """Return the variables of ``host`` ("vehicle", "topside", "trusted")."""
        env = dict(self.env)
        if host in ("vehicle", "topside"):
            env["SEASERVO_ETC"] = str(self.root / host / "etc")
            env["SEASERVO_VAR"] = str(self.root / host / "var")
        return env

    def ns(self, host: str) -> str | None:
        return {"vehicle": self.vehicle, "topside": self.topside}.get(host)

    def step_argv(self, step: str, host: str, *, strict: bool = True) -> list[str]:
        """Return the command line that runs the document's ``step`` on ``host``: ``bash -e``
        (``strict``) after the variables block, with only the host's variables in its
        environment (a fresh root shell), inside the host's namespace."""
        script = self.steps["all:variables"] + self.steps[step]
        env = [f"{k}={v}" for k, v in self.host_env(host).items()]
        argv = ["env", "-i", *env, "bash", *(["-e"] if strict else []), "-c", script]
        ns = self.ns(host)
        return ["ip", "netns", "exec", ns, *argv] if ns else argv

    def run_step(self, step: str, host: str, timeout: float = 300.0) -> str:
        """Run the document's ``step`` on ``host``; return its output (assert exit 0)."""
        proc = subprocess.run(
            self.step_argv(step, host),
            cwd=self.root,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        assert proc.returncode == 0, f"{step} on {host}: exit {proc.returncode}\n{proc.stderr}"
        return proc.stdout + proc.stderr


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=False)


def _in(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _kill_namespace(name: str) -> None:
    """Kill what still runs in ``name`` (this test's processes only) and delete it."""
    for pid in _ip("netns", "pids", name).stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    for _ in range(50):
        if name not in _ip("netns").stdout or _ip("netns", "del", name).returncode == 0:
            return
        time.sleep(0.1)


def _kill_user(user: str) -> None:
    """Kill the processes of ``user`` (this test's own service user) by their ids."""
    import psutil

    for proc in psutil.process_iter(["username"]):
        if proc.info.get("username") == user:
            with contextlib.suppress(psutil.Error):
                proc.kill()


def _service_python() -> str:
    """Return the interpreter docs/deploy.md requires for the service user (Debian's
    python3 >= 3.11 with venv), failing with the document's words if there is none."""
    exe = "/usr/bin/python3"
    ok = Path(exe).is_file() and subprocess.run(
        [exe, "-c", "import sys, venv, ensurepip; assert sys.version_info >= (3, 11)"],
        capture_output=True,
        check=False,
    )
    if not ok or ok.returncode != 0:
        pytest.fail(
            "docs/deploy.md requires a Python >= 3.11 with venv that the service user can"
            " execute (Debian: apt-get install python3 python3-venv; .ci/run installs it)"
        )
    return exe


def _copy_tree(dest: Path) -> None:
    """Copy the working tree's files (tracked and untracked, not ignored) to ``dest``: the
    checkout a user would have."""
    names = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for raw in names:
        if not raw:
            continue
        src = REPO / raw.decode()
        if src.is_file():
            target = dest / raw.decode()
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)


@pytest.fixture(scope="module")
def hosts() -> Iterator[Hosts]:
    """The document's one-machine recipe, install and certificates (see the module
    docstring); everything is removed afterwards, also on failure."""
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("needs root (network namespaces, a system user)")
    steps = doc_steps()
    unknown = set(steps) - RUN_STEPS - CHECKED_STEPS
    assert not unknown, f"docs/deploy.md has steps this test neither runs nor checks: {unknown}"
    missing = (RUN_STEPS | CHECKED_STEPS) - set(steps)
    assert not missing, f"docs/deploy.md lost the steps {missing}"
    tag = f"{os.getpid() % 100000}"
    user = f"ssvdeploy{tag}"
    with contextlib.suppress(KeyError):
        pwd.getpwnam(user)
        pytest.fail(f"a user {user} exists already: not this test's to use or remove")
    root = Path(tempfile.mkdtemp(prefix="ssvdeploy-", dir="/tmp"))
    root.chmod(0o755)  # the service user must reach the venv and its run directory
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/root",
        "LANG": "C.UTF-8",
        "SEASERVO_USER": user,
        "SEASERVO_PYTHON": "",
        "SEASERVO_SRC": str(root / "src"),
        "SEASERVO_OPT": str(root / "opt"),
        "SEASERVO_CERTS": str(root / "trusted-ca"),
        "SEASERVO_CERTS_IN": str(root / "trusted-ca"),  # "copied" = the same directory
        "SEASERVO_NS_VEHICLE": f"ssv{tag}v",
        "SEASERVO_NS_TOPSIDE": f"ssv{tag}t",
        "SEASERVO_VETH": f"ssv{tag}",
    }
    h = Hosts(
        root, env, steps, user, f"ssv{tag}v", f"ssv{tag}t", f"ssv{tag}-v",
        root / "trusted-ca", root / "foreign",
    )  # fmt: skip
    made = subprocess.run(
        h.step_argv("machine:namespaces", "machine"),
        cwd=root, capture_output=True, text=True, check=False,
    )  # fmt: skip
    try:
        if made.returncode != 0:
            if "Operation not permitted" in made.stderr or "Permission denied" in made.stderr:
                pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
            raise AssertionError(f"machine:namespaces failed:\n{made.stderr}")
        env["SEASERVO_PYTHON"] = _service_python()
        _copy_tree(root / "src")
        t = time.monotonic()
        h.run_step("all:install", "machine", timeout=900.0)
        print(f"install: {time.monotonic() - t:.0f} s")
        assert pwd.getpwnam(user).pw_shell == "/usr/sbin/nologin"
        h.run_step("trusted:certificates", "trusted")
        first = {p.name: _digest(p) for p in sorted(h.certs.glob("*.*")) if p.suffix != ".srl"}
        added = h.run_step("trusted:add-identity", "trusted")
        after = {p.name: _digest(p) for p in sorted(h.certs.glob("*.*")) if p.suffix != ".srl"}
        h.digests = {"before": first, "after": after, "output": {"add-identity": added}}
        make_ca(h.foreign, name="foreign-ca")
        make_certs(h.foreign, {"topside": ["topside", TOP_ADDR]})
        yield h
    finally:
        subprocess.run(  # the document's own clean-up first, then ours where it fell short
            h.step_argv("machine:namespaces-remove", "machine", strict=False),
            cwd=root, capture_output=True, check=False, timeout=60,
        )  # fmt: skip
        _kill_namespace(h.vehicle)
        _kill_namespace(h.topside)
        with contextlib.suppress(KeyError):
            pwd.getpwnam(user)
            _kill_user(user)
            subprocess.run(["userdel", user], capture_output=True, check=False)
            subprocess.run(["groupdel", user], capture_output=True, check=False)
        shutil.rmtree(root, ignore_errors=True)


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


def _router_probes(h: Hosts) -> dict[str, Any]:
    """Try to reach both routers without a valid certificate, and with valid ones on keys
    they may not use; return the probe results."""
    certs = str(h.certs)
    out: dict[str, Any] = {}
    for name, addr, ns in (("vehicle", VEH_ADDR, h.topside), ("topside", TOP_ADDR, h.vehicle)):
        tls = f"tls/{addr}:{TLS_PORT}"
        out[f"{name}/no-cert"] = _probe(ns, "connect", "--endpoint", tls, "--certs", certs)
        out[f"{name}/foreign-ca"] = _probe(
            ns, "connect", "--endpoint", tls, "--certs", str(h.foreign), "--cert", "topside"
        )
        out[f"{name}/clear-tcp"] = _probe(ns, "connect", "--endpoint", f"tcp/{addr}:{TLS_PORT}")
        out[f"{name}/clear-tcp-7447"] = _probe(ns, "connect", "--endpoint", f"tcp/{addr}:7447")
        out[f"{name}/valid-cert"] = _probe(
            ns, "connect", "--endpoint", tls, "--certs", certs, "--cert", "laptop"
        )
    out["vehicle/denied-key"] = _probe(
        h.topside, "put", "--endpoint", f"tls/{VEH_ADDR}:{TLS_PORT}", "--certs", certs,
        "--cert", "topside", "--key", "seaservo/rov1/actuator/command",
    )  # fmt: skip
    return out


def _watcher(ns: str, duration: float, record: Path | None = None) -> subprocess.Popen[str]:
    """Start the probe that records the actuator's commands (and plans) on the loopback of
    ``ns`` for ``duration`` s (see tests/deploy_probe.py ``watch``)."""
    argv = [PY, str(REPO / "tests" / "deploy_probe.py"), "watch", "--endpoint",
            "tcp/127.0.0.1:7447", "--duration", str(duration)]  # fmt: skip
    if record is not None:
        argv += ["--record", str(record)]
    return subprocess.Popen(_in(ns, *argv), stdout=subprocess.PIPE, text=True, cwd=REPO)


def _watched(watcher: subprocess.Popen[str], timeout: float = 90.0) -> dict[str, Any]:
    """Return the watcher's result (killing it if it overran ``timeout``)."""
    try:
        stdout, _ = watcher.communicate(timeout=timeout)
    finally:
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
    return dict(json.loads(stdout.strip().splitlines()[-1]))


def _intruders(h: Hosts) -> dict[str, Any]:
    """Intruders on the tether during the mission: no certificate, another CA's, and our
    CA's unlisted ``laptop``, each at both routers, trying to publish plans and commands
    and to read the frames; a listed ``topside`` certificate only listening (the positive
    control: it is given the frames). Watchers on both hosts' loopbacks record whether any
    of it arrived. Returns every probe's result and the watchers'."""
    certs, foreign = str(h.certs), str(h.foreign)
    watchers = {"vehicle": _watcher(h.vehicle, 25.0), "topside": _watcher(h.topside, 25.0)}
    out: dict[str, Any] = {}
    try:
        for name, addr, ns in (("vehicle", VEH_ADDR, h.topside), ("topside", TOP_ADDR, h.vehicle)):
            tls = ["--endpoint", f"tls/{addr}:{TLS_PORT}"]
            for kind, who in (("no-cert", ["--certs", certs]),
                              ("foreign-ca", ["--certs", foreign, "--cert", "topside"]),
                              ("unlisted", ["--certs", certs, "--cert", "laptop"])):  # fmt: skip
                out[f"{name}/{kind}"] = _probe(ns, "intrude", *tls, *who, "--duration", "3")
        out["vehicle/listed-listening"] = _probe(
            h.topside, "intrude", "--endpoint", f"tls/{VEH_ADDR}:{TLS_PORT}", "--certs", certs,
            "--cert", "topside", "--duration", "3", "--listen-only",
        )  # fmt: skip
    finally:
        out["watchers"] = {host: _watched(w) for host, w in watchers.items()}
    return out


def _wait_for(path: Path, needle: str, timeout: float, group: ProcessGroup) -> str:
    """Wait until ``path`` (a log) holds ``needle``; fail if a process of ``group`` ends."""
    deadline = time.monotonic() + timeout
    while True:
        text = path.read_text(errors="replace") if path.exists() else ""
        if needle in text:
            return text
        for name in group.procs:
            code = group.poll(name)
            assert code is None, f"{name} exited with {code}:\n{group.log_tail(name, 3000)}"
        assert time.monotonic() < deadline, f"no {needle!r} in {path} in {timeout} s:\n{text}"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def documented(hosts: Hosts) -> dict[str, Any]:
    """The document's steps on each host, its two launch blocks flown together."""
    h = hosts
    for host in ("vehicle", "topside"):
        h.run_step(f"{host}:configure", host)
    out: dict[str, Any] = {"refused": _refused_unreadable_key(h)}
    logs = h.root / "launch-logs"
    specs = [
        ServiceSpec(f"launch-{host}", argv=h.step_argv(step, host))
        for host, step in (("vehicle", "vehicle:launch-sim"), ("topside", "topside:launch"))
    ]
    group = ProcessGroup(specs, log_dir=logs, cwd=h.root)
    try:
        t_start = time.monotonic()
        for spec in specs:
            group.start_one(spec.name)
        for host, up in (("vehicle", "up: simplant, vision, actuator"),
                         ("topside", "up: planner, recorder")):  # fmt: skip
            _wait_for(logs / f"launch-{host}.log", up, 90.0, group)
        _wait_for(logs / "launch-topside.log", "seaservo launch: step ", 60.0, group)
        out["status"] = h.run_step("topside:status", "topside", timeout=60.0)
        out["probes"] = _router_probes(h)
        out["intruders"] = _intruders(h)
        deadline = t_start + STARTUP + DOC_MISSION_S + 90.0
        while any(group.poll(s.name) is None for s in specs):
            assert time.monotonic() < deadline, "the launchers did not end the mission"
            time.sleep(0.5)
        out["elapsed_s"] = time.monotonic() - t_start
        out["exit_codes"] = {s.name: group.poll(s.name) for s in specs}
    finally:
        results = group.stop()
    out["exit_codes"] = {n: r.returncode for n, r in results.items()}
    out["logs"] = {s.name: (logs / f"{s.name}.log").read_text(errors="replace") for s in specs}
    for host in ("vehicle", "topside"):
        var = h.root / host / "var" / host
        out[f"summary-{host}"] = json.loads((var / "summary.json").read_text())
        out[f"files-{host}"] = sorted(p.name for p in var.iterdir())
        out[f"owner-{host}"] = pwd.getpwuid(var.stat().st_uid).pw_name
    key = h.root / "vehicle" / "etc" / "certs" / "vehicle.key"
    out["key_mode"] = stat.S_IMODE(key.stat().st_mode)
    service_logs = h.root / "vehicle" / "var" / "vehicle" / "logs"
    out["actuator_clock"] = [
        ln for ln in (service_logs / "actuator.log").read_text().splitlines() if "t0 taken" in ln
    ]
    out["zenoh_lines"] = {
        n: sum(" zenoh" in ln and "Z " in ln[:40] for ln in text.splitlines())
        for n, text in out["logs"].items()
    }
    (h.root / "documented.json").write_text(json.dumps(out, indent=2, default=str))
    return out


def _refused_unreadable_key(h: Hosts) -> dict[str, Any]:
    """Run the vehicle's documented launch with its key unreadable by the service user
    (mode 0600, root's): the launcher must refuse the config (exit 2, the file named)
    before anything opens, which the systemd unit then does not restart. Returns its exit
    code and output; the key's mode is put back."""
    key = h.root / "vehicle" / "etc" / "certs" / "vehicle.key"
    mode = stat.S_IMODE(key.stat().st_mode)
    key.chmod(0o600)
    try:
        proc = subprocess.run(
            h.step_argv("vehicle:launch-sim", "vehicle"),
            cwd=h.root, capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
    finally:
        key.chmod(mode)
    return {"code": proc.returncode, "stderr": proc.stderr}


def _figures(s: dict[str, Any]) -> str:
    def ms(stats: dict[str, float]) -> str:
        med, p95 = stats.get("median"), stats.get("p95")
        if med is None or p95 is None:
            return "n/a"
        return f"median {1e3 * med:.0f} / p95 {1e3 * p95:.0f} ms"

    return (
        f"converged {s['converged']}, final error {s['final_error']:.3f} m, settled"
        f" {s['settled_error']:.3f} m, solves {s['solves']}, trigger latency"
        f" {ms(s['trigger_latency_s'])}, plan transport {ms(s['plan_transport_s'])}, plan"
        f" margin {ms(s['plan_margin_s'])}, plans lost {s['plans_lost']}, late"
        f" {s['plans_late']}, commands {s['command_reasons']}"
    )


def test_the_documented_deployment_flies_the_mission_and_ends_it_with_a_summary(
    documented: dict[str, Any],
) -> None:
    veh, top = documented["summary-vehicle"], documented["summary-topside"]
    print("documented deployment, vehicle's view:", _figures(veh))
    print("topside's view:", _figures(top), f"; {documented['elapsed_s']:.0f} s in all")
    assert documented["exit_codes"] == {"launch-vehicle": 0, "launch-topside": 0}
    for s in (veh, top):
        assert s["ended"] == "duration" and s["ground_truth"], s["ended"]
        assert s["converged"], _figures(s)
        assert s["estimate"]["converged"], s["estimate"]
        assert s["max_state_violation"] == 0.0 and s["max_input_violation"] == 0.0
        assert s["truth_steps"] >= s["steps"] - 1
    assert veh["plans_lost"] == 0
    print("actuator's clock:", documented["actuator_clock"], "; Zenoh log lines in each"
          " launcher's output:", documented["zenoh_lines"])  # fmt: skip
    for name in ("launch-vehicle", "launch-topside"):
        assert "mission over:" in documented["logs"][name], documented["logs"][name][-3000:]
        assert "router: TLS link up" in documented["logs"][name]


def test_a_key_the_service_user_cannot_read_is_a_refused_config(
    documented: dict[str, Any],
) -> None:
    refused = documented["refused"]
    assert refused["code"] == 2, refused
    assert "vehicle.key" in refused["stderr"] and "Permission denied" in refused["stderr"]


def test_each_host_runs_as_the_documented_user_with_the_documented_files(
    hosts: Hosts, documented: dict[str, Any]
) -> None:
    assert documented["owner-vehicle"] == documented["owner-topside"] == hosts.user
    assert documented["key_mode"] == 0o640
    assert {"config.toml", "logs", "summary.json"} <= set(documented["files-vehicle"])
    assert {"config.toml", "logs", "summary.json", "recording.rrd"} <= set(
        documented["files-topside"]
    )


def test_the_status_step_shows_the_mission_as_it_flies(documented: dict[str, Any]) -> None:
    line = documented["status"].strip().splitlines()[-1]
    print("seaservo status:", line)
    for part in ("step ", "error ", "(estimate)", "(truth)", "solves ", "vehicle armed"):
        assert part in line, (part, line)
    assert "seaservo launch: step " in documented["logs"]["launch-topside"]  # periodic line


def test_adding_an_identity_leaves_the_ca_and_the_hosts_certificates_untouched(
    hosts: Hosts,
) -> None:
    before, after = hosts.digests["before"], hosts.digests["after"]
    assert set(after) - set(before) == {"laptop.pem", "laptop.key"}
    assert {k: after[k] for k in before} == before


def test_routers_refuse_clients_without_a_valid_certificate_and_say_so(
    documented: dict[str, Any],
) -> None:
    probes = documented["probes"]
    for router in ("vehicle", "topside"):
        for kind in ("no-cert", "foreign-ca", "clear-tcp", "clear-tcp-7447"):
            assert not probes[f"{router}/{kind}"]["connected"], (router, kind, probes)
        # the positive control: a certificate of our CA connects (and is then filtered)
        assert probes[f"{router}/valid-cert"]["connected"], probes[f"{router}/valid-cert"]
    log = documented["logs"]["launch-vehicle"]
    for said in (
        "refused a TLS connection: no client certificate",
        "refused a TLS connection: a certificate of another CA",
        "refused a TLS connection: not TLS",
        "certificate 'laptop' from tls/192.168.2.1:",
        "denied Put (ingress) on seaservo/rov1/actuator/command from certificate 'topside'",
    ):
        assert said in log, (said, log[-4000:])
    counters = documented["summary-topside"]["router_counters"]["router-vehicle"]
    print("the vehicle router's refusals, as the topside saw them:", counters)
    assert counters["tls_refused.no_certificate"] >= 1 and counters["tls_refused.unknown_ca"] >= 1
    assert counters["tls_refused.not_tls"] >= 1 and counters["acl_unlisted"] >= 1
    assert counters["acl_denied.put"] == documented["probes"]["vehicle/denied-key"]["put"]
    # the mission's own traffic is never denied: no put on the topside router is (the
    # intruders' declarations there are: tests below)
    topside_router = documented["summary-vehicle"]["router_counters"]["router-topside"]
    assert topside_router.get("acl_denied.put", 0) == 0, topside_router


def test_intruders_on_the_tether_have_no_effect_and_each_refusal_is_logged(
    documented: dict[str, Any],
) -> None:
    got = documented["intruders"]
    for key, r in got.items():
        if key != "watchers":
            print(f"intruder {key}: {r}")
    print("watchers:", {h: {k: v for k, v in w.items() if k != "actuator_health"}
                        for h, w in got["watchers"].items()})  # fmt: skip
    for router in ("vehicle", "topside"):
        for kind in ("no-cert", "foreign-ca"):  # refused when it opens: it cannot send
            r = got[f"{router}/{kind}"]
            assert not r["connected"] and r["frames"] == r["samples"] == 0, (router, kind, r)
        r = got[f"{router}/unlisted"]  # connects, publishes, but nothing passes either way
        assert r["connected"] and r["plans"] > 10 and r["commands"] > 10, r
        assert r["frames"] == 0 and r["samples"] == 0, r
    control = got["vehicle/listed-listening"]
    assert control["connected"] and control["frames"] > 0 and control["samples"] > 0, control
    for host, w in got["watchers"].items():
        assert w["actuator_alive"] and w["foreign"] == 0, (host, w)
        assert w["reasons"].get("plan", 0) > 0, (host, w)  # the mission flew meanwhile
    for name in ("launch-vehicle", "launch-topside"):  # each refusal is in the logs
        log = documented["logs"][name]
        for said in ("refused a TLS connection: no client certificate",
                     "refused a TLS connection: a certificate of another CA",
                     "certificate 'laptop' from tls/"):  # fmt: skip
            assert said in log, (name, said)
    veh, top = documented["summary-vehicle"], documented["summary-topside"]
    for router, c in (("router-vehicle", top["router_counters"]["router-vehicle"]),
                      ("router-topside", veh["router_counters"]["router-topside"])):  # fmt: skip
        print(f"{router}: refusals counted {c}")
        assert c["tls_refused.no_certificate"] >= 2 and c["tls_refused.unknown_ca"] >= 2, c
        assert c["acl_unlisted"] >= 2, c  # the connect probe's laptop and the intruder's
        # the unlisted intruder's subscriptions and liveliness token, each judged and denied
        assert c.get("acl_denied.declare", 0) >= 1 and c.get("acl_denied.liveliness", 0) >= 1, c


# -- the same hosts with the test's own configs: a rogue certificate, an impaired link -------


def _role_config(h: Hosts, role: str, out: Path, t0: float, **extra: Any) -> list[Path]:
    """Return the config files of ``role``: the shipped role config (and the simulated-
    vehicle overlay on the vehicle), then this test's overlay: the trusted machine's
    certificates, the mission clock and ``extra``."""
    out.mkdir(parents=True, exist_ok=True)
    over: dict[str, Any] = {
        "scenario": {"t0": t0},
        "deploy": {"certs_dir": str(h.certs), "start_timeout_s": 20.0},
    }
    for key, value in extra.items():
        over[key] = {**over.get(key, {}), **value}
    files = [REPO / "deploy" / f"{role}.toml"]
    if role == "vehicle":
        files.append(REPO / "deploy" / "sim-vehicle.toml")
    return [*files, write_toml(out / f"{role}-test.toml", over)]


def _launch_spec(
    h: Hosts, role: str, files: list[Path], run_dir: Path, clock: str = ""
) -> ServiceSpec:
    """Return the launcher of ``role`` with ``files``; ``clock``: the host's clocks as
    tests/clockshift reads them (``SEASERVO_TEST_CLOCK``), for it and its services."""
    argv = [PY, "-m", "seaservo.cli", "launch", "--role", role, "--run-dir", str(run_dir)]
    for f in files:
        argv += ["--config", str(f)]
    ns = h.vehicle if role == "vehicle" else h.topside
    env = {"PYTHONPATH": str(CLOCKSHIFT), "SEASERVO_TEST_CLOCK": clock} if clock else {}
    return ServiceSpec(f"launch-{role}", argv=_in(ns, *argv), env=env)


def _impair(h: Hosts, loss_pct: int) -> None:
    """Drop ``loss_pct`` % of the packets each way on the vehicle's veth (nftables)."""
    rules = f"""
table inet ssv_impair {{
  chain in {{ type filter hook input priority 0; policy accept;
    iifname "{h.veth_vehicle}" numgen random mod 100 < {loss_pct} drop; }}
  chain out {{ type filter hook output priority 0; policy accept;
    oifname "{h.veth_vehicle}" numgen random mod 100 < {loss_pct} drop; }}
}}
"""
    res = subprocess.run(
        _in(h.vehicle, "nft", "-f", "-"), input=rules, capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, f"nft: {res.stderr}"


def _unimpair(h: Hosts) -> None:
    subprocess.run(
        _in(h.vehicle, "nft", "delete", "table", "inet", "ssv_impair"),
        capture_output=True,
        check=False,
    )


@pytest.fixture(scope="module")
def impaired_mission(
    hosts: Hosts, documented: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """The reference mission across a tether with 20 ms delay and 5 % loss each way (after
    the documented one: the two must not share the hosts' ports)."""
    if shutil.which("nft") is None:
        pytest.skip("nft (Debian package nftables) is not installed; .ci/run installs it")
    h = hosts
    out = tmp_path_factory.mktemp("impaired")
    t0 = now() + STARTUP
    scenario = {"duration_s": IMPAIRED_S}
    veh = _role_config(h, "vehicle", out, t0, scenario=scenario)
    top = _role_config(
        h, "topside", out, t0, scenario=scenario,
        bus={"router": {"connect": [f"tls/{VEH_ADDR}:{RELAY_PORT}"]}},
        deploy={"roles": {"topside": ["planner"]}},
    )  # fmt: skip
    relay = _in(
        h.vehicle, PY, str(REPO / "tests" / "tether_relay.py"),
        "--listen", f"{VEH_ADDR}:{RELAY_PORT}", "--to", f"{VEH_ADDR}:{TLS_PORT}",
        "--delay-ms", "20",
    )  # fmt: skip
    specs = [
        ServiceSpec("relay", argv=relay),
        _launch_spec(h, "vehicle", veh, out / "run-vehicle"),
        _launch_spec(h, "topside", top, out / "run-topside"),
    ]
    group = ProcessGroup(specs, log_dir=out / "logs")
    try:
        _impair(h, 5)
        for spec in specs:
            group.start_one(spec.name)
        deadline = time.monotonic() + STARTUP + IMPAIRED_S + 60.0
        while any(group.poll(n) is None for n in ("launch-vehicle", "launch-topside")):
            for name in ("relay", "launch-vehicle", "launch-topside"):
                code = group.poll(name)
                assert code in (None, 0), f"{name} exited with {code}:\n{group.log_tail(name)}"
            assert time.monotonic() < deadline, "the launchers did not end the mission"
            time.sleep(0.5)
        results = group.stop()
    finally:
        group.stop()
        _unimpair(h)
    summary = json.loads((out / "run-vehicle" / "summary.json").read_text(encoding="utf-8"))
    summary["exit_codes"] = {n: r.returncode for n, r in results.items() if n != "relay"}
    (out / "result.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def test_mission_over_an_impaired_tether_converges_or_stops_safely(
    impaired_mission: dict[str, Any],
) -> None:
    s = impaired_mission
    print("impaired tether (20 ms each way, 5 % loss each way):", _figures(s))
    assert s["max_state_violation"] == 0.0
    assert s["max_input_violation"] == 0.0
    assert s["ended"] == "duration"
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    # converged, or stopped safely: the actuator fell back to neutral (underrun, planner
    # lost) instead of flying stale plans, and no constraint was violated (above)
    assert s["converged"] or s["neutral_commands"] > 0, _figures(s)
    assert s["commands_sent"] >= 0.95 * s["steps"], s["commands_sent"]


def _wait_step(log: Path, step: int, timeout: float, group: ProcessGroup) -> None:
    """Wait until the launcher's status line in ``log`` shows the mission at ``step`` or
    later; fail if a launcher ends or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while True:
        text = log.read_text(errors="replace") if log.exists() else ""
        steps = [int(m) for m in re.findall(r"seaservo launch: step (\d+)/", text)]
        if steps and steps[-1] >= step:
            return
        for name in group.procs:
            code = group.poll(name)
            assert code is None, f"{name} exited with {code}:\n{group.log_tail(name, 3000)}"
        assert time.monotonic() < deadline, f"the mission did not reach step {step}:\n{text}"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def tether_drop(
    hosts: Hosts, documented: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """The shipped role configs (t0 < 0) on hosts whose clocks differ (the topside's
    monotonic clock two days ahead, its wall clock 0.8 s behind; the vehicle's wall clock
    stepped 30 s forward mid-mission), the tether (the vehicle's veth) down for 10 s from
    about step 100, and back; 6 s later the topside's planner SIGKILLed, which its launcher
    restarts. A watcher on the vehicle's loopback records every command and plan arrival
    (the true clock: namespaces share the kernel's)."""
    h = hosts
    out = tmp_path_factory.mktemp("tether")
    scenario = {"duration_s": TETHER_S}
    veh = _role_config(h, "vehicle", out, -1.0, scenario=scenario)
    top = _role_config(h, "topside", out, -1.0, scenario=scenario,
                       deploy={"roles": {"topside": ["planner"]}})  # fmt: skip
    step_at = time.time() + STARTUP + TETHER_S / 2 + DROP_S
    specs = [
        _launch_spec(h, "vehicle", veh, out / "run-vehicle", clock=f"wall_step=30@{step_at}"),
        _launch_spec(h, "topside", top, out / "run-topside", clock=TOPSIDE_CLOCK),
    ]
    group = ProcessGroup(specs, log_dir=out / "logs")
    record = out / "watch.json"
    res: dict[str, Any] = {}
    try:
        for spec in specs:
            group.start_one(spec.name)
        watcher = _watcher(h.vehicle, TETHER_S + DROP_S + 15.0, record)
        try:
            _wait_step(out / "logs" / "launch-vehicle.log", DROP_STEP, 90.0, group)
            down = _ip("-n", h.vehicle, "link", "set", h.veth_vehicle, "down")
            res["t_down"] = now()
            assert down.returncode == 0, down.stderr
            time.sleep(DROP_S)
            up = _ip("-n", h.vehicle, "link", "set", h.veth_vehicle, "up")
            res["t_up"] = now()
            assert up.returncode == 0, up.stderr
            time.sleep(KILL_AFTER_S)
            res["killed_pid"] = _kill_service(h.topside, "planner")
            res["t_kill"] = now()
            deadline = time.monotonic() + TETHER_S + 90.0
            while any(group.poll(sp.name) is None for sp in specs):
                assert time.monotonic() < deadline, "the launchers did not end the mission"
                time.sleep(0.5)
        finally:
            res["watcher"] = _watched(watcher, timeout=TETHER_S + 60.0)
        results = group.stop()
    finally:
        group.stop()
        _ip("-n", h.vehicle, "link", "set", h.veth_vehicle, "up")
    res["exit_codes"] = {n: r.returncode for n, r in results.items()}
    res["record"] = json.loads(record.read_text())
    for role in ("vehicle", "topside"):
        res[f"summary-{role}"] = json.loads((out / f"run-{role}" / "summary.json").read_text())
        res[f"log-{role}"] = (out / "logs" / f"launch-{role}.log").read_text(errors="replace")
    planner_log = out / "run-topside" / "logs" / "planner.log"
    res["log-planner"] = planner_log.read_text(errors="replace")
    (out / "result.json").write_text(json.dumps(res, indent=1, default=str))
    return res


def _kill_service(ns: str, service: str) -> int:
    """SIGKILL the process of ``service`` (``python -m services.<service>``) in namespace
    ``ns``, this test's own; return its pid."""
    import psutil

    for pid in _ip("netns", "pids", ns).stdout.split():
        with contextlib.suppress(psutil.Error):
            if f"services.{service}" in psutil.Process(int(pid)).cmdline():
                os.kill(int(pid), signal.SIGKILL)
                return int(pid)
    raise AssertionError(f"no {service} process in {ns}")


def test_a_tether_down_for_10_s_goes_neutral_then_the_mission_resumes_and_converges(
    tether_drop: dict[str, Any],
) -> None:
    r = tether_drop
    cfg = default_config()
    t_down, t_up = r["t_down"], r["t_up"]
    commands, plans = r["record"]["commands"], r["record"]["plans"]
    neutral = next(c for c in commands if c[0] > t_down and c[4])
    fresh = next((p for p in plans if p[0] > t_up), None)
    flown = next((c for c in commands if c[0] > t_up and c[2] == "plan"), None)
    commands = [c for c in commands if c[0] < r["t_kill"]]  # before the planner's kill
    veh = r["summary-vehicle"]
    print(f"tether down {t_up - t_down:.1f} s: neutral ({neutral[2]}) {neutral[0] - t_down:.2f} s "
          f"after the drop; first plan {None if fresh is None else round(fresh[0] - t_up, 2)} s, "
          f"first plan command {None if flown is None else round(flown[0] - t_up, 2)} s after "
          "the tether came back")  # fmt: skip
    print("while down, commands by reason:",
          dict(Counter(c[2] for c in commands if t_down <= c[0] <= t_up)))  # fmt: skip
    print("TLS links reported:", [ln.split("router: ", 1)[1] for ln in r["log-vehicle"].splitlines()
                                  if "router: TLS link" in ln])  # fmt: skip
    print("after:", _figures(veh))
    assert r["exit_codes"] == {"launch-vehicle": 0, "launch-topside": 0}, r["exit_codes"]
    # the vehicle side: neutral once the plan in flight ran out (at most N - 1 steps) or the
    # planner's liveliness lapsed, whichever came first; never a plan without the tether
    assert neutral[2] in ("underrun", "planner_lost"), neutral
    assert neutral[0] - t_down <= (cfg.mpc.N - 1) * cfg.scenario.dt + 0.5, neutral
    # (a step after the first neutral one, heard before the tether was back; the commands
    # come a few steps a message, so one that left before the neutral may arrive with it)
    blind = [c for c in commands if c[1] > neutral[1] and c[0] <= t_up and not c[4]]
    assert not blind, blind[:3]
    # the topside reconnected: fresh plans arrived and were flown; the mission converged
    assert fresh is not None and flown is not None
    assert fresh[0] - t_up < 20.0 and flown[0] - t_up < 20.0
    assert veh["ended"] == "duration" and veh["converged"], _figures(veh)
    assert veh["max_state_violation"] == 0.0 and veh["max_input_violation"] == 0.0


def test_a_planner_killed_on_the_topside_is_restarted_and_flies_the_missions_steps(
    tether_drop: dict[str, Any],
) -> None:
    r = tether_drop
    t_kill, commands = r["t_kill"], r["record"]["commands"]
    lost = next((c for c in commands if c[0] > t_kill and c[2] == "planner_lost"), None)
    again = next((c for c in commands if lost and c[0] > lost[0] and c[2] == "plan"), None)
    print(f"planner killed: actuator neutral (planner_lost) "
          f"{None if lost is None else round(lost[0] - t_kill, 3)} s later; flying plans of "
          f"the restarted planner {None if again is None else round(again[0] - t_kill, 2)} s "
          "after the kill")  # fmt: skip
    assert lost is not None and lost[0] - t_kill < 1.0, lost
    assert again is not None and again[0] - t_kill < 15.0, again
    # the restarted planner (t0 < 0) took the mission's step clock from the actuator's
    # commands; its plans are for the mission's steps, none refused (test below)
    assert "joined the mission in flight" in r["log-planner"], r["log-planner"][-3000:]
    assert again[1] > lost[1], (lost, again)


def test_the_mission_clock_holds_across_hosts_two_days_apart_and_a_wall_clock_step(
    tether_drop: dict[str, Any],
) -> None:
    veh = tether_drop["summary-vehicle"]
    act = veh["actuator_counters"]
    offset_ms = act.get("clock.planner_offset_ms")
    print(f"the actuator measured the planner's clock {offset_ms} ms from its own; refused as "
          f"on another step clock {act.get('plans_rejected.clock', 0)}, as replays "
          f"{act.get('plans_rejected.replay', 0)}")  # fmt: skip
    assert offset_ms is not None and abs(offset_ms - 172_800_000) <= 50, offset_ms
    assert act.get("plans_rejected.clock", 0) == 0 and act.get("plans_rejected.replay", 0) == 0
    assert act.get("plans", 0) > 20, act
    assert veh["converged"] and veh["estimate"]["converged"], _figures(veh)


def test_valid_but_unlisted_certificate_cannot_move_the_actuator(
    hosts: Hosts, documented: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
) -> None:
    h = hosts
    out = tmp_path_factory.mktemp("rogue")
    t0 = now() + 6.0
    start = t0 + 1.5  # the first round: the actuator streams from t0
    spec = _launch_spec(h, "vehicle", _role_config(h, "vehicle", out, t0), out / "run-vehicle")
    endpoint = f"tls/{VEH_ADDR}:{TLS_PORT}"
    certs = str(h.certs)
    # the topside round is the positive control; the replay round the same certificate
    # sending, after each new plan, the previous one again, byte for byte
    rounds = (("laptop", "laptop", []), ("topside", "topside", []),
              ("replay", "topside", ["--replay"]))  # fmt: skip
    with ProcessGroup([spec], log_dir=out / "logs") as group:
        results = {}
        for label, cert, extra in rounds:
            # the actuator's counters come in its Health: watch one period past the round
            watcher = _watcher(h.vehicle, 5.0 + default_config().services.health_period_s)
            try:
                while now() < start:
                    time.sleep(0.1)
                rogue = _probe(
                    h.topside, "rogue", "--endpoint", endpoint, "--certs", certs,
                    "--cert", cert, "--t0", str(t0), "--dt", "0.15", "--duration", "3", *extra,
                )  # fmt: skip
            finally:
                watched = _watched(watcher, timeout=60.0)
            assert group.poll(spec.name) is None, group.log_tail(spec.name)
            results[label] = (rogue, watched)
            start = now() + 1.0  # the next round; the mission clock t0 stays
        log = group.log_tail(spec.name, 20000)
    print("rogue rounds:", {k: (r, {n: v for n, v in w.items() if n != "actuator_health"})
                            for k, (r, w) in results.items()})  # fmt: skip
    unlisted, control = results["laptop"][1], results["topside"][1]
    assert unlisted["actuator_alive"] and control["actuator_alive"]
    assert results["laptop"][0]["published"] > 10
    assert unlisted["reasons"].get("plan", 0) == 0, unlisted
    assert unlisted["max_u"] == 0.0, unlisted
    assert control["reasons"].get("plan", 0) > 5, control  # the same plans, allowed identity
    assert control["max_u"] > 0.1, control
    assert "certificate 'laptop'" in log and "is in no ACL subject" in log, log[-3000:]
    # replayed plans: each refused (a replay, or past once its first step is gone); the
    # vehicle flew the new plans only, in the order they were made
    sent, replay = results["replay"]
    refused = {k.split(".", 1)[1]: v for k, v in replay["actuator_health"].items()
               if k.startswith("plans_rejected.")}  # fmt: skip
    print(f"replay round: {sent['replayed']} plans replayed; the actuator refused {refused}")
    assert sent["replayed"] > 10 and replay["reasons"].get("plan", 0) > 5, (sent, replay)
    assert refused.get("replay", 0) >= 1, refused
    assert refused.get("replay", 0) + refused.get("past", 0) >= sent["replayed"] - 1, refused
    assert replay["out_of_order"] == 0, replay
    actuator_log = (out / "run-vehicle" / "logs" / "actuator.log").read_text(errors="replace")
    assert "not after the last accepted plan" in actuator_log, actuator_log[-3000:]
