"""Benchmark: the actuator service's per-step work without the wait for the step.

One step = look up the step's control in the :class:`PlanBuffer` (and forget the past),
send it through the :class:`LoggingLink`, build the :class:`Command` and, every
``actuator.command_batch`` steps, publish them in a :class:`Commands` message on a real
Zenoh session (loopback, with one subscriber in this process so the put is not
short-cut). MAVLink's own ``send_velocity`` cost is in ``bench.bench_actuator``.
Run ``python -m bench.bench_actuator_step``; ``run()`` returns the figures (µs).
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Any

from common import keys
from common.bus import open_session
from common.config import build_config
from common.messages import Commands, Plan
from seaservo.procs import peer_port_overrides
from services.actuator.link import LoggingLink
from services.actuator.service import ActuatorService


def run(n: int = 3000) -> dict[str, Any]:
    """Return the median / p95 / max (µs) of ``n`` actuator steps, and the target."""
    cfg = build_config(None, peer_port_overrides() | {"actuator.link": "log", "scenario.t0": 0.0})
    bus = open_session(cfg, "actuator")
    got = [0]
    bus.subscribe(
        keys.command_key(cfg.bus.vehicle_id),
        Commands,
        lambda m: got.__setitem__(0, got[0] + len(m.commands)),
    )
    try:
        service = ActuatorService(cfg, bus, LoggingLink(cfg.limits))
        controls = [[0.1 * ((j % 5) - 2) / 2, 0.05, -0.1] for j in range(n + 10)]
        plans = [
            Plan(stamp=0.0, k=k0, plan_id=i, k_start=k0, dt=cfg.scenario.dt,
                 controls=controls[k0 : k0 + 20], d_i=20, solve_ms=1.0, status="optimal", J=0.1)
            for i, k0 in enumerate(range(0, n, 20))
        ]  # fmt: skip
        times: list[float] = []
        for k in range(n):
            if k % 20 == 0:
                service.buffer.accept(plans[k // 20], k)
            t0 = time.perf_counter_ns()
            service._send_step(k)
            times.append((time.perf_counter_ns() - t0) * 1e-3)
        times.sort()
        time.sleep(0.2)
        return {
            "steps": n,
            "step_median_us": statistics.median(times),
            "step_p95_us": times[int(0.95 * (n - 1))],
            "step_max_us": times[-1],
            "target_median_us": 100.0,
            "commands_received": got[0],
        }
    finally:
        bus.close()


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
