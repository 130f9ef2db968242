"""Fault tolerance of the planner process (docs/failure-modes.md), with fake peers: an
estimate that jumps implausibly is rejected by the consistency check and vision asked
again; a solver that always runs past its time budget yields neutral plans and an alarm.

The real ``python -m services.planner`` runs on loopback with free ports; this test
process plays vision (answers wakes with estimates) and listens like the actuator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.bus import Bus, Inbox, open_session
from common.config import Config, build_config
from common.messages import Health, Plan, PowerCommand
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from tests.test_planner_service import (
    MSG_TIMEOUT_S,
    START_TIMEOUT_S,
    TEST_OVERRIDES,
    estimate_for,
    next_message,
    next_power,
)


def _setup(tmp_path: Path, extra: dict[str, Any]) -> tuple[Config, Path]:
    table = nested({**peer_port_overrides(), **TEST_OVERRIDES, **extra})
    return build_config(table), write_toml(tmp_path / "planner.toml", table)


class _FakeVision:
    """This test's bus session: power commands, plans and planner Health."""

    def __init__(self, cfg: Config) -> None:
        self.vid = cfg.bus.vehicle_id
        self.bus: Bus = open_session(cfg, "vision")
        self.power: Inbox[PowerCommand] = Inbox(maxsize=1024)
        self.plans: Inbox[Plan] = Inbox(maxsize=1024)
        self.health: Inbox[Health] = Inbox(maxsize=1024)
        self.bus.subscribe(keys.power_key(self.vid), PowerCommand, self.power.put)
        self.bus.subscribe(keys.plan_key(self.vid), Plan, self.plans.put)
        self.bus.subscribe(keys.health_key(self.vid, "planner"), Health, self.health.put)

    def answer(self, wake: PowerCommand, state: list[float]) -> None:
        self.bus.publish(keys.estimate_key(self.vid), estimate_for(wake, state))

    def health_where(self, cond: Any, timeout: float = MSG_TIMEOUT_S) -> Health | None:
        """Return the first planner Health for which ``cond(h)`` holds, or None."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            h = self.health.get(timeout=max(0.0, deadline - time.monotonic()))
            if h is not None and cond(h):
                return h
        return None


def test_implausible_estimate_jump_is_rejected_and_remeasured(tmp_path: Path) -> None:
    cfg, cfg_file = _setup(tmp_path, {})
    x_in = list(cfg.scenario.x_in)
    peer = _FakeVision(cfg)
    group = ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path)
    try:
        with group:
            group.wait_alive(peer.bus, timeout=START_TIMEOUT_S)
            wake1 = next_power(peer.power, "awake")
            peer.answer(wake1, x_in)
            plan = next_message(peer.plans)
            # The next wake: a wrong detection 0.8 m away from where the plan goes.
            wake2 = next_power(peer.power, "awake")
            predicted = np.asarray(plan.states[-1])
            jumped = (predicted + np.array([0.8, 0.0, 0.0, 0.0])).tolist()
            peer.answer(wake2, jumped)
            # ... no plan from it; vision is asked again (a new wake, retry rate bounded).
            wake3 = next_power(peer.power, "awake")
            assert wake3.wake_id > wake2.wake_id
            assert peer.plans.drain() == []
            h = peer.health_where(lambda h: h.counters.get("estimates_rejected_jump", 0) >= 1)
            assert h is not None, group.log_tail("planner")
            # A heading flip is rejected too.
            flipped = (predicted + np.array([0.0, 0.0, 0.0, 1.0])).tolist()
            peer.answer(wake3, flipped)
            wake4 = next_power(peer.power, "awake")
            assert peer.plans.drain() == []
            # A consistent estimate: planning resumes from it.
            peer.answer(wake4, predicted.tolist())
            plan2 = next_message(peer.plans)
            assert plan2.k_start == wake4.k
            assert np.allclose(plan2.states[0], predicted, atol=0.05)
            h = peer.health_where(lambda h: h.counters.get("estimates_rejected_jump", 0) >= 2)
            assert h is not None
            group.stop_one("planner", sigint_timeout=10.0)
            log_text = group.log_tail("planner", 100_000)
            assert log_text.count("estimate rejected (position") == 1, log_text
            assert log_text.count("estimate rejected (heading") == 1, log_text
    finally:
        group.stop()
        peer.bus.close()


def test_jump_rejects_are_bounded_then_the_planner_starts_afresh(tmp_path: Path) -> None:
    """If every new estimate disagrees, the prediction is the suspect: after
    ``planner.max_jump_rejects`` rejections the next estimate is trusted."""
    cfg, cfg_file = _setup(tmp_path, {"planner.max_jump_rejects": 2})
    peer = _FakeVision(cfg)
    group = ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path)
    try:
        with group:
            group.wait_alive(peer.bus, timeout=START_TIMEOUT_S)
            peer.answer(next_power(peer.power, "awake"), list(cfg.scenario.x_in))
            plan = next_message(peer.plans)
            moved = (np.asarray(plan.states[-1]) + np.array([0.8, 0.0, 0.0, 0.0])).tolist()
            for _ in range(2):
                peer.answer(next_power(peer.power, "awake"), moved)
            wake = next_power(peer.power, "awake")
            assert peer.plans.drain() == []
            peer.answer(wake, moved)  # the third in a row: trusted
            plan2 = next_message(peer.plans)
            assert plan2.k_start == wake.k and np.allclose(plan2.states[0], moved, atol=0.05)
    finally:
        group.stop()
        peer.bus.close()


def test_solver_over_budget_gives_neutral_plans_and_an_alarm(tmp_path: Path) -> None:
    """``mpc.time_budget_ms`` far below any solve: every solve is discarded. Without a
    previous plan the (15) candidate is the zero input ("hold"); from the
    ``planner.neutral_after_failures``-th failure on the planner says neutral with an
    alarm in Health."""
    cfg, cfg_file = _setup(tmp_path, {"mpc.time_budget_ms": 0.001})
    x_in = list(cfg.scenario.x_in)
    peer = _FakeVision(cfg)
    group = ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path)
    try:
        with group:
            group.wait_alive(peer.bus, timeout=START_TIMEOUT_S)
            plans: list[Plan] = []
            while len(plans) < cfg.planner.neutral_after_failures + 2:
                peer.answer(next_power(peer.power, "awake"), x_in)
                plans.append(next_message(peer.plans))
            n = cfg.planner.neutral_after_failures
            # the (15) fallback (here: the zero candidate, shifted) is applied and reported
            assert plans[0].status == "hold"  # no previous plan yet
            assert [p.status for p in plans[1 : n - 1]] == ["fallback"] * (n - 2)
            assert all(p.status == "hold" for p in plans[n - 1 :]), plans
            for p in plans:
                assert p.d_i == 1 and np.allclose(p.controls, 0.0), p
            h = peer.health_where(
                lambda h: any("consecutive solver failures: neutral" in a for a in h.alarms)
            )
            assert h is not None, group.log_tail("planner")
            assert h.counters["holds"] >= 2 and h.counters["fallbacks"] >= n - 2
            assert h.counters["optimal"] == 0
            assert h.state == "degraded"
            assert "over time budget" in group.log_tail("planner", 20_000)
    finally:
        group.stop()
        peer.bus.close()
