"""The idle cost of the Python services: CPU seconds per minute alive, doing nothing.

Starts simplant (the world: its camera streams H.264 all the time, its vehicle answers
MAVLink), vision, the planner and the actuator as separate processes over Zenoh on
loopback, with ``mavlink.engage = "pilot"`` and no pilot: the vehicle is never armed, so
the actuator only keeps its link (heartbeat, status) and never drives, the planner holds
(no wake), and vision sleeps with the camera stream connected (it keeps the packets,
decodes none). Beside them runs a bare Zenoh session (``--bare``: a process that opens one
session of the same mesh and sleeps): the floor of a Python process on the bus.

Each process's CPU (the scheduler's run time of its threads, ns; psutil's user + sys
where /proc is not readable) is read after ``warmup_s`` and again
``duration_s`` later; the figure is CPU seconds per minute. Vision, planner and actuator
are the vehicle-side services whose idle cost issue 17 bounds (<= 0.15 s/min).
``python -m bench.bench_idle [--duration 60]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.util import finish, load1, machine_info

#: The processes measured: the four services and the bare session.
MEASURED = ("vision", "planner", "actuator", "simplant", "bare_session")


def cpu_seconds(pid: int) -> float | None:
    """Return the CPU seconds process ``pid`` has run so far, summed over its live threads
    from ``/proc/PID/task/*/schedstat`` (nanoseconds; ``psutil``'s times count 10 ms clock
    ticks, 0.01 s per minute over the window, a fifteenth of the 0.15 s/min bound), or None
    where that is not readable."""
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                total += int((task / "schedstat").read_text().split()[0])
            except (OSError, IndexError, ValueError):
                continue  # a thread that ended between the listing and the read
    except OSError:
        return None
    return total / 1e9


def run(duration_s: float = 60.0, warmup_s: float = 8.0) -> dict[str, Any]:
    """Return the CPU seconds per minute of each idle process (see the module docstring)."""
    from common.bus import open_session
    from seaservo.demo import SERVICES, run_config
    from seaservo.procs import ProcessGroup, ServiceSpec, nested, write_toml

    info = machine_info()
    cfg, overrides = run_config({}, "selftriggered", 1.0)
    overrides = {**overrides, "mavlink.engage": "pilot"}  # nobody arms the vehicle
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = write_toml(Path(tmp) / "config.toml", nested(overrides))
        specs = [ServiceSpec(n) for n in SERVICES]
        bare = [sys.executable, "-m", "bench.bench_idle", "--bare", str(cfg_path)]
        specs.append(ServiceSpec("bare_session", argv=bare))
        observer = open_session(cfg, "launcher", alive=False)
        try:
            with ProcessGroup(specs, config=cfg_path, log_dir=Path(tmp) / "logs") as group:
                group.start()
                group.wait_alive(observer, timeout=60.0, names=("vision", "planner"))
                load = load1()
                time.sleep(warmup_s)
                pids = {n: group.procs[n].pid for n in MEASURED}

                def cpu(n: str) -> float:
                    precise = cpu_seconds(pids[n])
                    return group.cpu_seconds(n) if precise is None else precise

                cpu0 = {n: cpu(n) for n in MEASURED}
                t0 = time.monotonic()
                time.sleep(duration_s)
                cpu1 = {n: cpu(n) for n in MEASURED}
                wall = time.monotonic() - t0
                died = [n for n in MEASURED if group.poll(n) is not None]
                group.stop()
        finally:
            observer.close()
    if died:
        raise RuntimeError(f"process(es) {', '.join(died)} exited while idle")
    per_min = {n: round(60.0 * (cpu1[n] - cpu0[n]) / wall, 4) for n in MEASURED}
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    return {
        "machine": info,
        "load1_before": load,
        "duration_s": round(wall, 1),
        "cpu_s_per_min": per_min,
        "ratio_to_bare_session": {
            n: round(per_min[n] / per_min["bare_session"], 2) if per_min["bare_session"] else None
            for n in MEASURED
        },
    }


def report(result: dict[str, Any]) -> str:
    """Return the figures as plain text."""
    lines = [f"idle {result['duration_s']} s, load {result['load1_before']}; CPU s per minute"]
    for n, v in result["cpu_s_per_min"].items():
        lines.append(f"  {n:14s} {v:.3f}  ({result['ratio_to_bare_session'][n]}x the bare session)")
    return "\n".join(lines)


def bare_session(config: str) -> int:
    """Open one Zenoh session of the mesh (as a launcher: no port of its own) and sleep
    until SIGTERM / SIGINT; return 0."""
    import signal
    import threading

    from common.bus import open_session
    from common.config import load_config

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = open_session(load_config(config), "launcher", alive=False)
    try:
        stop.wait()
    finally:
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print and merge into bench/results.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_idle", description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0, help="idle window, s")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    ap.add_argument("--bare", metavar="CONFIG", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.bare:
        return bare_session(args.bare)
    result = run(args.duration)
    command = " ".join(["python -m bench.bench_idle", *(argv or sys.argv[1:])])
    return finish(result, "bench_idle", command, report(result), save=not args.no_save)


if __name__ == "__main__":
    sys.exit(main())
