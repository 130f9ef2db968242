"""The distributed mission: four service processes over Zenoh, observed from outside.

Owns: writing the run's config (one mission clock ``scenario.t0`` for every process,
free loopback ports for the Zenoh mesh and the MAVLink link where the user's config does
not set them, a user's key the demo must own refused by name; no pilot, so
:data:`PILOTLESS`), starting simplant, vision,
planner and actuator under one :class:`seaservo.procs.ProcessGroup`, recording what they
publish (truth, plans, commands, estimates, power commands, health) from an observer
session, stopping them all cleanly (also on Ctrl-C or when one of them dies), and turning
the record into the same summary as the one-process ``seaservo sim`` plus the figures that
only a distributed run has (frames, MAVLink commands, CPU seconds per process).

Counts come from the source of truth, not from whatever decodes on a key: the observer
notes the Zenoh session each plan, command and Health came from (its source info), the
planner's and the actuator's sessions are those their Health came from, and only the
planner's plans make the mission's solves and triggers, only the actuator's commands its
controls; plans applied are the planner's plan ids in the actuator's commands. Plans or
commands from any other session (a foreign publisher on the mesh) and the plans the
actuator refused are reported apart (:func:`plan_counts`).
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.bus import PeerChange, open_session
from common.clock import now
from common.config import Config, ConfigError, build_config, merge_tables
from common.config_layers import dotted
from common.messages import Command, Commands, Estimate, Health, Plan, PowerCommand, Truth
from seaservo.loop.mission import MissionResult
from seaservo.procs import (
    ProcessGroup,
    ServiceSpec,
    free_udp_port,
    nested,
    peer_port_overrides,
    stream_port_overrides,
    write_toml,
)
from seaservo.report import build_summary

__all__ = [
    "PILOTLESS",
    "SERVICES",
    "TRIGGER_PARTS",
    "DistributedRun",
    "awake_windows",
    "estimates_outside_wake",
    "free_udp_port",
    "plan_counts",
    "run_config",
    "run_distributed",
    "trigger_latency_ms",
    "warm_solver_cache",
]

log = logging.getLogger("seaservo.demo")

#: start order: the world first (the vehicle must answer the actuator's handshake)
SERVICES = ("simplant", "vision", "planner", "actuator")

#: What a simulation without a pilot needs (dotted config keys): the actuator sets the mode
#: and arms by itself (``mavlink.engage = "auto"``), and the simulated vehicle's pilot-input
#: failsafe is off (``vehicle.fs_pilot_input = 0``: no pilot sends MANUAL_CONTROL, and a
#: companion's is ignored; ArduSub's SITL compiles this failsafe out, failsafe.cpp). The
#: demo uses these unless the user's config sets the key (``engage`` must stay "auto").
PILOTLESS: dict[str, Any] = {"mavlink.engage": "auto", "vehicle.fs_pilot_input": 0}


@dataclass
class DistributedRun:
    """What the observer saw, by message type (appended from Zenoh's threads).

    ``*_sources``: the Zenoh session id each plan / command came from (None: unknown),
    parallel to ``plans`` / ``command_log``; ``sessions``: service -> the session ids its
    Health came from (a restarted service has a new one)."""

    truth: dict[int, list[float]] = field(default_factory=dict)
    truth_current: dict[int, list[float]] = field(default_factory=dict)  # m/s, in G
    commands: dict[int, Command] = field(default_factory=dict)
    command_log: list[Command] = field(default_factory=list)  # every Command, in order
    command_sources: list[str | None] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    plan_sources: list[str | None] = field(default_factory=list)
    sessions: dict[str, set[str]] = field(default_factory=dict)
    estimates: list[Estimate] = field(default_factory=list)
    #: when each of ``estimates`` arrived here (monotonic s)
    estimate_arrivals: list[float] = field(default_factory=list)
    power: list[PowerCommand] = field(default_factory=list)
    health: dict[str, Health] = field(default_factory=dict)
    health_log: list[Health] = field(default_factory=list)  # every Health, in order
    #: (monotonic s, service, alive) for every liveliness change the observer saw
    liveliness: list[tuple[float, str, bool]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_truth(self, m: Truth) -> None:
        with self.lock:
            self.truth[m.k] = list(m.state)
            self.truth_current[m.k] = list(m.current)

    def on_command(self, m: Command, source: str | None = None) -> None:
        with self.lock:
            self.commands[m.k] = m
            self.command_log.append(m)
            self.command_sources.append(source)

    def on_commands(self, m: Commands, source: str | None = None) -> None:
        """Record each command of the actuator's Commands message, oldest first."""
        for c in m.commands:
            self.on_command(c, source)

    def on_plan(self, m: Plan, source: str | None = None) -> None:
        with self.lock:
            self.plans.append(m)
            self.plan_sources.append(source)

    def on_estimate(self, m: Estimate) -> None:
        t = now()
        with self.lock:
            self.estimates.append(m)
            self.estimate_arrivals.append(t)

    def on_power(self, m: PowerCommand) -> None:
        with self.lock:
            self.power.append(m)

    def on_health(self, m: Health, source: str | None = None) -> None:
        with self.lock:
            self.health[m.service] = m
            self.health_log.append(m)
            if source is not None:
                self.sessions.setdefault(m.service, set()).add(source)

    def on_peer(self, change: PeerChange) -> None:
        with self.lock:
            self.liveliness.append((now(), change.service, change.alive))

    def own_plans(self) -> tuple[list[Plan], list[Plan]]:
        """Return (the planner's plans, the others) in arrival order: the planner's are
        those from a session its Health came from; all of them while none is known."""
        return _split(self.plans, self.plan_sources, self.sessions.get("planner"))

    def own_commands(self) -> tuple[list[Command], list[Command]]:
        """Return (the actuator's commands, the others), as :meth:`own_plans`."""
        return _split(self.command_log, self.command_sources, self.sessions.get("actuator"))


def _split(
    items: list[Any], sources: list[str | None], own: set[str] | None
) -> tuple[list[Any], list[Any]]:
    """Return (the ``items`` whose source is in ``own``, the others); all are own when
    ``own`` is unknown (no Health from that service: nothing to tell them apart by)."""
    if not own:
        return list(items), []
    mine = [m for m, s in zip(items, sources, strict=True) if s in own]
    return mine, [m for m, s in zip(items, sources, strict=True) if s not in own]


def plan_counts(rec: DistributedRun) -> dict[str, Any]:
    """Return the summary's ``plans``, each count from its source of truth:

    ``planner`` plans from the planner's session(s) (``planner_counters``: the ``solves``
    and ``plans`` its last Health counted); ``applied`` the distinct plan ids of those in
    the actuator's commands; ``refused`` the plans the actuator refused (its Health,
    ``plans_rejected.<kind>``, ``refused_by`` per kind); ``foreign`` plans and
    ``foreign_commands`` from any other session; ``seen`` every decodable plan on the key;
    ``attributed`` whether the planner's session was known (its Health was seen)."""
    own, foreign = rec.own_plans()
    commands, foreign_commands = rec.own_commands()
    own_ids = {p.plan_id for p in own}
    applied = {c.plan_id for c in commands if c.reason == "plan" and c.plan_id in own_ids}
    actuator = rec.health.get("actuator")
    refused = {
        name.split(".", 1)[1]: int(n)
        for name, n in (actuator.counters.items() if actuator else ())
        if name.startswith("plans_rejected.")
    }
    planner = rec.health.get("planner")
    return {
        "seen": len(rec.plans),
        "planner": len(own),
        "applied": len(applied),
        "refused": sum(refused.values()),
        "refused_by": refused,
        "foreign": len(foreign),
        "foreign_commands": len(foreign_commands),
        "attributed": bool(rec.sessions.get("planner")),
        "planner_counters": {k: int(planner.counters.get(k, 0)) for k in ("solves", "plans")}
        if planner
        else {},
    }


def run_config(
    cfg_table: dict[str, Any], policy: str, startup_s: float
) -> tuple[Config, dict[str, Any]]:
    """Return the Config of one distributed run and the keys the demo set: the user's table
    with the policy, the mission clock ``scenario.t0 = now + startup_s``, and, where the
    user's table does not set them, free loopback ports (``bus.ports``, ``bus.router``), a
    free UDP pair for ``mavlink.url`` / ``vehicle.url`` and :data:`PILOTLESS`.

    Raises ConfigError naming the key when the user's table sets one the demo must own:
    ``scenario.t0`` (the demo's mission clock), ``trigger.policy`` other than ``policy``,
    ``mavlink.engage`` other than "auto" (the demo has no pilot), or only one of
    ``mavlink.url`` / ``vehicle.url`` (the demo connects the two ends).
    """
    user = dotted(cfg_table)
    if "scenario.t0" in user:
        raise ConfigError(
            "'scenario.t0' is the demo's own: it starts the mission clock --startup s after "
            "launch for every process; remove it from the config"
        )
    if user.get("trigger.policy", policy) != policy:
        raise ConfigError(
            f"'trigger.policy' = {user['trigger.policy']!r} but the demo runs {policy!r}: "
            "choose the policy with --policy (or leave it out of the config)"
        )
    if user.get("mavlink.engage", "auto") != "auto":
        raise ConfigError(
            f"'mavlink.engage' = {user['mavlink.engage']!r}: the demo has no pilot to arm the "
            'simulated vehicle, so it needs "auto" (remove the key or set it so)'
        )
    urls = [k for k in ("mavlink.url", "vehicle.url") if k in user]
    if len(urls) == 1:
        other = "vehicle.url" if urls[0] == "mavlink.url" else "mavlink.url"
        raise ConfigError(
            f"'{urls[0]}' is set but '{other}' is not: the demo connects simplant's vehicle "
            "to the actuator, so set both ends (or neither: the demo picks a free port)"
        )
    overrides: dict[str, Any] = {"trigger.policy": policy, "scenario.t0": now() + startup_s}
    if not urls:
        udp = free_udp_port()
        overrides |= {
            "mavlink.url": f"udpin:127.0.0.1:{udp}",
            "vehicle.url": f"udpout:127.0.0.1:{udp}",
        }
    ports = peer_port_overrides()
    if any(k.startswith("bus.ports.") for k in user):
        ports = {k: v for k, v in ports.items() if not k.startswith("bus.ports.")}
    if "bus.router.listen" in user:
        ports.pop("bus.router.listen", None)
    overrides |= ports
    camera_keys = ("vision.source", "simplant.stream_rtp", "simplant.stream_rtsp")
    camera_set = any(k in user for k in camera_keys)
    if build_config(cfg_table).simplant.camera_output == "stream" and not camera_set:
        overrides |= stream_port_overrides()  # the user's camera settings stand as they are
    overrides |= {k: v for k, v in PILOTLESS.items() if k not in user}
    return build_config(cfg_table, overrides), overrides


def mission_result(cfg: Config, policy: str, rec: DistributedRun, steps: int) -> MissionResult:
    """Return the record as a MissionResult on the step grid k = 0..steps (true state
    before each step, the control the actuator sent at each step, 1 where a plan of the
    planner began): only the planner's plans and the actuator's commands count
    (:meth:`DistributedRun.own_plans`)."""
    states = np.empty((steps + 1, 4))
    states[0] = cfg.scenario.x_in
    for k in range(1, steps + 1):
        states[k] = rec.truth.get(k, states[k - 1])
    controls = np.zeros((steps, 3))
    sent = {c.k: c for c in rec.own_commands()[0]}
    for k in range(steps):
        c = sent.get(k)
        if c is not None:
            controls[k] = (c.u, c.w, c.r)
    triggered = np.zeros(steps, dtype=int)
    plans = [p for p in rec.own_plans()[0] if 0 <= p.k_start < steps]
    for p in plans:
        triggered[p.k_start] = 1
    t = np.arange(steps + 1, dtype=np.float64) * cfg.scenario.dt
    result = MissionResult(cfg, policy, t, states, controls, triggered)
    result.currents = np.array([rec.truth_current.get(k + 1, [0.0] * 3) for k in range(steps)])
    result.plans = plans

    result.measured = [
        (e.k, np.asarray(e.state, dtype=float)) for e in rec.estimates if e.ok and 0 <= e.k <= steps
    ]
    vision = rec.health.get("vision")
    result.frames = int(vision.counters.get("frames_processed", 0)) if vision else 0
    return result


def awake_windows(rec: DistributedRun) -> list[tuple[float, float]]:
    """Return the intervals (monotonic s) during which the planner had vision awake."""
    windows: list[tuple[float, float]] = []
    start: float | None = None
    for p in sorted(rec.power, key=lambda m: m.stamp):
        if p.state == "awake" and start is None:
            start = p.stamp
        elif p.state == "asleep" and start is not None:
            windows.append((start, p.stamp))
            start = None
    if start is not None:
        windows.append((start, float("inf")))
    return windows


#: The parts of a trigger's wake -> plan latency, in their order (trigger_latency_ms).
TRIGGER_PARTS = (
    "power_rx",
    "frame_wait",
    "decode",
    "detect",
    "pose",
    "vision_other",
    "estimate_rx",
    "solve",
    "planner_other",
)


def trigger_latency_ms(rec: DistributedRun) -> dict[str, Any]:
    """Return the latency figures of the triggers, ms (median, p95, max, n):

    - ``plan``: from the planner's wake to its plan leaving it (frame, estimate, solve);
    - ``plan_after_frame``: the same without the wait for the frame (exposure, render);
    - ``first_control``: from the wake to the first control of that plan leaving the
      actuator. The planner wakes ``planner.wake_lead_s`` before the step so that this
      control leaves at its step start: this figure is about the lead, by design;
    - ``parts``: where ``plan`` goes, per trigger (each part's own median, p95, max):
      ``power_rx`` (the wake command's trip to vision), ``frame_wait``, ``decode``,
      ``detect``, ``pose`` (vision's ``Estimate.timing_ms``), ``vision_other`` (the rest
      of vision's time until its estimate's stamp), ``estimate_rx`` (the estimate's trip,
      to this observer: the planner's peer on the same host), ``solve``
      (``Plan.solve_ms``) and ``planner_other`` (predict, jump gate, candidate, trigger
      rule, checks, the message). Per trigger they add up to ``plan``.
    """
    by_k = {p.k: (p.stamp, p.wake_id) for p in rec.power if p.state == "awake"}
    frame_of = {e.wake_id: e.frame_stamp for e in rec.estimates if e.ok}
    ok_of = {
        e.wake_id: (e, t) for e, t in zip(rec.estimates, rec.estimate_arrivals, strict=True) if e.ok
    }
    plan_ms: list[float] = []
    after_frame_ms: list[float] = []
    first_ms: list[float] = []
    parts: dict[str, list[float]] = {name: [] for name in TRIGGER_PARTS}
    for p in rec.own_plans()[0]:
        if p.k_start not in by_k:
            continue
        t_wake, wake_id = by_k[p.k_start]
        plan_ms.append((p.stamp - t_wake) * 1000.0)
        if wake_id in frame_of:
            after_frame_ms.append((p.stamp - frame_of[wake_id]) * 1000.0)
        if wake_id in ok_of and ok_of[wake_id][0].timing_ms:
            est, arrival = ok_of[wake_id]
            vision = {n: est.timing_ms.get(n, 0.0) for n in TRIGGER_PARTS[:5]}
            vision["vision_other"] = 1e3 * (est.stamp - t_wake) - sum(vision.values())
            vision["estimate_rx"] = 1e3 * (arrival - est.stamp)
            vision["solve"] = p.solve_ms
            vision["planner_other"] = 1e3 * (p.stamp - arrival) - p.solve_ms
            for name, ms in vision.items():
                parts[name].append(ms)
        cmd = rec.commands.get(p.k_start)
        if cmd is not None and cmd.plan_id == p.plan_id:
            first_ms.append((cmd.stamp - t_wake) * 1000.0)

    def stats(v: list[float]) -> dict[str, float]:
        if not v:
            return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
        a = np.asarray(v)
        return {
            "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)),
            "max": float(a.max()),
            "n": len(v),
        }

    return {
        "plan": stats(plan_ms),
        "plan_after_frame": stats(after_frame_ms),
        "first_control": stats(first_ms),
        "parts": {name: stats(v) for name, v in parts.items()},
    }


def camera_summary(cfg: Config, rec: DistributedRun) -> dict[str, Any]:
    """Return the summary's ``camera`` section: how frames reached vision (``transport``:
    "rtp-h264", "rtsp" or "zenoh"), the frames it decoded, the latency from the planner's
    wake to vision's ok estimate (ms, median / p95 / n), and the CPU vision spent asleep and
    awake: ms of CPU per s in each state, the ratio of the two, and ``asleep_cpu_share``,
    the fraction of vision's CPU spent asleep."""
    src = cfg.vision.source
    transport = (
        "rtsp" if src.startswith(("rtsp://", "rtsps://")) else "zenoh" if src == "sim" else
        "rtp-h264" if src.startswith(("rtp://", "sdp:")) else src.split(":", 1)[0]
    )  # fmt: skip
    health = rec.health.get("vision")
    c = health.counters if health is not None else {}
    woke = {p.wake_id: p.stamp for p in rec.power if p.state == "awake" and p.target == "vision"}
    first_ok: dict[int, float] = {}
    for e in rec.estimates:
        if e.ok and e.wake_id in woke and e.wake_id not in first_ok:
            first_ok[e.wake_id] = e.stamp
    lat = np.array([1e3 * (t - woke[w]) for w, t in first_ok.items()])
    # how old the frame of each ok estimate was when its wake began (a stream's newest
    # frame is taken before the wake; < 0: taken during it)
    ages = np.array(
        [
            1e3 * (woke[e.wake_id] - e.frame_stamp)
            for e in rec.estimates
            if e.ok and e.wake_id in woke
        ]
    )
    rate = {
        state: (c.get(f"cpu_ms.{state}", 0) / (c.get(f"wall_ms.{state}", 0) / 1e3))
        if c.get(f"wall_ms.{state}", 0) > 0
        else float("nan")
        for state in ("asleep", "awake")
    }
    cpu_total = c.get("cpu_ms.asleep", 0) + c.get("cpu_ms.awake", 0)
    return {
        "transport": transport,
        "decoded_frames": int(c.get("stream.decoded_frames", 0)),
        "stream_losses": int(c.get("stream.losses", 0)),
        "wake_to_estimate_ms": {
            "median": float(np.median(lat)) if lat.size else float("nan"),
            "p95": float(np.percentile(lat, 95)) if lat.size else float("nan"),
            "n": int(lat.size),
        },
        "frame_age_at_wake_ms": {
            "median": float(np.median(ages)) if ages.size else float("nan"),
            "max": float(ages.max()) if ages.size else float("nan"),
        },
        "cpu_ms_per_s": rate,
        "asleep_to_awake_cpu_rate": rate["asleep"] / rate["awake"]
        if rate["awake"] > 0
        else float("nan"),
        "asleep_cpu_share": c.get("cpu_ms.asleep", 0) / cpu_total if cpu_total else float("nan"),
    }


def estimates_outside_wake(rec: DistributedRun) -> int:
    """Return how many estimates were made from a frame taken while vision was asleep."""
    windows = awake_windows(rec)
    return sum(
        not any(a - 1e-3 <= e.frame_stamp <= b + 1e-3 for a, b in windows) for e in rec.estimates
    )


def _wait_ready(group: ProcessGroup, ready: Path, deadline: float) -> None:
    """Wait until the recorder created ``ready`` (it is subscribed); raise RuntimeError if
    it exits or ``deadline`` (monotonic s) passes first."""
    while not ready.exists():
        if group.poll("recorder") is not None or now() > deadline:
            raise RuntimeError(f"the recorder is not ready: {group.log_tail('recorder', 600)}")
        time.sleep(0.05)


def warm_solver_cache(cfg: Config) -> None:
    """Build the planner's solver generated to C (``mpc.codegen``) into its cache, or find
    it there, in this process before a mission clock is set. The cache key holds the
    compiler's flags, which name this environment's CasADi: a fresh install compiles on
    its first mission (5-10 s on the 2-core machine of docs/performance.md), longer than
    the startup window of a distributed run, and the planner, compiling, came up too late
    for ``scenario.t0``. Found in the cache it costs ~0.2 s. A build that fails only warns
    here: the planner then falls back as it would alone (services/planner/codegen.py)."""
    if not cfg.mpc.codegen:
        return
    from services.planner.ocp import OcpSolver  # heavy: CasADi; only where a mission runs

    try:
        OcpSolver(cfg)
    except Exception as exc:  # the planner meets it too, and says so in its own log
        log.warning("the planner's solver could not be built ahead: %s", exc)


def run_distributed(
    cfg_table: dict[str, Any],
    out: Path,
    policy: str,
    *,
    duration_s: float | None = None,
    startup_s: float = 8.0,
    stop: threading.Event | None = None,
    recording: bool = True,
    viewer_url: str | None = None,
    record: DistributedRun | None = None,
    during: Callable[[ProcessGroup, float], Collection[str]] | None = None,
    service_env: Mapping[str, Mapping[str, str]] | None = None,
) -> dict[str, Any]:
    """Run one distributed mission and return its summary (also written by the caller).

    ``cfg_table`` is the user's TOML table (merged over the defaults); ``out`` receives
    ``config.toml`` and ``logs/``. With ``recording`` (or a ``viewer_url`` to stream to)
    the topside recorder runs as a fifth process, started first, and writes
    ``out/recording.rrd``; its counts go into the summary's ``recorder``.
    ``record``: the observer's record to fill (the caller keeps it; a new one otherwise).
    ``during`` (fault injection, tests): called about every 0.1 s of the mission with the
    process group and the mission time (s after step 0); it returns the names of the
    services it has taken down on purpose, which do not count as died.
    ``service_env``: extra environment variables by service name (tests: the clock of
    another host, tests/clockshift).
    Raises RuntimeError when a service fails to start or dies during the mission.
    """
    out.mkdir(parents=True, exist_ok=True)
    warm_solver_cache(run_config(cfg_table, policy, startup_s)[0])  # before the clock is set
    cfg, overrides = run_config(cfg_table, policy, startup_s)
    duration = duration_s or cfg.scenario.duration_s
    steps = round(duration / cfg.scenario.dt)
    table = merge_tables(cfg_table, nested(overrides))
    cfg_path = write_toml(out / "config.toml", table)
    stop = stop or threading.Event()
    rec = record if record is not None else DistributedRun()
    observer = open_session(cfg, "launcher", alive=False)
    vid = cfg.bus.vehicle_id
    try:
        observer.subscribe(keys.truth_key(vid), Truth, rec.on_truth)
        observer.subscribe_with_source(keys.command_key(vid), Commands, rec.on_commands)
        observer.subscribe_with_source(keys.plan_key(vid), Plan, rec.on_plan)
        observer.subscribe(keys.estimate_key(vid), Estimate, rec.on_estimate)
        observer.subscribe(keys.power_key(vid), PowerCommand, rec.on_power)
        observer.subscribe_with_source(keys.health_pattern(vid), Health, rec.on_health)
        observer.watch_liveliness(None, rec.on_peer)
        env = service_env or {}
        specs = [ServiceSpec(n, env=env.get(n, {})) for n in SERVICES]
        rrd = out / "recording.rrd"
        if recording or viewer_url:
            argv = [sys.executable, "-m", "services.recorder", "--config", str(cfg_path)]
            argv += ["--rrd", str(rrd)] if recording else ["--stats", f"{rrd}.stats.json"]
            argv += ["--connect", viewer_url] if viewer_url else []
            argv += ["--ready", str(out / "logs" / "recorder.ready")]
            specs.insert(0, ServiceSpec("recorder", argv=argv))
            (out / "logs" / "recorder.ready").unlink(missing_ok=True)
        names = [s.name for s in specs]
        group = ProcessGroup(specs, config=cfg_path, log_dir=out / "logs")
        with group:
            group.start()
            if "recorder" in names:
                _wait_ready(group, out / "logs" / "recorder.ready", cfg.scenario.t0 - 0.2)
            group.wait_alive(
                observer, timeout=max(1.0, cfg.scenario.t0 - now() - 0.2), names=SERVICES
            )
            while now() < cfg.scenario.t0 and not stop.is_set():
                time.sleep(min(0.05, max(0.0, cfg.scenario.t0 - now())))
            cpu_start = {n: group.cpu_seconds(n) for n in names}
            t_end = cfg.scenario.t0 + (steps + 1) * cfg.scenario.dt + 0.3
            died: list[str] = []
            while now() < t_end and not stop.is_set():
                down = set(during(group, now() - cfg.scenario.t0)) if during else set()
                died = [n for n in names if n not in down and group.poll(n) is not None]
                if died:
                    break
                time.sleep(0.1)
            cpu_mission = {n: group.cpu_seconds(n) - cpu_start[n] for n in names}
            results = group.stop()
        if died:
            tails = "; ".join(f"{n}: {group.log_tail(n, 600)}" for n in died)
            raise RuntimeError(f"service(s) {', '.join(died)} exited during the mission: {tails}")
    finally:
        observer.close()
    with rec.lock:
        result = mission_result(cfg, policy, rec, steps)
        summary = build_summary(result)
        simplant = rec.health.get("simplant")
        vision = rec.health.get("vision")
        sim_counters = simplant.counters if simplant else {}
        summary.update(
            {
                "distributed": True,
                "t0": cfg.scenario.t0,
                "vision_frames": result.frames,
                "frames_rendered": int(sim_counters.get("frames_rendered", 0)),
                "frames_while_asleep": int(vision.counters.get("frames_while_asleep", 0))
                if vision
                else 0,
                "mavlink_commands": int(sim_counters.get("vehicle.setpoints", 0))
                + int(sim_counters.get("vehicle.manual_controls", 0)),
                "commands_sent": len({c.k for c in rec.own_commands()[0]}),
                "neutral_commands": sum(
                    c.neutral for c in {c.k: c for c in rec.own_commands()[0]}.values()
                ),
                "plans": plan_counts(rec),
                "truth_steps": len(rec.truth),
                "estimates": len(rec.estimates),
                "estimates_ok": sum(e.ok for e in rec.estimates),
                "wakes": sum(p.state == "awake" for p in rec.power),
                "cpu_s": cpu_mission,
                "cpu_total_s": {name: r.cpu_s for name, r in results.items()},
                "estimates_outside_wake": estimates_outside_wake(rec),
                "camera": camera_summary(cfg, rec),
                "trigger_latency_ms": trigger_latency_ms(rec),
                "exit_codes": {name: r.returncode for name, r in results.items()},
            }
        )
    stats = Path(f"{rrd}.stats.json")
    if "recorder" in names and stats.exists():
        summary["recorder"] = json.loads(stats.read_text()) | {
            "rrd_bytes": rrd.stat().st_size if rrd.exists() else 0
        }
    return summary
