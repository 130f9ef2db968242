"""Fault tolerance: the MAVLink link dropped for 5 s and restored (docs/failure-modes.md).

The actuator process talks to an in-test ArduSub-like vehicle through a UDP relay (a
router stand-in) that drops every datagram both ways for 5 s; a fake planner session
publishes plans. The actuator notices the loss (no HEARTBEAT for
``mavlink.vehicle_timeout_s``, default), stops commanding (neutral, ``vehicle_lost``, Health
alarm), does the handshake again when the heartbeat returns (the vehicle, disarmed by its
own failsafes meanwhile, is armed again), does not resume the plan it had before, and
streams a fresh plan published after the re-handshake.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
from _mavlink_support import UdpRelay, polled
from test_mavlink_router import _Sniffer

from common import keys
from common.bus import open_session
from common.clock import now
from common.config import build_config
from common.messages import Command, Commands, Health, Plan
from seaservo.demo import DistributedRun, free_udp_port
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from services.simplant.vehicle import ArduSubVehicle

OUTAGE_S = 5.0


def _wait(cond: Callable[[], bool], timeout: float) -> bool:
    deadline = now() + timeout
    while now() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


def test_link_dropped_for_5_s_then_restored(tmp_path: Path) -> None:
    udp = free_udp_port()
    overrides = peer_port_overrides() | {
        "scenario.t0": now() + 3.0,
        "mavlink.url": f"udpin:127.0.0.1:{udp}",
        "services.health_period_s": 0.2,
        # no pilot: the actuator arms (auto) as the vehicle's GCS, whose neutral sticks
        # keep FS_PILOT_INPUT quiet until the outage (the companion identity with a pilot:
        # tests/test_mavlink_shared_vehicle.py)
        "mavlink.engage": "auto",
        "mavlink.identity": "gcs",
    }
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "l.toml", nested(overrides))
    vid, dt, t0 = cfg.bus.vehicle_id, cfg.scenario.dt, cfg.scenario.t0
    sniffer = _Sniffer(cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    relay = UdpRelay(udp, tap=sniffer)
    vehicle = ArduSubVehicle(
        msgspec.structs.replace(cfg.vehicle, url=f"udpout:127.0.0.1:{relay.master_port}")
    )
    rec = DistributedRun()
    planner = open_session(cfg, "planner")  # the fake planner (its liveliness token too)
    planner.subscribe(keys.command_key(vid), Commands, rec.on_commands)
    planner.subscribe(keys.health_key(vid, "actuator"), Health, rec.on_health)
    plan_ids = iter(range(1, 1000))

    def publish_plan(stamp: float | None = None) -> Plan:
        k_now = math.floor((now() - t0) / dt)
        plan = Plan(stamp=now() if stamp is None else stamp, k=k_now, plan_id=next(plan_ids),
                    k_start=k_now + 1, dt=dt, controls=[[0.1, 0.0, 0.05]] * 400, d_i=1,
                    solve_ms=1.0, status="optimal", J=1.0)  # fmt: skip
        planner.publish(keys.plan_key(vid), plan)
        return plan

    def commands_since(t: float) -> list[Command]:
        with rec.lock:
            return [c for c in rec.command_log if c.stamp > t]

    def counter(name: str) -> int:
        with rec.lock:
            h = rec.health.get("actuator")
        return 0 if h is None else int(h.counters.get(name, 0))

    def alarmed() -> bool:
        with rec.lock:
            h = rec.health.get("actuator")
        return h is not None and any("vehicle lost" in a for a in h.alarms)

    try:
        with (
            relay,
            polled(vehicle),
            ProcessGroup([ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path) as group,
        ):
            group.start()
            group.wait_alive(planner, timeout=20.0, names=["actuator"])
            assert _wait(lambda: vehicle.armed and now() > t0 + 0.3, 15.0), group.log_tail(
                "actuator"
            )
            old = publish_plan()
            assert _wait(lambda: any(c.plan_id == old.plan_id for c in commands_since(0)), 5.0)
            # the outage
            relay.paused.set()
            t_pause = now()
            assert _wait(alarmed, cfg.mavlink.vehicle_timeout_s + 3.0), group.log_tail("actuator")
            t_lost = now()
            assert counter("vehicle_lost") >= 1
            time.sleep(max(0.0, t_pause + OUTAGE_S - now()))
            lost = commands_since(t_pause + cfg.mavlink.vehicle_timeout_s + 0.5)
            assert lost and all(c.neutral and c.reason == "vehicle_lost" for c in lost), lost[:3]
            with sniffer.lock:
                n_wire = len(sniffer.setpoints) + len(sniffer.manual)
            disarmed_in_outage = not vehicle.armed  # its pilot-input failsafe (3 s)
            relay.paused.clear()
            t_back = now()
            print(f"vehicle lost seen {t_lost - t_pause:.2f} s after the link dropped; "
                  f"relay dropped {relay.dropped} datagrams; vehicle armed at the restore: "
                  f"{vehicle.armed}")  # fmt: skip
            assert disarmed_in_outage
            # the handshake again: the vehicle is armed, the actuator counts a reconnect
            assert _wait(lambda: counter("reconnects") >= 1 and not alarmed(), 10.0), (
                group.log_tail("actuator")
            )
            assert _wait(lambda: vehicle.armed, 5.0)
            t_reconnected = now()
            print(f"re-handshake done {t_reconnected - t_back:.2f} s after the restore")
            with sniffer.lock:
                assert len(sniffer.setpoints) + len(sniffer.manual) > n_wire
            # the old plan does not resume (it still covers the steps of now), and sent
            # again it is refused as stale
            publish_plan(stamp=old.stamp)
            time.sleep(1.0)
            after = commands_since(t_back)
            assert after and all(c.neutral for c in after), [c for c in after if not c.neutral]
            assert {c.reason for c in after} <= {"vehicle_lost", "reconnected", "no_plan"}
            assert _wait(lambda: counter("plans_rejected.stale") >= 1, 3.0)
            # a fresh plan is streamed
            fresh = publish_plan()
            assert _wait(
                lambda: any(c.plan_id == fresh.plan_id for c in commands_since(fresh.stamp)), 5.0
            ), group.log_tail("actuator")
            streamed = [c for c in commands_since(fresh.stamp) if c.plan_id == fresh.plan_id]
            assert all(not c.neutral and c.reason == "plan" for c in streamed)
            assert not any(c.plan_id == old.plan_id for c in commands_since(t_lost))
            results = group.stop()
        assert results["actuator"].returncode == 0
    finally:
        planner.close()
        vehicle.close()
    with sniffer.lock:
        assert not sniffer.violations, sniffer.violations[:5]
