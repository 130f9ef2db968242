"""Probes of a deployed router for tests, run inside a network namespace.

``python tests/deploy_probe.py connect --endpoint E [--certs D --cert NAME]``: try to open
a client session to E (with the TLS identity NAME of D, or none); print JSON
``{"connected": bool, "error": str}``; exit 0.

``python tests/deploy_probe.py rogue --endpoint E --certs D --cert NAME --t0 T --dt DT
--duration S [--vehicle-id ID]``: act as a planner: declare the planner's liveliness token
and publish a plan of full surge every step for S s; print JSON ``{"published": n}``.

``python tests/deploy_probe.py watch --endpoint E --duration S``: wait for the actuator,
then record its Command messages for S s; print JSON with the count per reason and the
largest |u| commanded.

``python tests/deploy_probe.py put --endpoint E --certs D --cert NAME --key K [--count N]``:
put N small payloads on the key K (a key the identity may not publish on); print JSON
``{"put": n}``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from common import keys
from common.messages import Command, Plan, decode, encode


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
    """Publish planner-like plans (u = 0.15 m/s) every step for ``args.duration`` s."""
    session = _open_retrying((args.endpoint, args.certs, args.cert), 20.0)
    vid = args.vehicle_id
    token = session.liveliness().declare_token(keys.alive_key(vid, "planner"))
    pub = session.declare_publisher(keys.plan_key(vid))
    n = 0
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
        pub.put(encode(plan))
        n += 1
        time.sleep(args.dt)
    time.sleep(0.5)
    token.undeclare()
    pub.undeclare()
    session.close()
    return {"published": n}


def watch(args: argparse.Namespace) -> dict[str, Any]:
    """Record the actuator's commands for ``args.duration`` s once it is alive."""
    session = _open_retrying((args.endpoint, None, None), 20.0)
    vid = args.vehicle_id
    reasons: Counter[str] = Counter()
    max_u = [0.0]

    def on_command(sample: zenoh.Sample) -> None:
        c = decode(sample.payload.to_bytes(), Command)
        reasons[c.reason] += 1
        max_u[0] = max(max_u[0], abs(c.u))

    deadline = time.monotonic() + 30.0
    alive = False
    while time.monotonic() < deadline and not alive:
        alive = bool(list(session.liveliness().get(keys.alive_key(vid, "actuator"), timeout=1.0)))
        if not alive:
            time.sleep(0.2)
    sub = session.declare_subscriber(keys.command_key(vid), on_command)
    time.sleep(args.duration)
    sub.undeclare()
    session.close()
    return {"actuator_alive": alive, "reasons": dict(reasons), "max_u": max_u[0]}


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
    parser.add_argument("probe", choices=["connect", "rogue", "watch", "put"])
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--certs")
    parser.add_argument("--cert")
    parser.add_argument("--t0", type=float, default=0.0)
    parser.add_argument("--dt", type=float, default=0.15)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--vehicle-id", default="rov1")
    parser.add_argument("--key", default="")
    parser.add_argument("--count", type=int, default=3)
    args = parser.parse_args()
    probes = {"connect": connect, "rogue": rogue, "watch": watch, "put": put}
    result = probes[args.probe](args)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
