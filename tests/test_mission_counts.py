"""Counts from the source of truth: a foreign publisher on the loopback mesh puts
decodable plans on the plan key during a distributed mission; the summary still counts
the planner's solves from its own session, plans applied from the actuator's commands, and
reports the foreign plans and those the actuator refused apart (docs/failure-modes.md)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from common import keys
from common.bus import Bus, open_session
from common.clock import now
from common.config import build_config
from common.messages import Plan
from seaservo.demo import DistributedRun, run_distributed
from seaservo.procs import free_tcp_ports, nested, peer_port_overrides

DURATION = 15.0
#: foreign plans put on the plan key, at most one per 0.1 s hook call
FOREIGN = 60


class ForeignPlans:
    """A ``during`` hook: from its own Zenoh session, every call from 2 s of mission time
    on puts one decodable plan on the plan key that the actuator must refuse (steps long
    past, or controls outside the box (9)); it takes no service down."""

    def __init__(self, bus: Bus, vid: str) -> None:
        self.bus, self.key, self.sent = bus, keys.plan_key(vid), 0

    def __call__(self, _group: Any, t_mission: float) -> set[str]:
        if t_mission >= 2.0 and self.sent < FOREIGN:
            past = self.sent % 2 == 0
            self.bus.publish(
                self.key,
                Plan(stamp=now(), k=0, plan_id=10**6 + self.sent, k_start=0 if past else 10**6,
                     dt=0.15, controls=[[0.1 if past else 5.0, 0.0, 0.0]] * 3, d_i=3,
                     solve_ms=1.0, status="optimal", J=1.0),
            )  # fmt: skip
            self.sent += 1
        return set()


def test_a_foreign_publisher_inflates_no_count_and_is_reported_apart(tmp_path: Path) -> None:
    ports = peer_port_overrides()  # known to the foreign session; the demo keeps them
    table = nested(ports)
    cfg = build_config(table)
    # a peer of the mesh that listens too (as a stray service of another run would): the
    # services gossip its address, and the demo's observer connects to it
    mesh = [f"tcp/127.0.0.1:{ports[f'bus.ports.{n}']}" for n in keys.SERVICES]
    taken = {v for k, v in ports.items() if k.startswith("bus.ports.")}
    port = next(p for p in free_tcp_ports(8) if p not in taken and f":{p}" not in str(ports))
    own = {"bus.listen": [f"tcp/127.0.0.1:{port}"], "bus.connect": mesh}
    foreign = open_session(build_config(table, own), "launcher", alive=False)
    rec = DistributedRun()
    hook = ForeignPlans(foreign, cfg.bus.vehicle_id)
    try:
        s = run_distributed(table, tmp_path, "selftriggered", duration_s=DURATION,
                            startup_s=8.0, recording=False, record=rec, during=hook)  # fmt: skip
    finally:
        time.sleep(0.2)
        foreign.close()
    plans = s["plans"]
    print(f"solves {s['solves']}, plans {plans}")
    assert hook.sent == FOREIGN and plans["attributed"]
    # the planner's record: its sessions' plans; its own counter agrees (it goes on a few
    # steps after the mission window, until it is stopped)
    own = plans["planner_counters"]["plans"]
    assert plans["planner"] == own > 0
    assert 0 < s["solves"] <= own <= s["solves"] + 5
    # every foreign plan is reported apart, and the actuator refused each one
    assert (
        plans["foreign"] >= 0.9 * FOREIGN and plans["seen"] == plans["planner"] + plans["foreign"]
    )
    assert plans["refused"] >= 0.9 * FOREIGN
    assert plans["refused_by"].get("past", 0) + plans["refused_by"].get("box", 0) >= 0.9 * FOREIGN
    # plans applied: the planner's plan ids in the actuator's commands; no foreign one
    assert 0 < plans["applied"] <= plans["planner"] and plans["foreign_commands"] == 0
    assert all(p.plan_id < 10**6 for p in rec.own_plans()[0])
    assert s["converged"] and s["max_input_violation"] == 0.0
