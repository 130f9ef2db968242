"""Watch a deployed mission from one host: its status as it flies, its end, its summary.

Owns :class:`MissionMonitor`, what the launcher (``seaservo launch``) and ``seaservo status``
know of a mission from what the services publish on
this host's router: truth (only a simulated vehicle publishes it), plans with their
arrival time here, commands, estimates, power commands, vehicle status and every
service's health. From it:

- the mission step, the same on every host without a shared clock: with ``scenario.t0``
  set (one clock for every process), the step of this host's clock; else the step of the
  actuator's latest command (its clock comes from the first plan it accepted) counted
  from the first step it flew on a plan, which is when the mission begins for the
  vehicle (the planner's clock may have started long before: the planner starts it when
  it is ready, whether the vehicle is up or not);
- :meth:`MissionMonitor.status_line`: step, error, triggers, open-loop steps left, vehicle
  state, refusals of the routers;
- :meth:`MissionMonitor.ended`: the mission has flown ``scenario.duration_s``;
- :meth:`MissionMonitor.summary`: what the system itself knows (the estimate's error
  against ``x_d``, solves, open-loop stretches, commands by reason, the vehicle's state,
  alarms) and, only when a simulated vehicle published its truth, the same ground-truth
  fields as ``seaservo demo`` (converged, final error, violations), plus what a tether
  changes: trigger latency (a plan's stamp minus the planner's wake command that started
  it: one clock), transport time (each plan's arrival minus its stamp taken to this
  host's clock by a PeerClock: the trip above the fastest plan's), plan margin (start of
  the plan's first step minus its arrival; < 0: late; only with a shared ``scenario.t0``),
  plans lost and commands by reason. Without ``scenario.t0`` the truth carries the steps
  of simplant's own clock, put on the mission's by one shift (its typical arrival here),
  and the estimates are placed by their arrival here.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from common import keys
from common.bus import Bus
from common.clock import PeerClock, now
from common.config import Config
from common.messages import (
    Command,
    Commands,
    Estimate,
    Health,
    Plan,
    PowerCommand,
    Truth,
    VehicleStatus,
)
from seaservo.demo import DistributedRun, mission_result
from seaservo.report import build_summary

__all__ = ["MissionMonitor", "ObservedRun", "tether_figures"]

#: Seconds of mission at the end over which the settled error is averaged.
SETTLE_S = 5.0


@dataclass
class ObservedRun(DistributedRun):
    """A :class:`DistributedRun` that also keeps when plans and commands arrived here
    (monotonic s) and the latest vehicle status; of Health and Command only the latest
    per service / step are kept (a launcher may run for hours before its mission)."""

    plan_arrivals: list[float] = field(default_factory=list)
    command_arrivals: dict[int, float] = field(default_factory=dict)
    truth_arrivals: list[tuple[float, int, list[float]]] = field(default_factory=list)
    estimate_arrivals: list[float] = field(default_factory=list)
    first_plan_step: int | None = None  # the first step the actuator commanded from a plan
    status: VehicleStatus | None = None

    def on_truth(self, m: Truth) -> None:
        """Record the true state of step ``m.k`` and when it arrived here."""
        t = now()
        with self.lock:
            self.truth[m.k] = list(m.state)
            self.truth_arrivals.append((t, m.k, list(m.state)))

    def on_estimate(self, m: Estimate) -> None:
        """Record the estimate and when it arrived here."""
        t = now()
        with self.lock:
            self.estimates.append(m)
            self.estimate_arrivals.append(t)

    def on_plan(self, m: Plan, source: str | None = None) -> None:
        """Record the plan (and the session it came from) and when it arrived here."""
        t = now()
        with self.lock:
            self.plans.append(m)
            self.plan_sources.append(source)
            self.plan_arrivals.append(t)

    def on_command(self, m: Command, source: str | None = None) -> None:
        """Record the command of step ``m.k`` and when it arrived here."""
        t = now()
        with self.lock:
            self.commands[m.k] = m
            self.command_arrivals.setdefault(m.k, t)
            if m.reason == "plan" and m.k >= 0 and self.first_plan_step is None:
                self.first_plan_step = m.k

    def on_health(self, m: Health, source: str | None = None) -> None:
        """Keep the latest Health of each service (and the sessions it came from)."""
        with self.lock:
            self.health[m.service] = m
            if source is not None:
                self.sessions.setdefault(m.service, set()).add(source)

    def own_commands(self) -> tuple[list[Command], list[Command]]:
        """Return (the latest command of each step, []): only those are kept here (the
        caller holds ``lock``, as for every read of the record)."""
        return list(self.commands.values()), []

    def on_status(self, m: VehicleStatus) -> None:
        """Keep the latest vehicle status."""
        with self.lock:
            self.status = m


def _stats(values: list[float]) -> dict[str, float]:
    """Return median / p95 / max of ``values`` (NaN when empty)."""
    if not values:
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "n": 0}
    a = np.asarray(values, dtype=float)
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
        "n": len(values),
    }


def tether_figures(cfg: Config, rec: ObservedRun, t0: float | None = None) -> dict[str, Any]:
    """Return the figures a tether changes (trigger latency: the planner's wake command to
    its plan, on the planner's clock; plan transport above the fastest plan's; plans
    lost, late plans, neutral commands by reason), times in s. ``t0``: step 0 on this host's clock
    (default ``scenario.t0``); the plan margins are NaN without one."""
    t0 = cfg.scenario.t0 if t0 is None else t0
    dt = cfg.scenario.dt
    pairs = list(zip(rec.plans, rec.plan_arrivals, strict=True))
    wakes = sorted(p.stamp for p in rec.power if p.state == "awake")
    trig = []  # both stamps the planner's: one clock, whichever host this is
    for plan, _ in pairs:
        i = bisect.bisect_right(wakes, plan.stamp)
        if i:
            trig.append(plan.stamp - wakes[i - 1])
    # The planner's stamps taken to this host's clock by their arrivals (a PeerClock over
    # the whole mission): each plan's transport above the fastest one's, right across
    # hosts whose clocks differ by days.
    clock = PeerClock(window_s=math.inf, max_samples=max(1, len(pairs)))
    for plan, t in pairs:
        clock.observe(plan.stamp, t)
    transport = []
    for plan, t in pairs:
        made = clock.to_local(plan.stamp)
        if made is not None:
            transport.append(t - made)
    margin = [t0 + p.k_start * dt - t for p, t in pairs] if t0 >= 0 else []
    ids = sorted({p.plan_id for p in rec.plans})
    planner = rec.health.get("planner")
    published = int(planner.counters.get("plans", 0)) if planner else 0
    lost = (ids[-1] - ids[0] + 1 - len(ids)) if ids else 0
    actuator = rec.health.get("actuator")
    reasons = Counter(c.reason for c in rec.commands.values())
    return {
        "trigger_latency_s": _stats(trig),
        "plan_transport_s": _stats(transport),
        "plan_margin_s": _stats(margin),
        "plans_received": len(ids),
        "plans_published": published,
        "plans_lost": lost,
        "plans_late": sum(m < 0 for m in margin),
        "command_reasons": dict(reasons),
        "planner_counters": dict(planner.counters) if planner else {},
        "actuator_counters": dict(actuator.counters) if actuator else {},
    }


def _router_refusals(health: dict[str, Health]) -> dict[str, int]:
    """Return the refusals counted by the routers' Health (``router-<role>``), by router."""
    out = {}
    for name, h in health.items():
        if name.startswith("router-"):
            c = h.counters
            out[name] = int(c.get("tls_refused", 0) + c.get("acl_unlisted", 0))
            out[name] += int(c.get("acl_denied", 0))
    return out


def _truth_on_mission_steps(
    arrivals: list[tuple[float, int, list[float]]], start: float, dt: float
) -> dict[int, list[float]]:
    """Return the truth on the mission's steps (k = 0 at ``start``, monotonic s here).

    ``arrivals``: (arrival time here, simplant's own step k, state). Simplant's steps are
    taken to the mission's by one offset per run of its clock (a new run where its k goes
    back: a restart), the median of (its k - the step of the arrival): binning each arrival
    alone would put two truths in one step and none in the next whenever the tether or the
    load delays one more than the other.
    """
    runs: list[list[tuple[float, int, list[float]]]] = []
    for a in arrivals:
        if not runs or a[1] <= runs[-1][-1][1]:
            runs.append([])
        runs[-1].append(a)
    out: dict[int, list[float]] = {}
    for run in runs:
        off = int(np.median([k - math.floor((t - start) / dt) for t, k, _ in run]))
        for _, k, state in run:
            out[k - off] = state
    return out


class MissionMonitor:
    """What this host sees of the mission (see the module docstring).

    ``cfg``: the run config (``scenario.dt``, ``duration_s``, ``x_d``, ``t0``). Call
    :meth:`attach` with an open session; the other methods may be called from any thread.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.rec = ObservedRun()
        self.steps = round(cfg.scenario.duration_s / cfg.scenario.dt)
        self.started_at = now()

    def attach(self, bus: Bus) -> None:
        """Subscribe ``bus`` to the mission's topics (not the camera frames)."""
        vid = self.cfg.bus.vehicle_id
        rec = self.rec
        bus.subscribe(keys.truth_key(vid), Truth, rec.on_truth)
        bus.subscribe(keys.command_key(vid), Commands, rec.on_commands)
        bus.subscribe_with_source(keys.plan_key(vid), Plan, rec.on_plan)
        bus.subscribe(keys.estimate_key(vid), Estimate, rec.on_estimate)
        bus.subscribe(keys.power_key(vid), PowerCommand, rec.on_power)
        bus.subscribe_with_source(keys.health_pattern(vid), Health, rec.on_health)
        bus.subscribe(keys.status_key(vid), VehicleStatus, rec.on_status)

    # -- the mission clock -------------------------------------------------------------

    def shared_clock(self) -> bool:
        """Return True when every process has ``scenario.t0`` (one clock, one host)."""
        return self.cfg.scenario.t0 >= 0

    def k0(self) -> int | None:
        """Return the actuator's step at which the mission began (0 with a shared clock;
        else the first step it commanded from a plan; None before that)."""
        if self.shared_clock():
            return 0
        with self.rec.lock:
            return self.rec.first_plan_step

    def t0(self) -> float | None:
        """Return the actuator's step 0 on this host's monotonic clock (s): ``scenario.t0``,
        else estimated from the arrival of its commands (each is sent at its step's start:
        the earliest-arriving one bounds it from above, late by the transport), else None."""
        if self.shared_clock():
            return self.cfg.scenario.t0
        dt = self.cfg.scenario.dt
        with self.rec.lock:
            starts = [t - k * dt for k, t in self.rec.command_arrivals.items() if k >= 0]
        return min(starts) if starts else None

    def step(self) -> int | None:
        """Return the running mission step (see the module docstring); None before step 0."""
        k0 = self.k0()
        if k0 is None:
            return None
        if self.shared_clock():
            k = math.floor((now() - self.cfg.scenario.t0) / self.cfg.scenario.dt)
            return k if k >= 0 else None
        with self.rec.lock:
            ks = [k for k in self.rec.commands if k >= 0]
        return max(ks) - k0 if ks else None

    def ended(self) -> bool:
        """Return True once the mission has flown ``scenario.duration_s`` (the step after its
        last has begun, so that the truth of the final step is in)."""
        k = self.step()
        return k is not None and k > self.steps

    def mission_record(self) -> DistributedRun:
        """Return the record on the mission's steps 0, 1, ...: as recorded with a shared
        clock; else commands and plans shifted by :meth:`k0`, estimates placed by their
        arrival here (the step of the actuator's clock they arrived in), truth on its own
        steps shifted to the step it typically arrived in (:func:`_truth_on_mission_steps`)."""
        rec = self.rec
        k0, t0 = self.k0(), self.t0()
        with rec.lock:
            if self.shared_clock() or k0 is None or t0 is None:
                return rec
            dt = self.cfg.scenario.dt
            start = t0 + k0 * dt
            out = ObservedRun()
            out.health = dict(rec.health)
            out.sessions = {name: set(ids) for name, ids in rec.sessions.items()}
            out.power = list(rec.power)
            out.commands = {k - k0: c for k, c in rec.commands.items() if k >= k0}
            kept = [
                (p, s) for p, s in zip(rec.plans, rec.plan_sources, strict=True) if p.k_start >= k0
            ]
            out.plans = [msgspec.structs.replace(p, k_start=p.k_start - k0) for p, _ in kept]
            out.plan_sources = [s for _, s in kept]
            for k, state in _truth_on_mission_steps(rec.truth_arrivals, start, dt).items():
                if k >= 0:
                    out.truth[k] = state
            for e, t in zip(rec.estimates, rec.estimate_arrivals, strict=True):
                k = math.floor((t - start) / dt)
                if k >= 0:
                    out.estimates.append(msgspec.structs.replace(e, k=k))
            return out

    # -- what it says ------------------------------------------------------------------

    def _error(self, x: list[float]) -> float:
        """Return ||x - x_d|| (m and rad mixed, as the summary's errors)."""
        return float(np.linalg.norm(np.asarray(x, dtype=float) - self.cfg.scenario.x_d))

    def status_line(self) -> str:
        """Return one line: step, error (estimate; truth when published), solves, open-loop
        steps left, the vehicle's state, the routers' refusals."""
        k, k0 = self.step(), self.k0() or 0
        dt = self.cfg.scenario.dt
        rec = self.rec
        with rec.lock:
            est = next((e for e in reversed(rec.estimates) if e.ok), None)
            truth_k = max(rec.truth) if rec.truth else None
            truth = rec.truth[truth_k] if truth_k is not None else None
            plan = rec.plans[-1] if rec.plans else None
            planner = rec.health.get("planner")
            actuator = rec.health.get("actuator")
            status = rec.status
            refusals = _router_refusals(rec.health)
            seen_plans = len(rec.plans)
        parts = []
        if k is None:
            parts.append(f"waiting for step 0 (mission of {self.steps} steps)")
        else:
            parts.append(f"step {k}/{self.steps} ({k * dt:.1f} s)")
        if est is not None:
            parts.append(f"error {self._error(est.state):.3f} m (estimate)")
        else:
            parts.append("no estimate yet")
        if truth is not None:
            parts.append(f"{self._error(truth):.3f} m (truth)")
        solves = int(planner.counters.get("solves", seen_plans)) if planner else seen_plans
        parts.append(f"solves {solves}")
        if plan is not None and k is not None:
            left = plan.k_start + plan.d_i - (k + k0)
            parts.append(f"open loop {max(0, left)} steps left (plan {plan.plan_id})")
        if status is not None:
            link = "link ok" if status.link_ok else f"LINK LOST {status.heartbeat_age_s:.0f} s"
            armed = "armed" if status.armed else "disarmed"
            engaged = "engaged" if status.engaged else "not engaged (the pilot's)"
            parts.append(f"vehicle {armed} {status.mode}, {engaged}, {link}")
        else:
            parts.append("vehicle: no status")
        if actuator is not None:
            alarms = f" ({'; '.join(actuator.alarms)})" if actuator.alarms else ""
            parts.append(f"actuator {actuator.state}{alarms}")
        if refusals:
            parts.append("refused " + ", ".join(f"{n} {c}" for n, c in sorted(refusals.items())))
        return " | ".join(parts)

    def summary(self, *, ended: bool, failed: bool = False) -> dict[str, Any]:
        """Return the mission's summary (see the module docstring); ``ended``: it flew its
        duration (else it was stopped before, or never began; ``failed``: by a service that
        gave up)."""
        cfg = self.cfg
        dt = cfg.scenario.dt
        k_last, t0, k0 = self.step(), self.t0(), self.k0()
        mrec = self.mission_record()
        with self.rec.lock:  # mrec may be self.rec
            steps = self.steps if ended else max(0, min(self.steps, k_last or 0))
            ok = [e for e in mrec.estimates if e.ok and 0 <= e.k <= steps]
            errs = [(e.k, self._error(e.state)) for e in ok]
            settle = [err for kk, err in errs if kk >= steps - round(SETTLE_S / dt)]
            settled = float(np.mean(settle)) if settle else math.nan
            plans = [p for p in mrec.own_plans()[0] if 0 <= p.k_start < max(steps, 1)]
            status = self.rec.status
            out: dict[str, Any] = {
                "ended": "duration" if ended else ("failed" if failed else "stopped"),
                "steps": steps,
                "duration_s": cfg.scenario.duration_s,
                "policy": cfg.trigger.policy,
                "ground_truth": bool(mrec.truth),
                "first_step": k0,
                "estimate": {
                    "n": len(errs),
                    "final_error": errs[-1][1] if errs else math.nan,
                    "settled_error": settled,
                    "converged": bool(settle) and settled <= cfg.scenario.tolerance_m,
                },
                "solves_seen": len(plans),
                "triggers": [p.k_start for p in plans],
                "open_loop_steps": [p.d_i for p in plans],
                "solve_ms_seen": _stats([p.solve_ms for p in plans]),
                "commands_sent": sum(0 <= k < steps for k in mrec.commands),
                "neutral_commands": sum(
                    c.neutral for k, c in mrec.commands.items() if 0 <= k < steps
                ),
                "truth_steps": sum(0 <= k <= steps for k in mrec.truth),
                "vehicle": {
                    "armed": status.armed,
                    "engaged": status.engaged,
                    "mode": status.mode,
                    "link_ok": status.link_ok,
                    "depth": status.depth,
                }
                if status is not None
                else None,
                "health": {
                    name: {"state": h.state, "alarms": list(h.alarms)}
                    for name, h in sorted(self.rec.health.items())
                },
                "router_counters": {
                    name: dict(h.counters)
                    for name, h in sorted(self.rec.health.items())
                    if name.startswith("router-")
                },
                "t0_local": t0,
            }
            if mrec.truth and steps > 0:
                result = mission_result(cfg, cfg.trigger.policy, mrec, steps)
                out.update(build_summary(result))
            out.update(tether_figures(cfg, self.rec, t0 if t0 is not None else -1.0))
        return out
