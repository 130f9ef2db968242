"""The process harness always cleans up, escalates signals, reports exit codes and CPU
seconds; the step clock and the inbox behave as documented."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

import psutil
import pytest

from common.bus import Inbox, open_session
from common.clock import StepClock, sleep_until
from common.config import build_config, load_config
from seaservo.procs import (
    ProcessGroup,
    ServiceSpec,
    free_tcp_ports,
    nested,
    peer_port_overrides,
    toml_text,
    write_toml,
)

PEER = Path(__file__).with_name("bus_peer.py")


def py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_failing_process_is_reported_and_the_others_are_stopped(tmp_path: Path) -> None:
    (port,) = free_tcp_ports(1)
    endpoint = [f"tcp/127.0.0.1:{port}"]
    cfg_file = write_toml(tmp_path / "p.toml", nested({"bus.connect": endpoint}))
    watcher = open_session(build_config(None, {"bus.listen": endpoint}), "launcher")
    pids: list[int] = []
    try:
        specs = [
            ServiceSpec("vision", [sys.executable, str(PEER), "--config", str(cfg_file),
                                   "--service", "vision"]),
            ServiceSpec("planner", py("import sys; print('bad config'); sys.exit(3)")),
        ]  # fmt: skip
        with (
            pytest.raises(RuntimeError, match=r"planner exited with 3[\s\S]*bad config"),
            ProcessGroup(specs, log_dir=tmp_path) as group,
        ):
            pids = [group.pid(n) for n in ("vision", "planner")]
            group.wait_alive(watcher, timeout=10.0)
        assert group.results["vision"].stopped_by == "SIGINT"
        # Stopped, whatever state its start-up was in: 0 with its SIGINT handler installed,
        # -SIGINT or 1 (KeyboardInterrupt) while importing, and -SIGSEGV seen when the
        # signal lands while Zenoh is still opening its session (inside zenoh's library).
        assert group.results["vision"].returncode in (0, 1, -signal.SIGINT, -signal.SIGSEGV)
        assert group.results["planner"].returncode == 3
        assert not any(psutil.pid_exists(p) for p in pids)
    finally:
        watcher.close()


def test_stop_escalates_to_sigterm_then_sigkill() -> None:
    ignores_int = py("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                     "print('ready', flush=True); time.sleep(60)")  # fmt: skip
    ignores_all = py("import signal, time; [signal.signal(s, signal.SIG_IGN) for s in "
                     "(signal.SIGINT, signal.SIGTERM)]; time.sleep(60)")  # fmt: skip
    group = ProcessGroup([ServiceSpec("a", ignores_int), ServiceSpec("b", ignores_all)])
    with group:
        time.sleep(0.5)  # let both install their handlers
        results = group.stop(sigint_timeout=0.3, sigterm_timeout=0.3)
    assert results["a"].stopped_by == "SIGTERM" and results["a"].returncode == -signal.SIGTERM
    assert results["b"].stopped_by == "SIGKILL" and results["b"].returncode == -signal.SIGKILL
    assert group.running() == []


def test_cpu_seconds_of_a_busy_process_are_counted() -> None:
    spin = py("import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass")
    with ProcessGroup([ServiceSpec("spin", spin)]) as group:
        deadline = time.monotonic() + 10
        while group.poll("spin") is None and time.monotonic() < deadline:
            time.sleep(0.02)
    result = group.results["spin"]
    assert result.returncode == 0 and result.stopped_by == "exited"
    assert 0.25 <= result.cpu_s < 5.0


def test_grandchildren_are_killed_with_their_service(tmp_path: Path) -> None:
    pid_file = tmp_path / "grandchild.pid"
    code = (
        "import subprocess, sys, time\n"
        "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        f"open({str(pid_file)!r}, 'w').write(str(p.pid))\n"
        "time.sleep(60)\n"
    )
    with ProcessGroup([ServiceSpec("parent", py(code))]) as group:
        deadline = time.monotonic() + 10
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.02)
    grandchild = int(pid_file.read_text())
    assert group.results["parent"].stopped_by == "SIGINT"
    deadline = time.monotonic() + 2
    while psutil.pid_exists(grandchild) and time.monotonic() < deadline:
        try:
            if psutil.Process(grandchild).status() == psutil.STATUS_ZOMBIE:
                break
        except psutil.NoSuchProcess:
            break
        time.sleep(0.02)
    alive = psutil.pid_exists(grandchild) and (
        psutil.Process(grandchild).status() != psutil.STATUS_ZOMBIE
    )
    assert not alive


def test_children_die_with_a_killed_launcher(tmp_path: Path) -> None:
    pid_file = tmp_path / "child.pid"
    launcher = (
        "import sys, time\n"
        "from seaservo.procs import ProcessGroup, ServiceSpec\n"
        "g = ProcessGroup([ServiceSpec('c', [sys.executable, '-c', 'import time; "
        "time.sleep(60)'])]).start()\n"
        f"open({str(pid_file)!r}, 'w').write(str(g.pid('c')))\n"
        "time.sleep(60)\n"
    )
    with ProcessGroup([ServiceSpec("launcher", py(launcher))]) as outer:
        deadline = time.monotonic() + 10
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.02)
        child = int(pid_file.read_text())
        assert psutil.pid_exists(child)
        outer.send("launcher", signal.SIGKILL)
        deadline = time.monotonic() + 3
        while psutil.pid_exists(child) and time.monotonic() < deadline:
            try:
                if psutil.Process(child).status() == psutil.STATUS_ZOMBIE:
                    break
            except psutil.NoSuchProcess:
                break
            time.sleep(0.02)
    gone = not psutil.pid_exists(child) or psutil.Process(child).status() == psutil.STATUS_ZOMBIE
    assert gone
    assert os.getpid() > 0


def test_free_ports_and_toml_config_round_trip(tmp_path: Path) -> None:
    overrides = peer_port_overrides()
    ports = [v for k, v in overrides.items() if k.startswith("bus.ports.")]
    assert len(set(ports)) == 4
    table = nested({**overrides, "scenario.dt": 0.1, "bus.vehicle_id": "rov_2"})
    assert tomllib.loads(toml_text(table)) == table
    cfg = load_config(write_toml(tmp_path / "c.toml", table))
    assert cfg.bus.ports.vision == overrides["bus.ports.vision"]
    assert cfg.scenario.dt == 0.1 and cfg.bus.vehicle_id == "rov_2"


def test_step_index_is_floor_of_elapsed_periods() -> None:
    clock = StepClock(t0=100.0, dt=0.15)
    assert clock.step_at(100.0) == 0
    assert clock.step_at(100.1499) == 0
    assert clock.step_at(clock.time_of(7)) == 7
    assert clock.step_at(99.99) == -1
    assert all(clock.step_at(clock.time_of(k)) == k for k in range(10_000))
    with pytest.raises(ValueError):
        StepClock(t0=0.0, dt=0.0)


def test_sleep_until_a_step_is_punctual_and_stoppable() -> None:
    clock = StepClock.starting_now(dt=0.02)
    cpu0 = time.process_time()
    assert clock.sleep_until_step(5)
    late = time.monotonic() - clock.time_of(5)
    # never early; the lateness is the scheduler's (measured in bench, not asserted tight)
    assert 0.0 <= late < 0.1
    assert time.process_time() - cpu0 < 0.05  # no busy wait
    stop = threading.Event()
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert not sleep_until(t0 + 5.0, stop)
    assert time.monotonic() - t0 < 1.0


def test_inbox_never_blocks_the_producer_and_drops_the_oldest() -> None:
    inbox: Inbox[int] = Inbox(maxsize=3)
    for i in range(5):
        inbox.put(i)
    assert inbox.dropped == 2
    assert inbox.drain() == [2, 3, 4]
    t0 = time.monotonic()
    assert inbox.get(timeout=0.05) is None
    assert time.monotonic() - t0 >= 0.04
    threading.Timer(0.02, inbox.put, args=(9,)).start()
    assert inbox.get(timeout=2.0) == 9
