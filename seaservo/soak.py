"""The soak: one long distributed mission with the faults of docs/failure-modes.md
scheduled through it, measured while it flies.

``python -m seaservo.soak --out DIR [--duration S] [--faults table|none] [--policy P]
[--config F] [--sample-s S]`` (``make soak``: one hour with the faults; issue 16's
30-minute mission: ``--duration 1800 --faults none``; CI: tests/test_soak.py, 3 minutes).

Owns: the fault schedule (:func:`fault_schedule`: a 3-minute cycle of a 4 s occlusion, a
change of the current, the planner SIGKILLed and restarted, the MAVLink link dropped for
5 s and the current back, repeated through the mission), the UDP relay standing in for
the vehicle's MAVLink router that drops the link and checks every set-point on its way to
the vehicle (:class:`LinkRelay`), the sampling of every service's RSS and CPU and of the
recording's size (:class:`Sampler`), each fault's detection and recovery from what the
observer saw (:func:`fault_outcomes`), and the judgement (:func:`judge`): flat RSS, flat
CPU per minute, a recording that grows linearly, zero violations, every fault detected
and recovered, the mission converged. Writes ``DIR/soak.json`` and exits 0 only if every
criterion holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import socket
import sys
import threading
import time
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from common.clock import now
from common.config import ConfigError, build_config
from common.mavlink_io import dialect
from common.messages import Command
from seaservo.demo import DistributedRun, run_distributed
from seaservo.procs import ProcessGroup, free_udp_port
from services.recorder.telemetry import recording_files

__all__ = [
    "CYCLE_S",
    "Fault",
    "LinkRelay",
    "Sampler",
    "fault_outcomes",
    "fault_schedule",
    "judge",
    "main",
    "rise",
    "run_soak",
]

#: One cycle of the fault schedule, s: every fault once, each with time to recover.
CYCLE_S = 180.0
#: (offset in the cycle s, kind, duration s, value) of each fault of a cycle
_CYCLE: tuple[tuple[float, str, float, float], ...] = (
    (25.0, "occlusion", 4.0, 0.0),  # longer than the longest open loop (19 steps, 2.85 s)
    (50.0, "current", 0.0, 0.015),  # the current's mean drops to half
    (75.0, "planner_kill", 1.0, 0.0),  # down 1 s, the supervisor's restart delay
    (105.0, "link_drop", 5.0, 0.0),
    (140.0, "current", 0.0, -1.0),  # back to disturbance.current_mean
)
#: Flatness bounds (the criteria of :func:`judge`): over the second half of the mission the
#: fitted rise of a service's RSS stays below RSS_RISE_MB (noise: a restart's warm-up, the
#: allocator) plus RSS_RISE_MB_PER_MIN per minute of that half (a growth of more than
#: 18 MB an hour fails an hour's soak, one of 2 MB a minute the 3 minutes of CI), its CPU
#: per minute below CPU_RISE_S_PER_MIN or CPU_RISE_FRACTION of its median; the recording's
#: growth rate in the second half is at most RECORDING_RATE_RATIO times the first half's
#: (linear growth: 1; growth with the square of the length: ~3).
RSS_RISE_MB = 2.0
RSS_RISE_MB_PER_MIN = 0.3
CPU_RISE_S_PER_MIN = 0.5
CPU_RISE_FRACTION = 0.25
RECORDING_RATE_RATIO = 1.3


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: ``kind`` ("occlusion", "current", "planner_kill", "link_drop")
    at mission time ``t`` (s after step 0) for ``duration`` s; ``value`` the current's new
    mean (m/s) of a "current" change."""

    kind: str
    t: float
    duration: float = 0.0
    value: float = 0.0


def fault_schedule(duration_s: float, current_mean: float) -> list[Fault]:
    """Return the faults of ``duration_s`` s of mission: :data:`_CYCLE` every
    :data:`CYCLE_S` s, only the cycles that fit whole (none in a mission shorter than
    one cycle). ``current_mean`` (m/s) is the mean a change "back" restores."""
    faults = []
    for c in range(int(duration_s // CYCLE_S)):
        for offset, kind, dur, value in _CYCLE:
            back = kind == "current" and value < 0
            faults.append(Fault(kind, c * CYCLE_S + offset, dur, current_mean if back else value))
    return faults


class LinkRelay:
    """A UDP relay between the simulated vehicle (it sends to :attr:`vehicle_port`) and the
    actuator's ``udpin`` port ``actuator_port``, as the vehicle's MAVLink router sits between
    the autopilot and the companion: while :attr:`paused` is set nothing passes either way
    (a link that drops). Every MAVLink 2 message on its way to the vehicle is decoded; a
    set-point (SET_POSITION_TARGET_LOCAL_NED) or MANUAL_CONTROL outside the input box
    ``bounds`` (u_bar, w_bar, r_bar) is counted in :attr:`out_of_box`."""

    def __init__(self, actuator_port: int, bounds: tuple[float, float, float]) -> None:
        self._vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle.bind(("127.0.0.1", 0))
        self._actuator = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._actuator.bind(("127.0.0.1", 0))
        self._actuator_addr = ("127.0.0.1", actuator_port)
        self._vehicle_addr: tuple[str, int] | None = None
        self._mav = dialect().MAVLink(None, 0, 0)
        self._mav.robust_parsing = True
        self.bounds = bounds
        self.paused = threading.Event()
        self.forwarded = self.dropped = self.setpoints = self.out_of_box = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="soak-relay", daemon=True)

    @property
    def vehicle_port(self) -> int:
        """Return the port the vehicle sends to (its ``udpout``)."""
        return int(self._vehicle.getsockname()[1])

    def _check(self, data: bytes) -> None:
        u_bar, w_bar, r_bar = self.bounds
        for m in self._mav.parse_buffer(data) or ():
            kind = m.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints += 1
                v = (m.vx, m.vy, m.vz, m.yaw_rate)
                ok = all(math.isfinite(c) for c in v) and abs(m.vx) <= u_bar + 1e-6
                ok = ok and m.vy == 0.0 and abs(m.vz) <= w_bar + 1e-6
                self.out_of_box += not (ok and abs(m.yaw_rate) <= r_bar + 1e-6)
            elif kind == "MANUAL_CONTROL":
                self.setpoints += 1
                ok = abs(m.x) <= 1000 and m.y == 0 and 0 <= m.z <= 1000 and abs(m.r) <= 1000
                self.out_of_box += not ok

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._vehicle, self._actuator], [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if self.paused.is_set():
                    self.dropped += 1
                    continue
                with contextlib.suppress(OSError):
                    if s is self._vehicle:
                        self._vehicle_addr = addr
                        self._actuator.sendto(data, self._actuator_addr)
                    elif self._vehicle_addr is not None:
                        self._check(data)
                        self._vehicle.sendto(data, self._vehicle_addr)
                self.forwarded += 1

    def __enter__(self) -> LinkRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._vehicle.close()
        self._actuator.close()


@dataclass
class Sampler:
    """Every ``period_s`` s of mission: each service's RSS (MB) and CPU per minute since the
    last sample (per pid: a restarted process starts its count again), as ``(t, value)``
    pairs by service (t: mission s; a service not running at a sample has none), and the
    recording's size (bytes) at each sample time :attr:`t`."""

    period_s: float
    rrd: Path
    #: a service above this RSS (MB) ends the mission (``stop`` is set): protects the host
    limit_mb: float = math.inf
    stop: threading.Event = field(default_factory=threading.Event)
    exceeded: tuple[str, float, float] | None = None  # (service, mission s, MB) that did
    t: list[float] = field(default_factory=list)  # mission time of each sample, s
    rss_mb: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    cpu_per_min: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    rrd_bytes: list[int] = field(default_factory=list)
    _cpu: dict[str, tuple[int, float]] = field(default_factory=dict)  # name -> (pid, cpu s)
    _next: float = 0.0

    def sample(self, group: ProcessGroup, t_mission: float) -> None:
        """Take a sample if one is due at mission time ``t_mission`` (s)."""
        if t_mission < self._next:
            return
        dt = t_mission - self.t[-1] if self.t else 0.0
        self._next = t_mission + self.period_s
        self.t.append(t_mission)
        for name in group.running():
            pid = group.pid(name)
            try:
                proc = psutil.Process(pid)
                rss = proc.memory_info().rss / 1e6
                times = proc.cpu_times()
            except psutil.Error:
                continue
            cpu = float(times.user + times.system)
            last_pid, last_cpu = self._cpu.get(name, (pid, cpu))
            used = cpu - last_cpu if last_pid == pid else cpu
            self._cpu[name] = (pid, cpu)
            self.rss_mb.setdefault(name, []).append((t_mission, rss))
            if rss > self.limit_mb and self.exceeded is None:
                self.exceeded = (name, t_mission, rss)
                self.stop.set()
            if dt > 0:
                self.cpu_per_min.setdefault(name, []).append((t_mission, 60.0 * used / dt))
        # the file and its parts (recorder.part_s)
        self.rrd_bytes.append(sum(f.stat().st_size for f in recording_files(self.rrd)))

    def as_dict(self) -> dict[str, Any]:
        """Return the series (JSON-ready)."""
        return {
            "t_s": self.t,
            "rss_mb": self.rss_mb,
            "cpu_s_per_min": self.cpu_per_min,
            "recording_bytes": self.rrd_bytes,
        }


class _Injector:
    """The ``during`` hook of :func:`seaservo.demo.run_distributed`: samples, kills and
    restarts the planner, drops the link; keeps when each fault happened (monotonic s).
    Occlusions and current changes are simplant's own (config), not done here."""

    def __init__(self, faults: list[Fault], relay: LinkRelay, sampler: Sampler) -> None:
        self.pending = sorted(
            (f for f in faults if f.kind in ("planner_kill", "link_drop")), key=lambda f: f.t
        )
        self.relay, self.sampler = relay, sampler
        self.done: list[tuple[Fault, float, float]] = []  # fault, begun, ended (monotonic)
        self._active: tuple[Fault, float] | None = None

    def __call__(self, group: ProcessGroup, t_mission: float) -> Collection[str]:
        self.sampler.sample(group, t_mission)
        if self._active is None and self.pending and t_mission >= self.pending[0].t:
            fault = self.pending.pop(0)
            if fault.kind == "planner_kill":
                group.send("planner", signal.SIGKILL)
            else:
                self.relay.paused.set()
            self._active = (fault, now())
        if self._active is not None:
            fault, begun = self._active
            if now() >= begun + fault.duration:
                if fault.kind == "planner_kill":
                    if group.poll("planner") is None:
                        return {"planner"}  # not reaped yet
                    group.start_one("planner")
                else:
                    self.relay.paused.clear()
                self.done.append((fault, begun, now()))
                self._active = None
            elif fault.kind == "planner_kill":
                return {"planner"}
        return set()


def _first(commands: list[Command], after: float, reasons: Collection[str]) -> float | None:
    """Return the stamp of the first command after ``after`` with one of ``reasons``."""
    return next((c.stamp for c in commands if c.stamp > after and c.reason in reasons), None)


def fault_outcomes(
    faults: list[Fault],
    injected: list[tuple[Fault, float, float]],
    rec: DistributedRun,
    t0: float,
    dt: float,
    x_d: list[float],
    tolerance_m: float,
) -> list[dict[str, Any]]:
    """Return each fault's detection and recovery as the observer saw them (s after the
    fault began, resp. ended): ``neutral_s`` the first neutral command of the reaction its
    row names, ``plan_s`` the first plan command after the fault's end, ``error_m`` the
    largest true error from the fault to the next one (or the mission's end), ``back_s``
    when the error was within ``tolerance_m`` again, ``recovered``."""
    with rec.lock:
        commands = list(rec.command_log)
        truth = dict(rec.truth)
        estimates = list(rec.estimates)
    times = {f: (b, e) for f, b, e in injected}
    reaction = {
        "occlusion": ("underrun", "no_plan"),
        "planner_kill": ("planner_lost",),
        "link_drop": ("vehicle_lost",),
    }
    xd = np.asarray(x_d)
    out = []
    for i, f in enumerate(faults):
        begun, ended = times.get(f, (t0 + f.t, t0 + f.t + f.duration))
        t_next = t0 + faults[i + 1].t if i + 1 < len(faults) else math.inf
        ks = sorted(k for k in truth if begun <= t0 + k * dt < t_next)
        err = [float(np.linalg.norm(np.asarray(truth[k]) - xd)) for k in ks]
        back = next(
            (
                t0 + k * dt
                for k, e in zip(ks, err, strict=True)
                if t0 + k * dt >= ended and e <= tolerance_m
            ),
            None,
        )
        row: dict[str, Any] = {"kind": f.kind, "t_s": f.t, "duration_s": f.duration}
        if f.kind == "current":
            row["mean_mps"] = f.value
        neutral = _first(commands, begun, reaction.get(f.kind, ()))
        plan = _first(commands, ended, ("plan",))
        row |= {
            "neutral_s": None if neutral is None else neutral - begun,
            "plan_s": None if plan is None else plan - ended,
            "error_m": max(err) if err else math.nan,
            "back_s": None if back is None else back - ended,
        }
        detected = f.kind == "current" or row["neutral_s"] is not None
        if f.kind == "occlusion":  # vision saw no target; nothing planned from those frames
            inside = [e for e in estimates if begun + 0.1 <= e.frame_stamp < ended]
            row["estimates_not_ok"] = sum(not e.ok for e in inside)
            row["estimates_ok"] = sum(e.ok for e in inside)
            detected = detected and row["estimates_not_ok"] > 0 and row["estimates_ok"] == 0
        row["recovered"] = bool(detected and row["plan_s"] is not None and back is not None)
        out.append(row)
    return out


def theil_sen_slope(t: list[float], y: list[float]) -> float:
    """Return the Theil-Sen slope of ``y`` over ``t`` (the median of the pairwise slopes:
    a spike, such as a restart, does not tilt it); 0 with fewer than two finite points."""
    a = np.array([(ti, yi) for ti, yi in zip(t, y, strict=True) if math.isfinite(yi)])
    if len(a) < 2:
        return 0.0
    i, j = np.triu_indices(len(a), k=1)
    dt = a[j, 0] - a[i, 0]
    ok = dt > 0
    return float(np.median((a[j, 1] - a[i, 1])[ok] / dt[ok])) if ok.any() else 0.0


def rise(t: list[float], y: list[float]) -> float:
    """Return the rise of ``y`` over the second half of ``t``: its Theil-Sen slope there
    times the half's length (same unit as ``y``)."""
    if len(t) < 4:
        return 0.0
    half = len(t) // 2
    return theil_sen_slope(t[half:], y[half:]) * (t[-1] - t[half])


def judge(
    sampler: Sampler,
    summary: dict[str, Any],
    outcomes: list[dict[str, Any]],
    relay: LinkRelay,
) -> dict[str, Any]:
    """Return the criteria, each ``{"ok": bool, ...figures}``, and ``"ok"``: all hold."""
    t = sampler.t
    rss = {}
    for name, pairs in sampler.rss_mb.items():
        ts, ys = [p[0] for p in pairs], [p[1] for p in pairs]
        r, med = rise(ts, ys), float(np.median(ys))
        half_min = (ts[-1] - ts[len(ts) // 2]) / 60.0 if ts else 0.0
        bound = RSS_RISE_MB + RSS_RISE_MB_PER_MIN * half_min
        rss[name] = {
            "rise_mb": r,
            "median_mb": med,
            "half_min": half_min,
            "bound_mb": bound,
            "ok": r < bound,
        }
    cpu = {}
    for name, pairs in sampler.cpu_per_min.items():
        ts, ys = [p[0] for p in pairs], [p[1] for p in pairs]
        r, med = rise(ts, ys), float(np.median(ys)) if ys else 0.0
        cpu[name] = {
            "rise_s_per_min": r,
            "median_s_per_min": med,
            "ok": r < max(CPU_RISE_S_PER_MIN, CPU_RISE_FRACTION * med),
        }
    b = sampler.rrd_bytes
    half = len(t) // 2
    rates = (0.0, 0.0)
    if len(t) >= 4 and t[half] > t[0] and t[-1] > t[half]:
        rates = ((b[half] - b[0]) / (t[half] - t[0]), (b[-1] - b[half]) / (t[-1] - t[half]))
    recording: dict[str, Any] = {
        "bytes": b[-1] if b else 0,
        "bytes_per_min_first_half": 60.0 * rates[0],
        "bytes_per_min_second_half": 60.0 * rates[1],
        "ok": rates[0] > 0 and rates[1] <= RECORDING_RATE_RATIO * rates[0],
    }
    if not any(b):  # no recorder in this soak
        recording |= {"ok": True, "skipped": "no recording"}
    violations = {
        "state": summary["max_state_violation"],
        "input": summary["max_input_violation"],
        "wire_out_of_box": relay.out_of_box,
        "setpoints_checked": relay.setpoints,
    }
    violations["ok"] = (
        violations["state"] == 0
        and violations["input"] == 0
        and (relay.out_of_box == 0 and relay.setpoints > 0)
    )
    criteria: dict[str, Any] = {
        "rss_flat": {"ok": all(v["ok"] for v in rss.values()), "services": rss},
        "rss_limit": {
            "ok": sampler.exceeded is None,
            "limit_mb": sampler.limit_mb,
            "exceeded": sampler.exceeded,
        },
        "cpu_flat": {"ok": all(v["ok"] for v in cpu.values()), "services": cpu},
        "recording_linear": recording,
        "violations": violations,
        "faults_recovered": {"ok": all(o["recovered"] for o in outcomes), "n": len(outcomes)},
        "converged": {
            "ok": bool(summary["converged"]),
            "settled_error_m": summary["settled_error"],
        },
    }
    criteria["ok"] = all(c["ok"] for c in criteria.values())
    return criteria


def run_soak(
    cfg_table: dict[str, Any],
    out: Path,
    *,
    duration_s: float,
    faults: bool = True,
    policy: str = "selftriggered",
    sample_s: float = 10.0,
    startup_s: float = 8.0,
    recording: bool = True,
    rss_limit_mb: float = 4000.0,
) -> dict[str, Any]:
    """Fly one distributed mission of ``duration_s`` s (with the recorder, unless not
    ``recording``), the faults of :func:`fault_schedule` through it when ``faults``; a
    service whose RSS exceeds ``rss_limit_mb`` ends it early (a failed criterion). Return
    the soak's result: the mission's summary, the sampled series, each fault's outcome and
    the criteria."""
    cfg0 = build_config(cfg_table)
    schedule = fault_schedule(duration_s, cfg0.disturbance.current_mean) if faults else []
    table = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg_table.items()}
    simplant = table.setdefault("simplant", {})
    simplant["occlusions"] = [[f.t, f.t + f.duration] for f in schedule if f.kind == "occlusion"]
    simplant["current_changes"] = [[f.t, f.value] for f in schedule if f.kind == "current"]
    port = free_udp_port()
    lim = cfg0.limits
    relay = LinkRelay(port, (lim.u_bar, lim.w_bar, lim.r_bar))
    table.setdefault("mavlink", {})["url"] = f"udpin:127.0.0.1:{port}"
    table.setdefault("vehicle", {})["url"] = f"udpout:127.0.0.1:{relay.vehicle_port}"
    sampler = Sampler(sample_s, out / "recording.rrd", limit_mb=rss_limit_mb)
    injector = _Injector(schedule, relay, sampler)
    rec = DistributedRun()
    started = time.monotonic()
    with relay:
        summary = run_distributed(
            table,
            out,
            policy,
            duration_s=duration_s,
            startup_s=startup_s,
            stop=sampler.stop,
            recording=recording,
            record=rec,
            during=injector,
        )
    t0 = float(summary["t0"])
    outcomes = fault_outcomes(
        schedule,
        injector.done,
        rec,
        t0,
        cfg0.scenario.dt,
        list(cfg0.scenario.x_d),
        cfg0.scenario.tolerance_m,
    )
    criteria = judge(sampler, summary, outcomes, relay)
    mission = {k: v for k, v in summary.items() if k not in ("triggers", "open_loop_steps")}
    return {
        "duration_s": duration_s,
        "faults": outcomes,
        "series": sampler.as_dict(),
        "relay": {
            "forwarded": relay.forwarded,
            "dropped": relay.dropped,
            "setpoints": relay.setpoints,
            "out_of_box": relay.out_of_box,
        },
        "criteria": criteria,
        "mission": mission,
        "wall_s": time.monotonic() - started,
    }


def _report(result: dict[str, Any]) -> str:
    """Return the soak's result as a few lines of text."""
    c = result["criteria"]
    lines = [
        f"soak: {result['duration_s']:.0f} s mission, {len(result['faults'])} faults, "
        f"{'all criteria hold' if c['ok'] else 'FAILED'}"
    ]
    for name, v in c["rss_flat"]["services"].items():
        cpu = c["cpu_flat"]["services"].get(name, {})
        lines.append(
            f"  {name:9s} RSS {v['median_mb']:7.1f} MB, rise {v['rise_mb']:+6.2f} MB; "
            f"CPU {cpu.get('median_s_per_min', math.nan):5.2f} s/min, rise "
            f"{cpu.get('rise_s_per_min', math.nan):+5.2f}"
        )
    r = c["recording_linear"]
    lines.append(
        f"  recording {r['bytes'] / 1e6:.1f} MB: {r['bytes_per_min_first_half'] / 1e6:.2f}"
        f" then {r['bytes_per_min_second_half'] / 1e6:.2f} MB/min"
    )
    v = c["violations"]
    lines.append(
        f"  violations: state {v['state']}, input {v['input']}, wire "
        f"{v['wire_out_of_box']} of {v['setpoints_checked']} set-points"
    )
    for o in result["faults"]:
        lines.append(
            f"  {o['kind']:12s} at {o['t_s']:6.0f} s: neutral {o['neutral_s']}, plan "
            f"{o['plan_s']}, error <= {o['error_m']:.3f} m, back {o['back_s']}: "
            f"{'recovered' if o['recovered'] else 'NOT RECOVERED'}"
        )
    lines.append(
        f"  converged {c['converged']['ok']} (settled {c['converged']['settled_error_m']:.3f} m)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the soak; write ``--out``/soak.json; return 0 if every criterion holds, 1 if
    not, 2 for a refused config."""
    parser = argparse.ArgumentParser(prog="python -m seaservo.soak", description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs/soak"))
    parser.add_argument("--duration", type=float, default=3600.0, help="mission s (3600)")
    parser.add_argument(
        "--faults",
        choices=["table", "none"],
        default="table",
        help="the fault cycle every 180 s (table), or none",
    )
    parser.add_argument("--policy", default="selftriggered")
    parser.add_argument("--config", type=Path, help="a TOML file over common/default.toml")
    parser.add_argument("--sample-s", type=float, default=10.0, help="sampling period (10 s)")
    parser.add_argument("--no-recording", action="store_true", help="without the recorder")
    parser.add_argument(
        "--rss-limit-mb",
        type=float,
        default=4000.0,
        help="end the mission when a service's RSS exceeds this (4000 MB)",
    )
    args = parser.parse_args(argv)
    try:
        table = tomllib.loads(args.config.read_text()) if args.config else {}
        build_config(table)
    except (OSError, tomllib.TOMLDecodeError, ConfigError) as exc:
        print(f"soak: config refused: {exc}", file=sys.stderr)
        return 2
    result = run_soak(
        table,
        args.out,
        duration_s=args.duration,
        faults=args.faults == "table",
        policy=args.policy,
        sample_s=args.sample_s,
        recording=not args.no_recording,
        rss_limit_mb=args.rss_limit_mb,
    )
    (args.out / "soak.json").write_text(json.dumps(result, indent=1, default=str))
    print(_report(result))
    return 0 if result["criteria"]["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
