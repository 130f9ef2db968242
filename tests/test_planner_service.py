"""The planner process keeps its contract with fake peers: wake -> estimate of that wake ->
plan -> sleep, the next wake at k_start + d_i, estimates of other wakes and malformed
payloads ignored, a clean exit on SIGINT.

The real ``python -m services.planner`` runs on loopback with free ports; this test
process plays vision (answers wakes with estimates) and listens like the actuator.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TypeVar

import pytest
from _bus_support import first_match

from common import keys
from common.bus import Bus, Inbox, open_session
from common.clock import now
from common.config import Config, build_config
from common.messages import Estimate, Health, Message, Plan, PowerCommand, VehicleStatus
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml

M = TypeVar("M", bound=Message)

#: Generous: a loaded 2-core machine may be slow to start a process or deliver a sample.
START_TIMEOUT_S = 20.0
MSG_TIMEOUT_S = 5.0
TEST_OVERRIDES = {
    "planner.estimate_timeout_s": 2.0,  # time for this test's thread to answer
    "planner.retry_period_s": 0.15,
    "services.health_period_s": 0.3,
}


def next_message(inbox: Inbox[M], timeout: float = MSG_TIMEOUT_S) -> M:
    """Return the next message of ``inbox``; fail the test after ``timeout`` s."""
    msg = inbox.get(timeout=timeout)
    if msg is None:
        pytest.fail(f"no message within {timeout} s")
    return msg


def next_power(inbox: Inbox[PowerCommand], state: str) -> PowerCommand:
    """Return the next PowerCommand in ``state``, skipping others."""
    cmd = first_match(inbox, lambda c: c.state == state, MSG_TIMEOUT_S)
    if cmd is None:
        pytest.fail(f"no {state} command within {MSG_TIMEOUT_S} s")
    return cmd


def wait_counter(inbox: Inbox[Health], name: str, at_least: int = 1) -> int:
    """Return counter ``name`` of the first Health with it >= ``at_least`` (or the last seen
    value after MSG_TIMEOUT_S)."""
    deadline = time.monotonic() + MSG_TIMEOUT_S
    value = 0
    while time.monotonic() < deadline:
        msg = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
        if msg is not None:
            value = msg.counters.get(name, 0)
            if value >= at_least:
                break
    return value


def estimate_for(wake: PowerCommand, state: list[float], wake_id: int | None = None) -> Estimate:
    """Return an ok estimate of ``state`` answering ``wake`` (or another ``wake_id``)."""
    return Estimate(
        stamp=now(),
        k=wake.k,
        ok=True,
        wake_id=wake.wake_id if wake_id is None else wake_id,
        frame_stamp=now(),
        state=state,
        covariance=[1e-4] * 4,
        n_corners=4,
        range_m=1.2,
    )


@pytest.fixture
def setup(tmp_path: Path) -> tuple[Config, Path]:
    """Return the config with free ports and its file for the planner process."""
    table = nested({**peer_port_overrides(), **TEST_OVERRIDES})
    return build_config(table), write_toml(tmp_path / "planner.toml", table)


def test_planner_wakes_plans_sleeps_and_stops_cleanly(
    setup: tuple[Config, Path], tmp_path: Path
) -> None:
    cfg, cfg_file = setup
    vid = cfg.bus.vehicle_id
    x_in = list(cfg.scenario.x_in)
    decoy = [-2.0, -0.3, 0.2, -0.2]  # an estimate of another wake: must not be planned from
    bus: Bus = open_session(cfg, "vision")
    power: Inbox[PowerCommand] = Inbox(maxsize=256)
    plans: Inbox[Plan] = Inbox(maxsize=256)
    health: Inbox[Health] = Inbox(maxsize=256)
    bus.subscribe(keys.power_key(vid), PowerCommand, power.put)
    bus.subscribe(keys.plan_key(vid), Plan, plans.put)
    bus.subscribe(keys.health_key(vid, "planner"), Health, health.put)
    group = ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path)
    try:
        with group:
            group.wait_alive(bus, timeout=START_TIMEOUT_S)

            # Wake 1: answered only by an estimate of another wake and a malformed payload.
            wake1 = next_power(power, "awake")
            bus.publish(keys.estimate_key(vid), estimate_for(wake1, decoy, wake1.wake_id + 1000))
            bus.session.put(keys.estimate_key(vid), b"\xc1 not msgpack")
            # ... so no plan comes, and vision is woken again with a new wake_id.
            wake2 = next_power(power, "awake")
            assert wake2.wake_id > wake1.wake_id and wake2.k > wake1.k
            assert plans.drain() == []

            # Wake 2: the right estimate -> a plan from it, then sleep until k_start + d_i.
            bus.publish(keys.estimate_key(vid), estimate_for(wake2, x_in))
            plan = next_message(plans)
            assert plan.k_start == wake2.k
            assert 1 <= plan.d_i == len(plan.controls)
            assert plan.dt == pytest.approx(cfg.scenario.dt)
            assert plan.within_box(cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
            assert plan.states[0] == pytest.approx(x_in)
            assert plan.status in ("optimal", "fallback", "hold")
            sleep = next_power(power, "asleep")
            assert sleep.wake_id == wake2.wake_id and sleep.until_k == plan.k_start + plan.d_i

            # The next wake comes at k_start + d_i (later only if the planner says it was late).
            wake3 = next_power(power, "awake")
            assert wake3.wake_id > wake2.wake_id
            if wake3.k != plan.k_start + plan.d_i:
                assert wake3.k > plan.k_start + plan.d_i
                assert wait_counter(health, "late_triggers") > 0
            # After the malformed payload the service still plans (from an estimate that
            # agrees with the plan's prediction: the consistency check would refuse a jump).
            bus.publish(keys.estimate_key(vid), estimate_for(wake3, list(plan.states[-1])))
            plan2 = next_message(plans)
            assert plan2.k_start == wake3.k and plan2.plan_id > plan.plan_id

            # Health counts the rejected payload and the ignored estimate.
            assert wait_counter(health, "plans", 2) >= 2
            counters = next_message(health).counters
            assert counters.get("bus.rejected", 0) >= 1
            assert counters.get("estimates_ignored", 0) >= 1
            assert counters.get("estimate_timeouts", 0) >= 1

            result = group.stop_one("planner", sigint_timeout=10.0)
            assert result.stopped_by == "SIGINT"
            assert result.returncode == 0, group.log_tail("planner")
            # On its way out it sent vision to sleep until told otherwise.
            # The process has exited; its last message may still be on its way.
            tail = first_match(power, lambda c: c.state == "asleep" and c.until_k == -1)
            assert tail is not None, "no final sleep command"
    finally:
        group.stop()
        bus.close()


def test_planner_holds_while_the_vehicle_is_not_engaged_and_plans_afresh_when_it_is(
    setup: tuple[Config, Path], tmp_path: Path
) -> None:
    """The actuator reports the vehicle not engaged (the pilot has it): the planner stops
    waking vision and sends it to sleep; engaged again, it wakes at once and plans from the
    fresh estimate even far from the last plan's prediction (void after the pause)."""
    cfg, cfg_file = setup
    vid = cfg.bus.vehicle_id
    bus: Bus = open_session(cfg, "vision")
    actuator: Bus = open_session(cfg, "actuator", alive=False)
    power: Inbox[PowerCommand] = Inbox(maxsize=256)
    plans: Inbox[Plan] = Inbox(maxsize=256)
    bus.subscribe(keys.power_key(vid), PowerCommand, power.put)
    bus.subscribe(keys.plan_key(vid), Plan, plans.put)

    def status(engaged: bool) -> None:
        actuator.publish(keys.status_key(vid), VehicleStatus(
            stamp=now(), k=0, armed=engaged, mode="GUIDED", attitude=[0.0] * 3, depth=3.0,
            link_ok=True, engaged=engaged,
        ))  # fmt: skip

    group = ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path)
    try:
        with group:
            group.wait_alive(bus, timeout=START_TIMEOUT_S)
            wake1 = next_power(power, "awake")  # no status heard yet: it triggers as always
            bus.publish(keys.estimate_key(vid), estimate_for(wake1, list(cfg.scenario.x_in)))
            assert next_message(plans).k_start == wake1.k
            status(False)
            held = first_match(power, lambda c: c.state == "asleep" and c.until_k == -1, 6.0)
            assert held is not None, group.log_tail("planner")
            assert first_match(power, lambda c: c.state == "awake", 1.5) is None  # holding
            assert plans.drain() == []
            status(True)
            t_engaged = now()
            wake = next_power(power, "awake")
            assert now() - t_engaged < 1.0
            far = [-2.0, -0.3, 0.2, -0.2]  # the jump gate would refuse it against plan 1
            bus.publish(keys.estimate_key(vid), estimate_for(wake, far))
            plan = next_message(plans)
            assert plan.k_start == wake.k and plan.states[0] == pytest.approx(far)
    finally:
        group.stop()
        actuator.close()
        bus.close()
