"""Probes of a deployed router for tests, run inside a network namespace.

``python tests/deploy_probe.py connect --endpoint E [--certs D --cert NAME]``: try to open
a client session to E (with the TLS identity NAME of D, or none); print JSON
``{"connected": bool, "error": str}``; exit 0.

``python tests/deploy_probe.py rogue --endpoint E --certs D --cert NAME --t0 T --dt DT
--duration S [--vehicle-id ID] [--replay]``: act as a planner: declare the planner's
liveliness token and publish a plan of full surge every step for S s; with ``--replay``
each new plan is followed by the previous one sent again, byte for byte (a replay); print
JSON ``{"published": n, "replayed": m}``.

``python tests/deploy_probe.py watch --endpoint E --duration S [--record FILE]``: wait for
the actuator, then record its Command messages for S s; print JSON with the count per
reason, the largest |u| commanded, the commands of a foreign plan (plan id >= 10**6) or
reason, the plan ids commanded out of order, and the actuator's last Health counters; with
``--record`` also write every Command and Plan with its arrival (this process's monotonic
s) to FILE (JSON).

``python tests/deploy_probe.py intrude --endpoint E [--certs D --cert NAME] --duration S``:
an intruder: try to open a session (once: a refused one is the result); if it opens,
declare the planner's liveliness token, publish a plan of full surge and a Command (reason
"intruder") every 0.15 s for S s (not with ``--listen-only``: a positive control with a
listed certificate), and subscribe to the frames (``vision/frame``, ``simplant/frame``) and
to everything (``seaservo/**``), from other sessions only; print JSON ``{"connected",
"error", "plans", "commands", "frames", "samples"}``.

``python tests/deploy_probe.py put --endpoint E --certs D --cert NAME --key K [--count N]``:
put N small payloads on the key K (a key the identity may not publish on); print JSON
``{"put": n}``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from common import keys
from common.messages import Command, Commands, Health, Plan, decode, encode


def _config(endpoint: str, certs: str | None, cert: str | None) -> zenoh.Config:
    zc = zenoh.Config()

    def put(key: str, value: Any) -> None:
        zc.insert_json5(key, json.dumps(value))

    put("mode", "client")
    put("connect/endpoints", [endpoint])
    put("scouting/multicast/enabled", False)
    put("transport/shared_memory/enabled", False)
    if certs is not None:
        d = Path(certs)
        tls: dict[str, Any] = {"root_ca_certificate": str(d / "ca.pem")}
        if cert:
            tls |= {
                "connect_certificate": str(d / f"{cert}.pem"),
                "connect_private_key": str(d / f"{cert}.key"),
                "enable_mtls": True,
            }
        put("transport/link/tls", tls)
    return zc


def _open_retrying(zc_args: tuple[str, str | None, str | None], timeout: float) -> zenoh.Session:
    """Open a session, retrying for ``timeout`` s while the router is not up yet."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(_config(*zc_args))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def connect(args: argparse.Namespace) -> dict[str, Any]:
    """Return whether a client session to ``args.endpoint`` opened."""
    try:
        session = zenoh.open(_config(args.endpoint, args.certs, args.cert))
    except zenoh.ZError as exc:
        return {"connected": False, "error": str(exc)[:300]}
    session.close()
    return {"connected": True, "error": ""}


def rogue(args: argparse.Namespace) -> dict[str, Any]:
    """Publish planner-like plans (u = 0.15 m/s) every step for ``args.duration`` s (with
    ``args.replay``, each followed by the previous one again)."""
    session = _open_retrying((args.endpoint, args.certs, args.cert), 20.0)
    vid = args.vehicle_id
    token = session.liveliness().declare_token(keys.alive_key(vid, "planner"))
    pub = session.declare_publisher(keys.plan_key(vid))
    n = replayed = 0
    previous: bytes | None = None
    t_end = time.monotonic() + args.duration
    while time.monotonic() < t_end:
        k = max(0, math.floor((time.monotonic() - args.t0) / args.dt) + 1)
        plan = Plan(
            stamp=time.monotonic(),
            k=k,
            plan_id=n,
            k_start=k,
            dt=args.dt,
            controls=[[0.15, 0.0, 0.0]] * 10,
            d_i=10,
            solve_ms=1.0,
            status="optimal",
            J=1.0,
        )
        data = encode(plan)
        pub.put(data)
        if args.replay and previous is not None:
            pub.put(previous)
            replayed += 1
        previous = data
        n += 1
        time.sleep(args.dt)
    time.sleep(0.5)
    token.undeclare()
    pub.undeclare()
    session.close()
    return {"published": n, "replayed": replayed}


def watch(args: argparse.Namespace) -> dict[str, Any]:
    """Record the actuator's commands for ``args.duration`` s once it is alive."""
    session = _open_retrying((args.endpoint, None, None), 20.0)
    vid = args.vehicle_id
    reasons: Counter[str] = Counter()
    max_u = [0.0]
    commands: list[list[Any]] = []  # [arrival, k, reason, plan_id, neutral, u]
    plans: list[list[Any]] = []  # [arrival, plan_id, k_start]
    health: dict[str, Any] = {}

    def on_command(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        for c in decode(sample.payload.to_bytes(), Commands).commands:
            reasons[c.reason] += 1
            max_u[0] = max(max_u[0], abs(c.u))
            commands.append([t, c.k, c.reason, c.plan_id, c.neutral, c.u])

    def on_plan(sample: zenoh.Sample) -> None:
        p = decode(sample.payload.to_bytes(), Plan)
        plans.append([time.monotonic(), p.plan_id, p.k_start])

    def on_health(sample: zenoh.Sample) -> None:
        h = decode(sample.payload.to_bytes(), Health)
        health.update(h.counters, alarms=list(h.alarms), state=h.state)

    deadline = time.monotonic() + 30.0
    alive = False
    while time.monotonic() < deadline and not alive:
        alive = bool(list(session.liveliness().get(keys.alive_key(vid, "actuator"), timeout=1.0)))
        if not alive:
            time.sleep(0.2)
    subs = [
        session.declare_subscriber(keys.command_key(vid), on_command),
        session.declare_subscriber(keys.plan_key(vid), on_plan),
        session.declare_subscriber(keys.health_key(vid, "actuator"), on_health),
    ]
    time.sleep(args.duration)
    for sub in subs:
        sub.undeclare()
    session.close()
    if args.record:
        Path(args.record).write_text(json.dumps({"commands": commands, "plans": plans}))
    driven = [c[3] for c in commands if c[2] == "plan"]
    return {
        "actuator_alive": alive,
        "reasons": dict(reasons),
        "max_u": max_u[0],
        "foreign": sum(c[3] >= FOREIGN_ID or c[2] == "intruder" for c in commands),
        "out_of_order": sum(b < a for a, b in itertools.pairwise(driven)),
        "actuator_health": health,
    }


#: plan ids (and the Command plan_id) of the intruder probe: no planner of ours reaches them
FOREIGN_ID = 10**6


def intrude(args: argparse.Namespace) -> dict[str, Any]:
    """Try to open a session; if it opens, publish plans and commands and subscribe to the
    frames and to everything for ``args.duration`` s; return what it did and received."""
    try:
        session = zenoh.open(_config(args.endpoint, args.certs, args.cert))
    except zenoh.ZError as exc:
        return {"connected": False, "error": str(exc)[:300], "plans": 0, "commands": 0,
                "frames": 0, "samples": 0}  # fmt: skip
    vid = args.vehicle_id
    got = Counter[str]()

    def count(kind: str) -> Any:
        return lambda _sample: got.update([kind])

    remote = zenoh.Locality.REMOTE  # not its own puts, which a session hears itself
    subs = [
        session.declare_subscriber(
            keys.wake_frame_key(vid), count("frames"), allowed_origin=remote
        ),
        session.declare_subscriber(keys.frame_key(vid), count("frames"), allowed_origin=remote),
        session.declare_subscriber("seaservo/**", count("samples"), allowed_origin=remote),
    ]
    token = (
        None
        if args.listen_only
        else session.liveliness().declare_token(keys.alive_key(vid, "planner"))
    )
    sent = Counter[str]()
    t_end = time.monotonic() + args.duration
    k = 0
    while args.listen_only and time.monotonic() < t_end:
        time.sleep(0.1)
    while time.monotonic() < t_end:
        k += 1
        plan = Plan(stamp=time.monotonic(), k=k, plan_id=FOREIGN_ID + k, k_start=k, dt=0.15,
                    controls=[[0.2, 0.0, 0.0]] * 10, d_i=10, solve_ms=1.0, status="optimal",
                    J=1.0)  # fmt: skip
        session.put(keys.plan_key(vid), encode(plan))
        sent["plans"] += 1
        cmd = Command(stamp=time.monotonic(), k=k, u=0.2, w=0.0, r=0.0, mode="guided",
                      neutral=False, plan_id=FOREIGN_ID, reason="intruder")  # fmt: skip
        session.put(keys.command_key(vid), encode(Commands(stamp=cmd.stamp, k=k, commands=[cmd])))
        sent["commands"] += 1
        time.sleep(0.15)
    time.sleep(0.5)
    if token is not None:
        token.undeclare()
    for sub in subs:
        sub.undeclare()
    session.close()
    return {"connected": True, "error": "", "plans": sent["plans"], "commands": sent["commands"],
            "frames": got["frames"], "samples": got["samples"]}  # fmt: skip


def put(args: argparse.Namespace) -> dict[str, Any]:
    """Put ``args.count`` payloads on ``args.key``, 0.1 s apart."""
    session = _open_retrying((args.endpoint, args.certs, args.cert), 20.0)
    for _ in range(args.count):
        session.put(args.key, b"probe")
        time.sleep(0.1)
    time.sleep(0.3)
    session.close()
    return {"put": args.count}


def main() -> int:
    """Run one probe; print its JSON result; return 0."""
    parser = argparse.ArgumentParser()
    parser.add_argument("probe", choices=["connect", "rogue", "watch", "put", "intrude"])
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--certs")
    parser.add_argument("--cert")
    parser.add_argument("--t0", type=float, default=0.0)
    parser.add_argument("--dt", type=float, default=0.15)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--vehicle-id", default="rov1")
    parser.add_argument("--key", default="")
    parser.add_argument("--count", type=int, default=3)
    parser.add_argument("--replay", action="store_true")
    parser.add_argument("--listen-only", action="store_true")
    parser.add_argument("--record", default="")
    args = parser.parse_args()
    probes = {"connect": connect, "rogue": rogue, "watch": watch, "put": put, "intrude": intrude}
    result = probes[args.probe](args)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
