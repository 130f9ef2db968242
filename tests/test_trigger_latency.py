"""The wake -> plan breakdown of the distributed system (``seaservo.demo.trigger_latency_ms``):
every part is measured from the messages, and per trigger the parts add up to the whole."""

from __future__ import annotations

import msgspec
import pytest

from common.messages import Estimate, Plan, PowerCommand
from seaservo.demo import TRIGGER_PARTS, DistributedRun, trigger_latency_ms


def _record(t_wake: float, est_stamp: float, arrival: float, plan_stamp: float) -> DistributedRun:
    rec = DistributedRun()
    rec.on_power(PowerCommand(stamp=t_wake, k=5, target="vision", state="awake", wake_id=7))
    est = Estimate(
        stamp=est_stamp,
        k=5,
        ok=True,
        wake_id=7,
        frame_stamp=t_wake - 0.05,
        state=[-1.2, 0.45, 0.1, 0.401],
        covariance=[1e-4, 1e-4, 1e-4, 1e-3],
        timing_ms={"power_rx": 0.5, "frame_wait": 0.0, "decode": 1.0, "detect": 3.0, "pose": 1.0},
    )
    rec.estimates.append(est)
    rec.estimate_arrivals.append(arrival)
    rec.on_plan(
        Plan(
            stamp=plan_stamp,
            k=5,
            plan_id=1,
            k_start=5,
            dt=0.15,
            controls=[[0.1, 0.0, 0.0]],
            d_i=1,
            solve_ms=2.0,
            status="optimal",
            J=1.0,
        )
    )
    return rec


def test_the_parts_of_a_trigger_add_up_to_its_wake_to_plan_latency() -> None:
    lat = trigger_latency_ms(_record(100.0, 100.0071, 100.0078, 100.0112))
    assert lat["plan"]["median"] == pytest.approx(11.2)
    parts = {name: lat["parts"][name]["median"] for name in TRIGGER_PARTS}
    assert parts["vision_other"] == pytest.approx(7.1 - 5.5)
    assert parts["estimate_rx"] == pytest.approx(0.7)
    assert parts["planner_other"] == pytest.approx(3.4 - 2.0)
    assert sum(parts.values()) == pytest.approx(lat["plan"]["median"])


def test_a_trigger_whose_estimate_carries_no_timing_has_no_parts() -> None:
    rec = _record(100.0, 100.0071, 100.0078, 100.0112)
    rec.estimates[0] = msgspec.structs.replace(rec.estimates[0], timing_ms={})
    lat = trigger_latency_ms(rec)
    assert lat["plan"]["n"] == 1 and all(lat["parts"][n]["n"] == 0 for n in TRIGGER_PARTS)
