"""The actuator process against a fake planner on loopback: each control leaves at its
step time, neutral follows when the plan runs out and within 100 ms of the planner's
loss, a malformed plan payload is dropped while the service goes on, and SIGINT stops it
with exit code 0 after a last neutral."""

from __future__ import annotations

import signal
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from _bus_support import first_match

from common import keys
from common.bus import Bus, Inbox, open_session
from common.clock import StepClock
from common.config import Config, build_config
from common.messages import Command, Commands, Health, Plan
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml

DT = 0.15
#: Lateness bounds of the streamed commands (s). The target is 10 ms per command; on a
#: loaded 2-core host a wake-up is now and then delayed by the scheduler (a 50 ms outlier
#: was seen once at load average 2.1), so the test asserts the median against the target
#: and each command against half a step (it still lands early in its own step); the
#: measured distribution is in docs/messages.md "Actuator timing".
LATE_BOUND_S = DT / 2
LATE_MEDIAN_S = 0.010


@dataclass
class Rig:
    cfg: Config
    clock: StepClock
    group: ProcessGroup
    observer: Bus
    planner: Bus
    commands: Inbox[tuple[float, Command]]
    #: every Commands message as it arrived (monotonic s)
    batches: list[tuple[float, Commands]]


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    overrides = peer_port_overrides()
    t0 = time.monotonic()
    overrides |= {"actuator.link": "log", "scenario.t0": t0, "scenario.dt": DT}
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "actuator.toml", nested(overrides))
    observer = open_session(cfg, "launcher", alive=False)
    planner = open_session(cfg, "planner")
    commands: Inbox[tuple[float, Command]] = Inbox(maxsize=10_000)
    batches: list[tuple[float, Commands]] = []

    def on_commands(m: Commands) -> None:
        t = time.monotonic()
        batches.append((t, m))
        for c in m.commands:
            commands.put((t, c))

    observer.subscribe(keys.command_key(cfg.bus.vehicle_id), Commands, on_commands)
    try:
        with ProcessGroup([ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(observer, timeout=20.0)
            assert planner.wait_alive(["actuator"], 10.0)
            rig = Rig(cfg, StepClock(t0, DT), group, observer, planner, commands, batches)
            yield rig
            if group.poll("actuator") is None:
                # A test that left it running ends with the SIGINT stop: neutral, exit 0.
                results = group.stop(sigint_timeout=5.0)
                assert results["actuator"].stopped_by == "SIGINT"
                assert results["actuator"].returncode == 0, group.log_tail("actuator")
                last = drain_until(commands, lambda c: c.reason == "stop", 2.0)
                assert last and last[-1].neutral and last[-1].reason == "stop"
    finally:
        planner.close()
        observer.close()


def make_plan(k_start: int, controls: list[list[float]], plan_id: int = 1) -> Plan:
    return Plan(
        stamp=time.monotonic(), k=k_start - 1, plan_id=plan_id, k_start=k_start, dt=DT,
        controls=controls, d_i=len(controls), solve_ms=1.0, status="optimal", J=0.1,
    )  # fmt: skip


def drain_until(inbox: Inbox[tuple[float, Command]], done: object, timeout: float) -> list[Command]:
    """Return the commands received until ``done(cmd)`` is true (or ``timeout`` s)."""
    assert callable(done)
    out: list[Command] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        item = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
        if item is None:
            continue
        out.append(item[1])
        if done(item[1]):
            return out
    return out


def wait_for_neutral_stream(rig: Rig) -> int:
    """Wait for one per-step neutral from the running service; return its step."""
    cmds = drain_until(rig.commands, lambda c: c.neutral and c.reason == "no_plan", 3.0)
    assert cmds and cmds[-1].reason == "no_plan", cmds
    return cmds[-1].k


def test_controls_leave_at_their_step_times_then_neutral_on_underrun(rig: Rig) -> None:
    wait_for_neutral_stream(rig)
    k_start = rig.clock.step_now() + 3
    controls = [[0.02 * j, -0.05, 0.01 * j] for j in range(8)]
    rig.planner.publish(keys.plan_key(rig.cfg.bus.vehicle_id), make_plan(k_start, controls))
    last_k = k_start + len(controls) + 1
    cmds = drain_until(rig.commands, lambda c: c.k >= last_k, 5.0)
    by_k = {c.k: c for c in cmds if c.k >= k_start}
    for j, (u, w, r) in enumerate(controls):
        c = by_k[k_start + j]
        assert (c.reason, c.neutral, c.plan_id) == ("plan", False, 1)
        assert (c.u, c.w, c.r) == pytest.approx((u, w, r), abs=1e-12)
    for k in (k_start + len(controls), k_start + len(controls) + 1):
        assert by_k[k].neutral and by_k[k].reason == "underrun"
    late = [by_k[k].stamp - rig.clock.time_of(k) for k in sorted(by_k)]
    print(f"\nlateness ms: {[round(x * 1e3, 2) for x in late]}")
    assert all(x >= -1e-4 for x in late), late  # never early
    assert statistics.median(late) <= LATE_MEDIAN_S, late
    assert max(late) <= LATE_BOUND_S, late


def test_commands_leave_five_steps_a_message_and_a_neutral_one_at_once(rig: Rig) -> None:
    wait_for_neutral_stream(rig)
    k_start = rig.clock.step_now() + 3
    controls = [[0.05, 0.0, 0.0]] * 12
    rig.planner.publish(keys.plan_key(rig.cfg.bus.vehicle_id), make_plan(k_start, controls))
    last_k = k_start + len(controls) + 1
    drain_until(rig.commands, lambda c: c.k >= last_k, 6.0)
    batch = rig.cfg.actuator.command_batch
    assert batch == 5  # the default
    mine = [(t, m) for t, m in rig.batches if m.commands[-1].k >= k_start]
    sent = [c for _, m in mine for c in m.commands if c.k >= k_start]
    # every step's command is there, once, in order: 12 of the plan, then the underrun
    assert [c.k for c in sent[:13]] == list(range(k_start, k_start + 13))
    assert [c.reason for c in sent[:13]] == ["plan"] * 12 + ["underrun"]
    for t, m in mine:
        assert 1 <= len(m.commands) <= batch and m.k == m.commands[-1].k
        # a message leaves full, or at once with its neutral last command
        assert len(m.commands) == batch or m.commands[-1].neutral, m
        assert not any(c.neutral for c in m.commands[:-1]), m
        # each command waited at most batch - 1 steps (plus the transport) to leave
        assert t - m.commands[0].stamp <= (batch - 1) * DT + LATE_BOUND_S, m
        if m.commands[-1].neutral:
            assert t - m.commands[-1].stamp <= LATE_BOUND_S, m


def test_neutral_within_100ms_of_the_planners_loss(rig: Rig) -> None:
    wait_for_neutral_stream(rig)
    k_start = rig.clock.step_now() + 2
    rig.planner.publish(
        keys.plan_key(rig.cfg.bus.vehicle_id), make_plan(k_start, [[0.1, 0.0, 0.0]] * 40)
    )
    cmds = drain_until(rig.commands, lambda c: c.reason == "plan", 3.0)
    assert cmds[-1].reason == "plan"
    time.sleep(0.02)
    t_close = time.monotonic()
    rig.planner.close()
    cmds = drain_until(rig.commands, lambda c: c.reason == "planner_lost", 2.0)
    lost = cmds[-1]
    assert lost.reason == "planner_lost" and lost.neutral
    delay = lost.stamp - t_close
    print(f"\nneutral after planner loss: {delay * 1e3:.1f} ms")
    assert delay <= 0.100
    # ... and it keeps sending neutral every step although the plan had 40 controls.
    later = drain_until(rig.commands, lambda c: c.k >= lost.k + 3, 2.0)
    assert later and all(c.neutral and c.reason == "planner_lost" for c in later)


def test_malformed_plan_payload_is_dropped_and_the_service_keeps_working(rig: Rig) -> None:
    wait_for_neutral_stream(rig)
    key = keys.plan_key(rig.cfg.bus.vehicle_id)
    for junk in (b"", b"\xc1garbage", b"\x81\xa3msg\xa4plan", b"\x00" * 70_000):
        rig.planner.session.put(key, junk)
    out_of_box = make_plan(rig.clock.step_now() + 2, [[0.5, 0.0, 0.0]] * 3, plan_id=7)
    rig.planner.publish(key, out_of_box)
    k_start = rig.clock.step_now() + 3
    rig.planner.publish(key, make_plan(k_start, [[-0.1, 0.1, -0.1]] * 2, plan_id=8))
    cmds = drain_until(rig.commands, lambda c: c.k >= k_start + 2, 4.0)
    sent = [c for c in cmds if c.reason == "plan"]
    assert [c.plan_id for c in sent] == [8, 8]
    assert all((c.u, c.w, c.r) == (-0.1, 0.1, -0.1) for c in sent)
    assert all(abs(c.u) <= 0.2 for c in cmds)
    assert rig.group.poll("actuator") is None


def test_sigterm_also_stops_cleanly(rig: Rig) -> None:
    wait_for_neutral_stream(rig)
    rig.group.send("actuator", signal.SIGTERM)
    cmds = drain_until(rig.commands, lambda c: c.reason == "stop", 3.0)
    assert cmds[-1].reason == "stop" and cmds[-1].neutral
    deadline = time.monotonic() + 5.0
    while rig.group.poll("actuator") is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert rig.group.poll("actuator") == 0


def test_a_flood_of_plans_is_either_refused_or_counted_as_dropped(rig: Rig) -> None:
    """3,000 plans at once (valid, for past steps): the 64-deep plan inbox drops the
    oldest when full; Health accounts for every one, as refused or as dropped."""
    wait_for_neutral_stream(rig)
    health: Inbox[Health] = Inbox(maxsize=1000)
    rig.observer.subscribe(keys.health_key(rig.cfg.bus.vehicle_id, "actuator"), Health, health.put)
    key = keys.plan_key(rig.cfg.bus.vehicle_id)
    n = 3000
    past = make_plan(1, [[0.0, 0.0, 0.0]])
    for _ in range(n):
        rig.planner.publish(key, past)

    def accounted(h: Health) -> bool:
        c = h.counters
        return c.get("plans_rejected.past", 0) + c.get("inbox_dropped", 0) >= n

    h = first_match(health, accounted, timeout=10.0)
    assert h is not None, rig.group.log_tail("actuator")
    c = h.counters
    print(f"refused {c.get('plans_rejected.past', 0)}, dropped {c.get('inbox_dropped', 0)}")
    assert c.get("plans_rejected.past", 0) + c.get("inbox_dropped", 0) == n
    assert c.get("plans", 0) == 0
    assert rig.group.poll("actuator") is None
