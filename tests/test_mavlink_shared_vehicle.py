"""One simulated ArduSub vehicle shared by its pilot and seaservo, as on a BlueROV2 with
QGroundControl beside seaservo: a scripted QGroundControl-like GCS (system 255, component
190: heartbeats, neutral MANUAL_CONTROL at 4 Hz, arming and modes by COMMAND_LONG) and the
actuator process (the defaults: companion identity, engage = "pilot") on the vehicle's
channel 0 through one router (as BlueOS's mavlink-router), plans from a test publisher on
Zenoh. The pilot arms in GUIDED, seaservo engages and drives; the pilot takes over in
MANUAL and hands back in GUIDED; every ACK goes to its own peer; killing the actuator
(SIGKILL) leaves the pilot in control, with the vehicle's failsafes as ArduSub has them:
the guided set-point timeout stops it 3 s after the last set-point, and neither the GCS
nor the pilot-input failsafe fires (the pilot's GCS is still there)."""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import pytest
from _mavlink_support import ScriptedGcs, UdpRouter, polled, wait_until

from common import keys
from common.bus import Inbox, open_session
from common.clock import now
from common.config import build_config
from common.mavlink_io import dialect
from common.messages import Command, Commands, Plan, VehicleStatus
from seaservo.demo import free_udp_port
from seaservo.procs import ProcessGroup, ServiceSpec, nested, peer_port_overrides, write_toml
from services.simplant.vehicle import ArduSubVehicle, SubMode

M = dialect()
U = 0.1  # the planned surge, m/s
STICK_U = 0.25  # MANUAL_CONTROL x = 500 at vehicle.manual_full_u = 0.5 m/s


def test_pilot_and_seaservo_share_the_vehicle_and_the_pilot_keeps_it_when_seaservo_dies(
    tmp_path: Path,
) -> None:
    udp = free_udp_port()
    overrides = peer_port_overrides() | {
        "scenario.t0": now() + 1.0,
        "mavlink.url": f"udpin:127.0.0.1:{udp}",
        "services.health_period_s": 0.5,
    }
    cfg = build_config(None, overrides)
    assert cfg.mavlink.identity == "companion" and cfg.mavlink.engage == "pilot"
    cfg_file = write_toml(tmp_path / "a.toml", nested(overrides))
    vid, dt, t0 = cfg.bus.vehicle_id, cfg.scenario.dt, cfg.scenario.t0
    observer = open_session(cfg, "launcher", alive=False)
    planner = open_session(cfg, "planner")  # the test's plans (and a planner's token)
    statuses: Inbox[VehicleStatus] = Inbox(maxsize=10_000)
    commands: Inbox[Command] = Inbox(maxsize=10_000)
    observer.subscribe(keys.status_key(vid), VehicleStatus, statuses.put)
    observer.subscribe(
        keys.command_key(vid), Commands, lambda m: [commands.put(c) for c in m.commands]
    )
    stop_plans = threading.Event()
    seen: list[VehicleStatus] = []
    sent: list[Command] = []

    def publish_plans() -> None:
        plan_id = 0
        while not stop_plans.wait(0.3):
            plan_id += 1
            k = math.floor((now() - t0) / dt) + 1
            planner.publish(keys.plan_key(vid), Plan(
                stamp=now(), k=k - 1, plan_id=plan_id, k_start=k, dt=dt,
                controls=[[U, 0.0, 0.0]] * 20, states=[[-1.0, 0.0, 0.0, 0.0]] * 21, d_i=20,
                solve_ms=1.0, status="optimal", J=1.0,
            ))  # fmt: skip

    def engaged(value: bool, timeout_s: float = 6.0) -> bool:
        def cond() -> bool:
            seen.extend(statuses.drain())
            return bool(seen) and seen[-1].engaged is value

        return wait_until(cond, timeout_s)

    def commanded(u: float) -> Callable[[], bool]:
        return lambda: vehicle.commanded_velocity()[0] == pytest.approx(u, abs=0.01)

    publisher = threading.Thread(target=publish_plans, daemon=True)
    try:
        with ScriptedGcs() as gcs, UdpRouter([udp, gcs.port]) as router:
            vcfg = msgspec.structs.replace(
                cfg.vehicle, url=f"udpout:127.0.0.1:{router.master_port}"
            )
            with ArduSubVehicle(vcfg) as vehicle, polled(vehicle):
                group = ProcessGroup([ServiceSpec("actuator")], config=cfg_file, log_dir=tmp_path)
                with group:
                    # ready: the token once the vehicle was heard; it arms nothing
                    group.wait_alive(observer, timeout=20.0)
                    me = cfg.mavlink.identity_ids()
                    assert wait_until(
                        lambda: any("ready" in t for t in gcs.texts_from(*me)), 4.0
                    ), group.log_tail("actuator")
                    assert engaged(False), seen[-3:]
                    assert not vehicle.armed and vehicle.mode == SubMode.MANUAL
                    # not engaged, the pilot's figures hold still: at most one a 5 s period
                    assert wait_until(lambda: gcs.named.get("SS_Engaged") == 0.0, 6.0)
                    quiet_from = time.monotonic()
                    time.sleep(2.5)
                    idle_named = [n for t, n in gcs.named_times if t > quiet_from]
                    assert idle_named.count("SS_Engaged") <= 1, idle_named
                    publisher.start()
                    # the pilot arms in GUIDED: seaservo engages and drives
                    assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
                    assert gcs.arm() == M.MAV_RESULT_ACCEPTED
                    assert engaged(True), group.log_tail("actuator")
                    assert wait_until(commanded(U), 4.0), group.log_tail("actuator")
                    assert wait_until(lambda: gcs.named.get("SS_Engaged") == 1.0, 3.0)
                    assert wait_until(lambda: "SS_PosErr" in gcs.named, 3.0)
                    assert gcs.named["SS_PosErr"] == pytest.approx(0.4)  # |(-1, 0, 0) - x_d|
                    assert {"SS_OLLeft", "SS_NextTrg"} <= set(gcs.named)
                    # the pilot takes over (MANUAL) and drives with the sticks
                    assert gcs.set_mode(SubMode.MANUAL) == M.MAV_RESULT_ACCEPTED
                    assert engaged(False)
                    time.sleep(0.3)  # what was in flight has arrived
                    before = vehicle.counters["setpoints"]
                    gcs.set_sticks(x=500)
                    assert wait_until(commanded(STICK_U), 2.0)
                    time.sleep(1.5)
                    assert vehicle.counters["setpoints"] == before  # seaservo is silent
                    assert vehicle.commanded_velocity()[0] == pytest.approx(STICK_U, abs=0.01)
                    sent.extend(commands.drain())
                    assert sent[-1].neutral and sent[-1].reason == "not_engaged"
                    gcs.set_sticks()
                    # handed back in GUIDED (still armed): seaservo drives again
                    assert gcs.set_mode(SubMode.GUIDED) == M.MAV_RESULT_ACCEPTED
                    assert engaged(True)
                    assert wait_until(commanded(U), 4.0), group.log_tail("actuator")
                    texts = gcs.texts_from(*me)
                    for said in ("seaservo engaged", "seaservo disengaged (MANUAL)"):
                        assert any(t.startswith(said) for t in texts), texts
                    # every ACK went to its own peer: the GCS's to 255/190, seaservo's to 1/191
                    assert len(gcs.acks_ours) == len(gcs.sent_commands)
                    assert all(result == M.MAV_RESULT_ACCEPTED for _, result in gcs.acks_ours)
                    others = {(sys_, comp) for _, sys_, comp in gcs.acks_others}
                    assert others == {me}, gcs.acks_others  # seaservo's telemetry requests
                    assert vehicle.counters["ignored_foreign"] == 0  # no MANUAL_CONTROL of its
                    # seaservo dies
                    group.send("actuator", signal.SIGKILL)
                    t_kill = now()
                    events_before = len(vehicle.events)
                    time.sleep(6.0)  # beyond FS_GCS_TIMEOUT (5 s) and FS_PILOT_TIMEOUT (3 s)
                    events = list(vehicle.events)[events_before:]
                    kinds = [e.kind for e in events]
                    assert kinds == ["guided_timeout"], events
                    t_stop = events[0].time - t_kill
                    print(f"shared vehicle: guided set-point timeout {t_stop:.2f} s after the "
                          "kill; no GCS or pilot-input failsafe; armed in GUIDED")  # fmt: skip
                    refresh = cfg.mavlink.setpoint_refresh_s
                    guided_timeout = cfg.vehicle.guided_timeout_s
                    assert guided_timeout - refresh - 0.1 <= t_stop <= guided_timeout + 0.1
                    assert vehicle.armed and vehicle.mode == SubMode.GUIDED
                    assert vehicle.commanded_velocity() == (0.0, 0.0, 0.0)
                    assert not vehicle.failsafe_gcs and not vehicle.failsafe_pilot
                    # the pilot is in control
                    assert gcs.set_mode(SubMode.MANUAL) == M.MAV_RESULT_ACCEPTED
                    gcs.set_sticks(x=500)
                    assert wait_until(commanded(STICK_U), 2.0)
    finally:
        stop_plans.set()
        if publisher.is_alive():
            publisher.join(timeout=5)
        planner.close()
        observer.close()
