"""Two hosts' clocks on one machine: the distributed mission with the vehicle's processes
(simplant, vision, actuator) reading their clocks shifted (tests/clockshift: their
``time.monotonic`` and ``time.time`` as another host's), the planner on the true ones.

The demo hands every process the same mission clock ``scenario.t0``; read on a clock
0.4 s ahead it is step 0 0.4 s earlier for the vehicle's processes: what
``seaservo launch --start-at`` gives two hosts whose wall clocks are 0.4 s apart. The
actuator must see it at the first plan and refuse every plan (kind "clock", an alarm
naming the offset), so that no plan ever runs at a wrong step: the vehicle is held
neutral. (The same hosts with ``t0 < 0``, the shipped role configs, fly: the actuator then
takes the planner's step clock; tests/test_deploy_netns.py flies that across two network
namespaces with clocks two days apart.)
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from common.config import default_config
from seaservo.demo import DistributedRun, run_distributed

CLOCKSHIFT = Path(__file__).resolve().parent / "clockshift"
VEHICLE = ("simplant", "vision", "actuator")
SHIFT_S = 0.4


def test_a_shared_start_read_on_clocks_04_s_apart_is_refused_and_nothing_moves(
    tmp_path: Path,
) -> None:
    env = {"PYTHONPATH": str(CLOCKSHIFT), "SEASERVO_TEST_CLOCK": f"mono={SHIFT_S},wall={SHIFT_S}"}
    rec = DistributedRun()
    summary = run_distributed({}, tmp_path, "selftriggered", duration_s=10.0, recording=False,
                              record=rec, service_env=dict.fromkeys(VEHICLE, env))  # fmt: skip
    cfg = default_config()
    with rec.lock:
        commands = list(rec.command_log)
        actuator = rec.health["actuator"]
        health = [h for h in rec.health_log if h.service == "actuator"]
        plans = list(rec.plans)
        truth = dict(rec.truth)
    counters = actuator.counters
    print(
        f"plans published {len(plans)}, refused as on another step clock "
        f"{counters.get('plans_rejected.clock', 0)}; commands by reason "
        f"{ {r: sum(c.reason == r for c in commands) for r in {c.reason for c in commands}} }"
    )
    print("the actuator's alarm:", [a for h in health for a in h.alarms][-1:])
    assert len(plans) >= 5, "the planner did not plan"
    # every plan refused at the actuator, none commanded: the vehicle stays neutral
    assert counters.get("plans", 0) == 0, counters
    assert counters.get("plans_rejected.clock", 0) >= len(plans) - 2, counters
    assert not [c for c in commands if c.reason == "plan" or not c.neutral]
    # ... and moves no more than the current and the sway carry it (0.03 m/s for 10 s)
    moved = max(math.dist(s[:3], cfg.scenario.x_in[:3]) for s in truth.values())
    d = cfg.disturbance
    assert moved <= (d.current_bar + d.sway_bar) * 10.5, moved
    # the alarm names the offset the actuator measured (the planner's steps start later)
    alarms = [a for h in health for a in h.alarms if a.startswith("mission clock")]
    assert alarms, [h.alarms for h in health[-3:]]
    said = re.search(r"starts ([0-9.]+) s after ours", alarms[-1])
    assert said is not None and float(said[1]) == pytest.approx(SHIFT_S, abs=0.02), alarms[-1]
    assert any(h.state == "degraded" for h in health)
    assert summary["max_input_violation"] == 0.0
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
