"""Fault tolerance: bad input on every subscribed key (docs/failure-modes.md), on the
distributed system.

The four services run as processes in closed loop (simplant's vehicle behind a UDP relay
that decodes every datagram going to the vehicle). Once the mission runs, at least
10,000 generated payloads per subscribed key (``keys.subscribed_keys``) are put on the
bus: truncations, bit flips, wrong types, wrong schema versions, NaN and infinity, huge
sizes (a few 3 MB blobs), msgpack of the wrong shape, and on the plan key valid-looking
plans with out-of-range controls and plans for past steps. Every one is checked here to
be refused (by the decoder, or for those plans by the actuator's buffer) before it is
sent. Then: every service is still alive and the mission goes on (fresh estimates, plans
and plan controls after the fuzz), the rejections are counted in each service's Health
(the bus may drop some of a burst: at least 90 % must be counted), each kind is logged
once per key, and no out-of-range or non-finite control ever reached MAVLink. The camera
streams off the bus (RTP, as a BlueROV2's): garbage on its UDP port is
tests/test_camera_stream.py's.
"""

from __future__ import annotations

import math
import random
import re
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgspec
from _mavlink_support import UdpRelay
from test_mavlink_router import _Sniffer

from common import keys
from common.bus import open_session
from common.clock import now
from common.config import build_config
from common.keys import SERVICES
from common.messages import (
    Command,
    Commands,
    DecodeError,
    Estimate,
    Frame,
    Health,
    Message,
    Plan,
    PowerCommand,
    VehicleStatus,
    decode,
)
from seaservo.demo import PILOTLESS, DistributedRun
from seaservo.procs import (
    ProcessGroup,
    ServiceSpec,
    free_udp_port,
    nested,
    peer_port_overrides,
    stream_port_overrides,
    write_toml,
)

PER_KEY = 10_000
BIG = 3 * 1024 * 1024
CHUNK = 250  # payloads put between two short pauses (Zenoh drops what it cannot route)
PLAN_CHUNK = 16


def _valid(cls: type[Message]) -> Message:
    """One valid, harmless instance of ``cls`` (stamped in the past, of no wake)."""
    if cls is Frame:
        return Frame(stamp=0.0, k=0, seq=1, camera_stamp=0.0, width=4, height=2,
                     encoding="gray8", data=bytes(8))  # fmt: skip
    if cls is Estimate:
        return Estimate(stamp=0.0, k=0, ok=True, frame_stamp=0.0, state=[-1.2, 0.45, 0.1, 0.4],
                        covariance=[1e-4, 1e-4, 1e-4, 1e-3], n_corners=4)  # fmt: skip
    if cls is PowerCommand:
        return PowerCommand(stamp=0.0, k=0, target="vision", state="asleep", wake_id=1)
    if cls is VehicleStatus:
        return VehicleStatus(stamp=0.0, k=0, armed=True, mode="GUIDED", attitude=[0.0] * 3,
                             depth=2.0, link_ok=True, engaged=True)  # fmt: skip
    if cls is Plan:
        return Plan(stamp=0.0, k=0, plan_id=1, k_start=0, dt=0.15, controls=[[0.1, 0.0, 0.0]] * 2,
                    d_i=1, solve_ms=1.0, status="optimal", J=1.0)  # fmt: skip
    if cls is Command:
        return Command(stamp=0.0, k=-1, u=0.0, w=0.0, r=0.0, mode="guided", neutral=True,
                       reason="start")  # fmt: skip
    if cls is Commands:
        return Commands(stamp=0.0, k=-1, commands=[_valid(Command)])  # type: ignore[list-item]
    raise AssertionError(cls)


def _rejected(data: bytes, cls: type[Message]) -> bool:
    try:
        decode(data, cls)
    except DecodeError:
        return True
    return False


_WRONG = ["x", [1, "a"], {"a": 1}, b"\x00\x01", None, True, [[1.0, 2.0]], 2**70 // 2**7]
_SCHEMAS = [0, 2, 3, -1, 255, "1", True, 1.0, None, [1]]
_BAD_FLOATS = [math.nan, math.inf, -math.inf]


def bad_payloads(cls: type[Message], n: int, rng: random.Random) -> list[bytes]:
    """``n`` (or a few more) payloads for ``cls``'s key, every one refused by ``decode``."""
    base = msgspec.to_builtins(_valid(cls), builtin_types=(bytes,))
    enc = msgspec.msgpack.encode(base)
    fields = [f for f in base if f != "msg"]
    numeric = [f for f, v in base.items() if isinstance(v, float)]
    vectors = [f for f, v in base.items() if isinstance(v, list) and v]
    out: list[bytes] = [b"\x00" * BIG, b"\xc1" * BIG, msgspec.msgpack.encode({"x": b"1" * BIG})]
    out.append(b"\x00" * (cls.MAX_SIZE + 1))

    def table(**changes: Any) -> bytes:
        t = dict(base)
        t.update(changes)
        return msgspec.msgpack.encode(t)

    makers = [
        lambda: enc[: rng.randrange(len(enc))],  # truncated
        lambda: bytes(b ^ (1 << rng.randrange(8)) if rng.random() < 0.05 else b for b in enc),
        lambda: table(**{rng.choice(fields): rng.choice(_WRONG)}),  # wrong types
        lambda: table(schema=rng.choice(_SCHEMAS)),  # wrong schema version
        lambda: table(**{rng.choice(numeric): rng.choice(_BAD_FLOATS)}),
        lambda: table(**{f: [rng.choice(_BAD_FLOATS)] * len(base[f]) for f in vectors[:1]}),
        lambda: msgspec.msgpack.encode(rng.choice(_WRONG)),  # msgpack of the wrong shape
        lambda: table(k=-rng.randrange(2, 10**6)),  # out of range
        lambda: table(zz=1),  # unknown field
        lambda: enc + bytes([rng.randrange(256)]),  # trailing byte
    ]
    while len(out) < n:
        data = rng.choice(makers)()
        if _rejected(data, cls):
            out.append(data)
    return out


def bad_plans(n: int, u_bar: float) -> list[bytes]:
    """Plans the decoder accepts but the actuator must refuse: controls of 5 m/s (out of
    the input box), and plans for steps long past."""
    out = []
    for i in range(n):
        if i % 2:
            controls, k_start = [[5.0, 0.0, 0.0]] * 3, 10**6
        else:
            controls, k_start = [[0.1, 0.0, 0.0]] * 3, 0
        plan = Plan(stamp=now(), k=0, plan_id=10**6 + i, k_start=k_start, dt=0.15,
                    controls=controls, d_i=1, solve_ms=1.0, status="optimal", J=1.0)  # fmt: skip
        assert not plan.within_box(u_bar, 1.0, 1.0) or k_start == 0
        out.append(msgspec.msgpack.encode(plan))
    return out


def _counter(rec: DistributedRun, service: str, name: str) -> int:
    with rec.lock:
        h = rec.health.get(service)
    return 0 if h is None else int(h.counters.get(name, 0))


def test_every_service_survives_10000_bad_payloads_per_key(tmp_path: Path) -> None:
    udp = free_udp_port()
    pre = build_config(None, peer_port_overrides())
    sniffer = _Sniffer(pre.limits.u_bar, pre.limits.w_bar, pre.limits.r_bar)
    relay = UdpRelay(udp, tap=sniffer)
    overrides = (
        peer_port_overrides()
        | PILOTLESS
        | stream_port_overrides()
        | {
            "scenario.t0": now() + 8.0,
            "mavlink.url": f"udpin:127.0.0.1:{udp}",
            "vehicle.url": f"udpout:127.0.0.1:{relay.master_port}",
            "services.health_period_s": 0.3,
        }
    )
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "f.toml", nested(overrides))
    vid = cfg.bus.vehicle_id
    rng = random.Random(8)
    t_gen = time.perf_counter()
    payloads: dict[str, list[bytes]] = {}
    owner: dict[str, str] = {}
    for service in SERVICES:
        for key in keys.subscribed_keys(vid, service, zenoh_frames=cfg.vision.source == "sim"):
            if service == "planner" and key == keys.command_key(vid):
                continue  # heard only until its mission started (its step clock): not now
            cls = keys.message_type_of(key)
            payloads[key] = bad_payloads(cls, PER_KEY, rng)
            owner[key] = service
    plan_key = keys.plan_key(vid)
    plans = bad_plans(2000, cfg.limits.u_bar)
    # the camera streams off the bus (RTP): vision subscribes to its power commands only;
    # the planner reads actuator/status (engaged), and actuator/command (its step clock)
    # only until its mission has started
    assert len(payloads) == 5 and all(len(v) >= PER_KEY for v in payloads.values())
    payloads[plan_key] += plans  # 12,000 on the plan key
    print(f"generated {sum(map(len, payloads.values()))} payloads on {len(payloads)} keys in "
          f"{time.perf_counter() - t_gen:.1f} s")  # fmt: skip

    rec = DistributedRun()
    observer = open_session(cfg, "launcher", alive=False)
    observer.subscribe(keys.health_pattern(vid), Health, rec.on_health)
    observer.subscribe(keys.command_key(vid), Commands, rec.on_commands)
    observer.subscribe(keys.plan_key(vid), Plan, rec.on_plan)
    observer.subscribe(keys.estimate_key(vid), Estimate, rec.on_estimate)
    observer.watch_liveliness(None, rec.on_peer)
    specs = [ServiceSpec(n) for n in SERVICES]
    try:
        with relay, ProcessGroup(specs, config=cfg_file, log_dir=tmp_path / "logs") as group:
            group.start()
            group.wait_alive(observer, timeout=30.0)
            # the mission runs: plan controls reach the vehicle (the routes all exist)
            deadline = now() + 30.0
            while now() < deadline and not any(c.reason == "plan" for c in rec.command_log):
                time.sleep(0.1)
            assert any(c.reason == "plan" for c in rec.command_log), group.log_tail("planner")
            assert all(_counter(rec, s, "bus.rejected") == 0 for s in SERVICES)
            t_fuzz = now()
            sent = Counter[str]()
            for key, datas in payloads.items():
                # the plans that decode go through the actuator's inbox (64 deep): slower
                chunk = PLAN_CHUNK if key == plan_key else CHUNK
                for i in range(0, len(datas), chunk):
                    for data in datas[i : i + chunk]:
                        observer.session.put(key, data)
                    sent[owner[key]] += len(datas[i : i + chunk])
                    time.sleep(0.01)
            t_sent = now()
            print(f"put {sum(sent.values())} payloads in {t_sent - t_fuzz:.1f} s")

            def counted(service: str) -> int:
                n = _counter(rec, service, "bus.rejected")
                if service == "actuator":
                    n += sum(_counter(rec, service, f"plans_rejected.{k}") for k in ("past", "box"))
                return n

            deadline = now() + 15.0
            while now() < deadline and any(counted(s) < 0.9 * sent[s] for s in SERVICES):
                time.sleep(0.3)
            time.sleep(1.0)  # the counts settle (the last Health of each)
            for s in SERVICES:
                print(f"{s}: {counted(s)} of {sent[s]} rejected payloads counted "
                      f"({100.0 * counted(s) / sent[s]:.1f} %)")  # fmt: skip
                assert counted(s) >= 0.9 * sent[s], (s, counted(s), sent[s])
            refused = sum(_counter(rec, "actuator", f"plans_rejected.{k}") for k in ("past", "box"))
            print(f"actuator: {refused} of {len(plans)} decodable bad plans refused (past, box)")
            assert refused >= 0.9 * len(plans)
            # every service is alive and the mission goes on after the fuzz
            assert all(group.poll(s) is None for s in SERVICES), group.running()
            assert observer.alive_services() >= set(SERVICES)
            with rec.lock:
                gone = [(s, t) for t, s, alive in rec.liveliness if not alive and t > t_fuzz]
            assert not gone, gone
            deadline = now() + 15.0

            def fresh() -> tuple[bool, bool, bool]:
                with rec.lock:
                    return (
                        any(e.ok and e.stamp > t_sent for e in rec.estimates),
                        any(p.stamp > t_sent and p.plan_id < 10**6 for p in rec.plans),
                        any(c.reason == "plan" and c.stamp > t_sent for c in rec.command_log),
                    )

            while now() < deadline and not all(fresh()):
                time.sleep(0.2)
            assert all(fresh()), fresh()
            results = group.stop()
        assert all(r.returncode == 0 for r in results.values()), results
    finally:
        observer.close()
    # each kind logged once per key
    for key, service in owner.items():
        text = (tmp_path / "logs" / f"{service}.log").read_text(errors="replace")
        kinds = Counter(re.findall(rf"dropped payload on {re.escape(key)}: (\w+):", text))
        assert kinds and all(n == 1 for n in kinds.values()), (key, kinds)
        print(f"{key}: logged once each: {sorted(kinds)}")
    act = (tmp_path / "logs" / "actuator.log").read_text(errors="replace")
    for what in ("< current step", "outside the box"):
        lines = re.findall(rf"actuator: rejected plan \d+: .*{what}.*", act)
        assert len(lines) == 1, (what, lines)
    # nothing out of range or non-finite reached MAVLink
    with sniffer.lock:
        assert not sniffer.violations, sniffer.violations[:5]
        n_set, n_man = len(sniffer.setpoints), len(sniffer.manual)
    print(f"MAVLink: {n_set} set-points, {n_man} MANUAL_CONTROL, all within the box")
    assert n_set + n_man > 0
