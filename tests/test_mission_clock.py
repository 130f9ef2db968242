"""The mission clock across two hosts: another host's stamps are taken to ours only through
a measured offset (``common.clock.PeerClock``), the actuator runs a plan only on the
planner's step clock (``Plan.t_start``, ``actuator.clock_tolerance_s``) and refuses a plan
that is not newer than the last one it took (a replay), whatever the two hosts' clocks read.

The offsets are injected through the stamps the fake peers put on their messages (the
clock of another host), never by changing this machine's clock; the distributed missions
across two clocks are in tests/test_clock_hosts.py and tests/test_deploy_netns.py.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgspec
import pytest
from test_planner_service import estimate_for, next_message, next_power

from common import keys
from common.bus import Bus, Inbox, PeerChange, open_session
from common.clock import PeerClock, now, sleep_until
from common.config import Config, build_config
from common.messages import Command, Commands, Estimate, Health, Plan, PowerCommand
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from services.actuator.link import LoggingLink
from services.actuator.service import ActuatorService

DAY = 86_400.0


def test_peer_clock_takes_a_remote_stamp_to_ours_late_by_at_most_the_smallest_delay() -> None:
    clock = PeerClock()
    theta = 3.0 * DAY + 0.123  # the sender's clock minus ours
    delays = [0.020, 0.004, 0.250, 0.0015, 0.009]
    t = 1000.0
    for d in delays:
        clock.observe(t + theta, t + d)  # sent at our t, arrived d later
        t += 0.5
    assert clock.offset == pytest.approx(theta - min(delays))
    local = clock.to_local(t + theta)
    assert local is not None and 0.0 <= local - t <= min(delays) + 1e-9
    remote = clock.to_remote(t)
    assert remote is not None and -min(delays) - 1e-9 <= remote - (t + theta) <= 0.0


def test_one_wrong_stamp_far_ahead_does_not_move_the_peer_clock_three_in_a_row_do() -> None:
    clock = PeerClock()
    for i in range(10):
        clock.observe(1000.0 + i + 5.0, 1000.0 + i + 0.002)
    clock.observe(2000.0 + 1e6, 1010.002)  # a forged or broken stamp, a million s ahead
    assert clock.offset == pytest.approx(4.998) and clock.held == 1
    clock.observe(1011.0 + 5.0, 1011.002)  # the true clock again
    for i in range(3):  # the sender's clock really jumped 60 s ahead (a suspended host)
        clock.observe(1012.0 + i + 65.0, 1012.0 + i + 0.002)
    assert clock.offset == pytest.approx(64.998) and clock.resets == 1


def test_peer_clock_follows_a_drift_and_starts_again_when_the_sender_clock_goes_back() -> None:
    clock = PeerClock(window_s=10.0)
    t = 0.0
    for _ in range(200):  # 100 s at 50 ppm: the sender's clock gains 5 ms
        clock.observe(t + 7.0 + 50e-6 * t, t + 0.002)
        t += 0.5
    assert clock.offset == pytest.approx(7.0 + 50e-6 * (t - 0.5) - 0.002, abs=6e-4)
    clock.observe(t - 500.0, t + 0.002)  # the sender rebooted: its clock is far behind
    assert clock.resets == 1 and clock.offset == pytest.approx(-500.002)
    clock.reset()
    assert clock.offset is None and clock.to_local(1.0) is None


# -- the actuator in one process (a LoggingLink: nothing is sent anywhere) ---------------


@dataclass
class Actuator:
    cfg: Config
    service: ActuatorService
    bus: Bus
    theta: float  # the planner's clock minus ours, s

    def planner_now(self) -> float:
        return now() + self.theta

    def plan(self, plan_id: int, k_start: int, t_start: float, u: float = 0.1, n: int = 10,
             stamp: float | None = None) -> Plan:  # fmt: skip
        """A plan as the planner on the other clock makes it (``t_start`` its clock)."""
        return Plan(
            stamp=self.planner_now() if stamp is None else stamp, k=k_start - 1,
            plan_id=plan_id, k_start=k_start, dt=self.cfg.scenario.dt,
            controls=[[u, 0.0, 0.0]] * n, d_i=n, solve_ms=1.0, status="optimal", J=1.0,
            t_start=t_start,
        )  # fmt: skip

    def arrive(self, plan: Plan, delay: float = 0.002) -> None:
        """Hand ``plan`` to the actuator as if it arrived ``delay`` s after it was sent."""
        self.service._on_plan(plan, now() + delay)

    def rejected(self, kind: str) -> int:
        return int(self.service.counters.get(f"plans_rejected.{kind}", 0))


def _actuator(t0: float, theta: float) -> Iterator[Actuator]:
    overrides = peer_port_overrides() | {"actuator.link": "log", "scenario.t0": t0}
    cfg = build_config(None, overrides)
    bus = open_session(cfg, "actuator", alive=False)
    try:
        yield Actuator(cfg, ActuatorService(cfg, bus, LoggingLink(cfg.limits)), bus, theta)
    finally:
        bus.close()


@pytest.fixture
def shared_t0() -> Iterator[Actuator]:
    """An actuator with a configured t0 (step 0 one step from now); the planner's clock 3
    days ahead of ours."""
    yield from _actuator(now() + 0.15, 3.0 * DAY)


@pytest.fixture
def no_t0() -> Iterator[Actuator]:
    """An actuator without t0 (the role configs' t0 < 0); the planner's clock behind ours
    (its host booted 100 s ago: its monotonic clock reads ~100 s)."""
    yield from _actuator(-1.0, 100.0 - now())


def test_a_plan_on_the_same_step_clock_is_taken_across_a_three_day_clock_offset(
    shared_t0: Actuator,
) -> None:
    a = shared_t0
    assert a.service.clock is not None
    # the planner's step 5 starts when ours does, on its clock (3 days ahead)
    t_start = a.service.clock.time_of(5) + a.theta
    a.arrive(a.plan(1, 5, t_start))
    assert a.service.buffer.control_at(5) == (0.1, 0.0, 0.0)
    assert a.rejected("clock") == 0


@pytest.mark.parametrize("shift_s", [0.2, -0.2, 0.08, 15.0])
def test_a_plan_made_on_a_step_clock_off_by_more_than_the_tolerance_is_refused_with_an_alarm(
    shared_t0: Actuator, shift_s: float
) -> None:
    a = shared_t0
    assert a.service.clock is not None
    assert abs(shift_s) > a.cfg.actuator.clock_tolerance_s
    # e.g. --start-at on two hosts whose wall clocks disagree by shift_s
    k = 20 + math.ceil(abs(shift_s) / a.cfg.scenario.dt)
    a.arrive(a.plan(1, k, a.service.clock.time_of(k) + a.theta - shift_s))
    assert a.rejected("clock") == 1 and len(a.service.buffer) == 0
    alarm = a.service._clock_alarm
    said = re.search(r"starts ([0-9.]+) s (before|after) ours", alarm)
    assert said is not None, alarm
    # measured late by at most the 2 ms transport (the PeerClock's bound)
    assert float(said[1]) == pytest.approx(abs(shift_s), abs=0.0021)
    assert said[2] == ("before" if shift_s > 0 else "after")
    # within the tolerance (the same hosts once their clocks agree): taken, alarm gone
    a.arrive(a.plan(2, k, a.service.clock.time_of(k) + a.theta - 0.01))
    assert a.service.buffer.control_at(k) is not None and a.service._clock_alarm == ""


def test_without_t0_the_actuator_takes_the_planners_step_clock_from_the_plan(
    no_t0: Actuator,
) -> None:
    a = no_t0
    assert a.service.clock is None
    # the planner's step 40 starts 0.05 s after it sends the plan (its wake lead)
    sent = a.planner_now()
    a.arrive(a.plan(1, 40, sent + 0.05, stamp=sent), delay=0.003)
    clock = a.service.clock
    assert clock is not None
    # step 40 starts 0.05 s after the plan left (our clock), late by the 3 ms transport:
    # not when it arrived (which ran every control 50 ms early), nor ~2 h off
    assert clock.time_of(40) - (sent - a.theta) == pytest.approx(0.053, abs=5e-4)
    # a faster plan refines the offset: the grid moves to within its 1 ms of the planner's
    first_sent, t_start_40 = sent, sent + 0.05
    sent = a.planner_now()
    a.arrive(a.plan(2, 41, t_start_40 + a.cfg.scenario.dt, stamp=sent), delay=0.001)
    clock = a.service.clock
    assert clock.time_of(40) - (first_sent - a.theta) == pytest.approx(0.051, abs=5e-4)
    assert a.rejected("clock") == 0
    # a planner on another step clock (restarted on its own t0): refused, named
    a.arrive(a.plan(3, 2, a.planner_now() + 0.05))
    assert a.rejected("clock") == 1
    assert "ours; its plans are refused" in a.service._clock_alarm


def test_a_restarted_planner_on_the_missions_step_clock_is_followed_one_on_its_own_is_not(
    no_t0: Actuator,
) -> None:
    a = no_t0
    sent = a.planner_now()
    a.arrive(a.plan(1, 40, sent + 0.05, stamp=sent))
    mission = a.service.clock
    assert mission is not None
    a.service._on_planner(PeerChange("planner", False))  # killed
    a.service._on_planner(PeerChange("planner", True))  # restarted, on another host
    a.theta += 1234.5
    k = mission.step_now() + 2
    # it joined the mission's step clock (tests below: the planner does so by itself)
    a.arrive(a.plan(1, k, mission.time_of(k) + a.theta, stamp=a.planner_now()))
    assert a.rejected("clock") == 0 and a.service.buffer.plan_id_at(k) == 1
    assert a.service.clock is not None
    assert a.service.clock.time_of(k) == pytest.approx(mission.time_of(k), abs=0.003)
    # a planner that started a mission of its own (its step 0 now) is not on it
    a.service._on_planner(PeerChange("planner", False))
    a.service._on_planner(PeerChange("planner", True))
    own = a.planner_now() + 0.05
    a.arrive(a.plan(1, 0, own, stamp=a.planner_now()))
    assert a.rejected("clock") == 1, a.service.counters


def test_a_replayed_older_plan_cannot_overwrite_the_newer_one(shared_t0: Actuator) -> None:
    a = shared_t0
    assert a.service.clock is not None
    k = a.service.clock.step_now() + 5
    first = a.plan(1, k, a.service.clock.time_of(k) + a.theta, u=0.1)
    second = a.plan(2, k + 1, a.service.clock.time_of(k + 1) + a.theta, u=-0.1)
    a.arrive(first)
    a.arrive(second)
    assert a.service.buffer.control_at(k + 1) == (-0.1, 0.0, 0.0)
    for replayed in (first, second):  # the older one (still ahead) and a duplicate
        a.arrive(replayed, delay=0.5)
    assert a.rejected("replay") == 2
    assert a.service.buffer.control_at(k + 1) == (-0.1, 0.0, 0.0)  # the newer plan stands
    assert a.service.buffer.plan_id_at(k + 3) == 2
    # a replay whose content is refused anyway keeps its own kind
    old = a.plan(1, 0, a.service.clock.time_of(0) + a.theta, stamp=first.stamp)
    while a.service.clock.step_now() < 1:
        time.sleep(0.02)
    a.arrive(old)
    assert a.rejected("past") == 1 and a.rejected("replay") == 2
    # a new planner session (its liveliness gone and back) starts its own order
    a.service._on_planner(PeerChange("planner", False))
    a.service._on_planner(PeerChange("planner", True))
    assert a.service._last_stamp is None and a.service.planner_clock.offset is None


def test_a_plan_stamped_far_ahead_is_refused_and_does_not_block_the_true_ones(
    shared_t0: Actuator,
) -> None:
    a = shared_t0
    assert a.service.clock is not None
    k = a.service.clock.step_now() + 5
    a.arrive(a.plan(1, k, a.service.clock.time_of(k) + a.theta))
    forged = a.plan(2, k + 1, a.service.clock.time_of(k + 1) + a.theta, stamp=a.planner_now() + 1e5)
    a.arrive(forged)
    assert a.rejected("future") == 1 and a.service.buffer.plan_id_at(k + 1) == 1
    a.arrive(a.plan(3, k + 2, a.service.clock.time_of(k + 2) + a.theta))  # the planner's next
    assert a.rejected("replay") == 0 and a.service.buffer.plan_id_at(k + 2) == 3


def test_after_a_re_handshake_only_plans_made_after_it_on_the_planners_clock_are_taken(
    no_t0: Actuator,
) -> None:
    a = no_t0
    sent = a.planner_now()
    a.arrive(a.plan(1, 10, sent + 0.05, stamp=sent))
    assert a.service.clock is not None
    made_before = a.planner_now()  # made before the vehicle came back ...
    time.sleep(0.01)
    a.service._reconnect(now())  # ... the handshake again (a LoggingLink: nothing to do)
    time.sleep(0.01)
    k = a.service.clock.step_now() + 3
    a.arrive(a.plan(2, k, a.service.clock.time_of(k) + a.theta, stamp=made_before))
    assert a.rejected("stale") == 1 and len(a.service.buffer) == 0
    a.arrive(a.plan(3, k, a.service.clock.time_of(k) + a.theta))  # made after it
    assert a.service.buffer.plan_id_at(k) == 3


# -- the planner process with a vision on another clock --------------------------------


def test_an_estimate_stamped_on_a_clock_a_day_behind_is_planned_from_at_once(
    tmp_path: Path,
) -> None:
    """Vision's stamps (the vehicle's clock) a day behind the planner's: its frame time is
    taken to the planner's clock, so the prediction to the step start covers the wake
    lead, not a day of steps (which took seconds and re-applied the last plan)."""
    table = nested(
        {
            **peer_port_overrides(),
            "planner.estimate_timeout_s": 2.0,
            "services.health_period_s": 0.3,
        }
    )
    cfg = build_config(table)
    cfg_file = write_toml(tmp_path / "planner.toml", table)
    vid = cfg.bus.vehicle_id
    bus = open_session(cfg, "vision")
    power: Inbox[PowerCommand] = Inbox(maxsize=256)
    plans: Inbox[Plan] = Inbox(maxsize=256)
    bus.subscribe(keys.power_key(vid), PowerCommand, power.put)
    bus.subscribe(keys.plan_key(vid), Plan, lambda p: plans.put(p))

    def behind(est: Estimate) -> Estimate:
        return msgspec.structs.replace(
            est, stamp=est.stamp - DAY, frame_stamp=est.frame_stamp - DAY
        )

    try:
        with ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(bus, timeout=20.0)
            state = list(cfg.scenario.x_in)
            for _ in range(3):
                wake = next_power(power, "awake")
                t_sent = now()
                bus.publish(keys.estimate_key(vid), behind(estimate_for(wake, state)))
                plan = next_message(plans)
                took = now() - t_sent
                print(f"plan {plan.plan_id}: {1e3 * took:.1f} ms after the estimate; "
                      f"t_start {plan.t_start - plan.stamp:+.3f} s from its stamp")  # fmt: skip
                assert took < 1.0, group.log_tail("planner")
                assert plan.states[0] == pytest.approx(state, abs=0.02)  # the lead's motion
                assert -cfg.scenario.dt < plan.t_start - plan.stamp <= cfg.planner.wake_lead_s
                state = list(plan.states[-1])
    finally:
        bus.close()


def test_a_planner_started_while_the_actuator_flies_joins_the_missions_step_clock(
    tmp_path: Path,
) -> None:
    """``t0 < 0`` (the role configs): a planner restarted mid-mission hears the actuator's
    commands and plans for the mission's steps, not for a mission of its own from step 0;
    once joined it stops hearing them (one a step, which nothing reads after the join)."""
    table = nested({**peer_port_overrides(), "planner.estimate_timeout_s": 2.0})
    cfg = build_config(table)
    cfg_file = write_toml(tmp_path / "planner.toml", table)
    vid, dt = cfg.bus.vehicle_id, cfg.scenario.dt
    t0 = now() - 500 * dt + 0.037  # the mission is at step ~500
    actuator = open_session(cfg, "actuator")
    vision = open_session(cfg, "vision")
    power: Inbox[PowerCommand] = Inbox(maxsize=256)
    plans: Inbox[Plan] = Inbox(maxsize=256)
    health: Inbox[Health] = Inbox(maxsize=256)
    vision.subscribe(keys.power_key(vid), PowerCommand, power.put)
    vision.subscribe(keys.plan_key(vid), Plan, plans.put)
    vision.subscribe(keys.health_key(vid, "planner"), Health, health.put)
    stop = threading.Event()

    def fly() -> None:  # the actuator's neutral commands, each at its step's start
        k = math.floor((now() - t0) / dt) + 1
        while not stop.is_set():
            if sleep_until(t0 + k * dt, stop):
                cmd = Command(stamp=now(), k=k, u=0.0, w=0.0, r=0.0, mode="guided",
                              neutral=True, reason="planner_lost")  # fmt: skip
                actuator.publish(keys.command_key(vid), Commands(stamp=cmd.stamp, k=k,
                                                                 commands=[cmd]))  # fmt: skip
            k += 1

    flying = threading.Thread(target=fly, daemon=True)
    flying.start()
    try:
        with ProcessGroup([ServiceSpec("planner")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(vision, timeout=20.0)
            wake = next_power(power, "awake")
            vision.publish(keys.estimate_key(vid), estimate_for(wake, list(cfg.scenario.x_in)))
            plan = next_message(plans)
            print(f"first wake at step {wake.k}, plan k_start {plan.k_start}; its step starts "
                  f"{1e3 * (plan.t_start - (t0 + plan.k_start * dt)):+.2f} ms from the "
                  "mission's")  # fmt: skip
            assert plan.k_start >= 500 and wake.k >= 500
            assert abs(plan.t_start - (t0 + plan.k_start * dt)) < 0.01
            assert "joined the mission in flight" in group.log_tail("planner", 20000)
            # what the planner received over two health periods (its Health's bus counter):
            # no estimate was sent since, and the actuator's ~13 commands must not count
            while (first := next_message(health)).stamp <= plan.stamp:
                pass
            while (last := next_message(health)).stamp < first.stamp + 2.0:
                pass
            received = last.counters["bus.rx"] - first.counters["bus.rx"]
            print(f"received over {last.stamp - first.stamp:.2f} s after the join: {received}")
            assert received <= 2, received
    finally:
        stop.set()
        flying.join(timeout=2.0)
        actuator.close()
        vision.close()
