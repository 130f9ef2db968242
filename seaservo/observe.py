"""Watch a deployed mission from one host and summarise it (``python -m seaservo.observe``).

Owns: a client session to this host's router that records what the services publish
(truth, plans with their arrival time here, commands, estimates, power commands, health)
from ``scenario.t0`` for ``--duration`` s, and the summary of it: the same fields as
``seaservo demo`` (converged, final error, violations, solves) plus what a tether
changes: trigger latency (a plan's arrival here minus the planner's wake command that
started it: wake, frame, estimate, solve, plan, across the tether twice), transport time
(arrival minus the plan's stamp), plan margin (start of the plan's first step minus its
arrival; < 0: late), plans lost (plan ids that never arrived) and commands by reason.
Latencies compare stamps of two hosts: their monotonic clocks must be one (network
namespaces of one machine), else only the margin is meaningful. Written as JSON to ``--out``.

Run it on the vehicle (where the actuator is) to see what the vehicle got.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.bus import open_session
from common.clock import now
from common.config import Config, load_config
from common.messages import Command, Estimate, Health, Plan, PowerCommand, Truth
from seaservo.demo import DistributedRecord, mission_result
from seaservo.report import _jsonable, build_summary

__all__ = ["ObservedRecord", "main", "observe", "tether_figures"]


@dataclass
class ObservedRecord(DistributedRecord):
    """A :class:`DistributedRecord` that also keeps each plan's arrival time (monotonic s)."""

    plan_arrivals: list[float] = field(default_factory=list)

    def on_plan(self, m: Plan) -> None:
        """Record the plan and when it arrived here."""
        t = now()
        with self.lock:
            self.plans.append(m)
            self.plan_arrivals.append(t)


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


def tether_figures(cfg: Config, rec: ObservedRecord) -> dict[str, Any]:
    """Return the figures a tether changes (trigger latency, plans lost, late plans,
    neutral commands by reason), times in s."""
    t0, dt = cfg.scenario.t0, cfg.scenario.dt
    pairs = list(zip(rec.plans, rec.plan_arrivals, strict=True))
    wakes = sorted(p.stamp for p in rec.power if p.state == "awake")
    trig = []
    for plan, t in pairs:
        i = bisect.bisect_right(wakes, plan.stamp)
        if i:
            trig.append(t - wakes[i - 1])
    transport = [t - p.stamp for p, t in pairs]
    margin = [t0 + p.k_start * dt - t for p, t in pairs]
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


def observe(cfg: Config, duration_s: float, *, wait_for: list[str], wait_s: float) -> dict:
    """Record the mission from ``scenario.t0`` for ``duration_s`` s; return its summary.

    Waits up to ``wait_s`` s for the liveliness of ``wait_for`` first (RuntimeError if
    they do not all appear).
    """
    if cfg.scenario.t0 < 0:
        raise RuntimeError("observe needs scenario.t0 (the mission clock) in the config")
    rec = ObservedRecord()
    vid = cfg.bus.vehicle_id
    steps = round(duration_s / cfg.scenario.dt)
    with open_session(cfg, "observer", alive=False) as bus:
        bus.subscribe(keys.truth_key(vid), Truth, rec.on_truth)
        bus.subscribe(keys.command_key(vid), Command, rec.on_command)
        bus.subscribe(keys.plan_key(vid), Plan, rec.on_plan)
        bus.subscribe(keys.estimate_key(vid), Estimate, rec.on_estimate)
        bus.subscribe(keys.power_key(vid), PowerCommand, rec.on_power)
        bus.subscribe(keys.health_pattern(vid), Health, rec.on_health)
        alive = bus.wait_alive(wait_for, timeout=wait_s)
        if not alive:
            missing = sorted(set(wait_for) - bus.alive_services())
            raise RuntimeError(f"not alive after {wait_s} s: {missing}")
        t_end = cfg.scenario.t0 + (steps + 1) * cfg.scenario.dt + 0.5
        while now() < t_end:
            time.sleep(min(0.2, max(0.0, t_end - now())))
        time.sleep(1.2)  # one more Health period
    with rec.lock:
        result = mission_result(cfg, cfg.trigger.policy, rec, steps)
        summary = build_summary(result)
        summary.update(tether_figures(cfg, rec))
        summary["truth_steps"] = len(rec.truth)
        summary["commands_sent"] = len(rec.commands)
        summary["neutral_commands"] = sum(c.neutral for c in rec.commands.values())
    return summary


def main(argv: list[str] | None = None) -> int:
    """Observe and write the summary JSON; return 0, or 1 when the services never came up."""
    parser = argparse.ArgumentParser(prog="python -m seaservo.observe", description=__doc__)
    parser.add_argument("--config", required=True, help="the run config (with scenario.t0)")
    parser.add_argument("--duration", type=float, required=True, help="mission time, s")
    parser.add_argument("--out", required=True, help="summary JSON file")
    parser.add_argument("--wait-for", default="", help="comma-separated services to wait for")
    parser.add_argument("--wait", type=float, default=30.0, help="seconds to wait for them")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    wait_for = [s for s in args.wait_for.split(",") if s]
    try:
        summary = observe(cfg, args.duration, wait_for=wait_for, wait_s=args.wait)
    except RuntimeError as exc:
        print(f"observe: {exc}", file=sys.stderr)
        return 1
    Path(args.out).write_text(json.dumps(_jsonable(summary), indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
