"""Zenoh sessions from the config: loopback exchange, bad payloads dropped and counted,
callbacks that raise, liveliness of a killed process, client mode through a router."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import keys
from common.bus import Bus, BusError, Inbox, PeerChange, open_router, open_session, zenoh_config
from common.config import Config, build_config
from common.messages import Estimate, Plan, Truth
from seaservo.procs import (
    ProcessGroup,
    ServiceSpec,
    free_tcp_ports,
    nested,
    peer_port_overrides,
    write_toml,
)

PEER = Path(__file__).with_name("bus_peer.py")


def plan(k: int) -> Plan:
    return Plan(
        stamp=time.monotonic(), k=k, plan_id=k, k_start=k + 1, dt=0.15,
        controls=[[0.1, 0.0, 0.0]], d_i=1, solve_ms=1.0, status="optimal", J=0.5,
    )  # fmt: skip


def wait_for(predicate: Callable[[], bool], timeout: float) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout`` s pass; return it."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def pair_configs() -> tuple[Config, Config]:
    """Two configs with explicit endpoints: the first listens, the second connects."""
    (port,) = free_tcp_ports(1)
    endpoint = [f"tcp/127.0.0.1:{port}"]
    listener = build_config(None, {"bus.listen": endpoint, "bus.connect": []})
    dialer = build_config(None, {"bus.listen": [], "bus.connect": endpoint})
    return listener, dialer


@pytest.fixture
def pair() -> Iterator[tuple[Bus, Bus]]:
    listener, dialer = pair_configs()
    a = open_session(listener, "actuator")
    try:
        b = open_session(dialer, "planner")
    except BaseException:
        a.close()
        raise
    try:
        assert a.wait_alive(["planner"], 5.0) and b.wait_alive(["actuator"], 5.0)
        yield a, b
    finally:
        b.close()
        a.close()


def test_session_config_is_loopback_peer_without_multicast_or_shm() -> None:
    cfg = build_config(None, {"bus.ports.vision": 17452})
    zc = zenoh_config(cfg, "vision")
    assert json.loads(zc.get_json("mode")) == "peer"
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17452"]
    connect = json.loads(zc.get_json("connect/endpoints"))
    assert sorted(connect) == sorted(
        f"tcp/127.0.0.1:{p}" for p in (cfg.bus.ports.simplant, cfg.bus.ports.planner, 7454)
    )
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zc.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(zc.get_json("transport/link/tx/lease")) == cfg.bus.lease_ms
    # A process that is not one of the four services listens nowhere.
    assert json.loads(zenoh_config(cfg, "launcher").get_json("listen/endpoints")) == []


def test_zenoh_json5_file_is_merged_under_the_bus_keys(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", transport: { unicast: { max_links: 3 } } } // json5\n')
    cfg = build_config(None, {"bus.zenoh_config": str(f)})
    zc = zenoh_config(cfg, "planner")
    assert json.loads(zc.get_json("transport/unicast/max_links")) == 3
    assert json.loads(zc.get_json("mode")) == "peer"  # [bus] wins


def test_two_sessions_on_loopback_exchange_messages(pair: tuple[Bus, Bus]) -> None:
    actuator, planner = pair
    inbox: Inbox[Plan] = Inbox()
    actuator.subscribe(keys.plan_key("rov1"), Plan, inbox.put)
    assert wait_for(lambda: planner.has_subscribers(keys.plan_key("rov1"), Plan), 2.0)
    for k in range(5):
        planner.publish(keys.plan_key("rov1"), plan(k))
    got = [inbox.get(timeout=2.0) for _ in range(5)]
    assert [p.k for p in got if p is not None] == [0, 1, 2, 3, 4]
    assert actuator.counters()["rx"] == 5 and planner.counters()["tx"] == 5


def test_bad_payloads_are_dropped_counted_per_kind_and_logged_once(
    pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture
) -> None:
    actuator, planner = pair
    key = keys.plan_key("rov1")
    inbox: Inbox[Plan] = Inbox()
    actuator.subscribe(key, Plan, inbox.put)
    assert wait_for(lambda: planner.has_subscribers(key, Plan), 2.0)
    good = planner
    caplog.set_level(logging.WARNING, logger="seaservo.bus")
    raw = planner.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    from common.messages import encode

    data = encode(plan(1))
    for _ in range(3):
        raw.put(data[:10])  # truncated
    raw.put(b"\x00" * (70 * 1024))  # size
    raw.put(encode(Truth(stamp=0.0, k=0, state=[0, 0, 0, 0])))  # message of another type
    good.publish(key, plan(2))
    assert (msg := inbox.get(timeout=2.0)) is not None and msg.k == 2
    # The raw puts travel at another priority than plans: they may arrive after plan 2.
    assert wait_for(lambda: actuator.counters()["rejected"] >= 5, 2.0)
    raw.undeclare()
    assert actuator.rejected_on(key) == {"truncated": 3, "size": 1, "message": 1}
    assert actuator.counters()["rejected"] == 5
    logged = [r.getMessage() for r in caplog.records if "dropped payload" in r.getMessage()]
    assert len(logged) == 3 and all(key in line for line in logged)


def test_a_raising_callback_does_not_stop_later_deliveries(pair: tuple[Bus, Bus]) -> None:
    actuator, planner = pair
    seen: list[int] = []
    done = threading.Event()

    def fragile(p: Plan) -> None:
        seen.append(p.k)
        if len(seen) == 5:
            done.set()
        if p.k % 2 == 0:
            raise RuntimeError("consumer bug")

    actuator.subscribe(keys.plan_key("rov1"), Plan, fragile)
    assert wait_for(lambda: planner.has_subscribers(keys.plan_key("rov1"), Plan), 2.0)
    for k in range(5):
        planner.publish(keys.plan_key("rov1"), plan(k))
    assert done.wait(2.0)
    assert seen == [0, 1, 2, 3, 4]
    assert actuator.counters()["callback_errors"] == 3


def test_closing_a_peer_is_seen_by_watch_liveliness(pair: tuple[Bus, Bus]) -> None:
    actuator, planner = pair
    changes: Inbox[PeerChange] = Inbox()
    actuator.watch_liveliness("planner", changes.put)
    first = changes.get(timeout=2.0)
    assert first is not None and (first.service, first.alive) == ("planner", True)
    planner.close()
    gone = changes.get(timeout=2.0)
    assert gone is not None and (gone.service, gone.alive) == ("planner", False)
    assert actuator.wait_gone("planner", 1.0)


def test_closed_bus_refuses_to_publish_and_close_is_idempotent(pair: tuple[Bus, Bus]) -> None:
    _, planner = pair
    planner.subscribe(keys.estimate_key("rov1"), Plan, lambda _: None)
    planner.close()
    planner.close()
    with pytest.raises(BusError):
        planner.publish(keys.plan_key("rov1"), plan(0))


def test_killed_process_liveliness_loss_is_seen_within_100_ms(tmp_path: Path) -> None:
    (port,) = free_tcp_ports(1)
    endpoint = [f"tcp/127.0.0.1:{port}"]
    cfg_file = write_toml(
        tmp_path / "peer.toml", nested({"bus.listen": [], "bus.connect": endpoint})
    )
    watcher = open_session(build_config(None, {"bus.listen": endpoint}), "launcher")
    try:
        lost: list[float] = []
        got_lost = threading.Event()

        def on_change(change: PeerChange) -> None:
            if not change.alive:
                lost.append(time.monotonic())
                got_lost.set()

        watcher.watch_liveliness("vision", on_change)
        argv = [sys.executable, str(PEER), "--config", str(cfg_file), "--service", "vision"]
        with ProcessGroup([ServiceSpec("vision", argv)], log_dir=tmp_path) as group:
            group.wait_alive(watcher, timeout=10.0)
            t_kill = time.monotonic()
            group.send("vision", signal.SIGKILL)
            assert got_lost.wait(2.0), "liveliness loss not seen"
            results = group.stop()
        assert lost[0] - t_kill < 0.100
        assert results["vision"].returncode == -signal.SIGKILL
    finally:
        watcher.close()


def test_clients_exchange_through_a_router_opened_from_python() -> None:
    (port,) = free_tcp_ports(1)
    overrides: dict[str, Any] = {
        "bus.mode": "client",
        "bus.router.listen": [f"tcp/127.0.0.1:{port}"],
    }
    cfg = build_config(None, overrides)
    with (
        open_router(cfg),
        open_session(cfg, "vision") as vision,
        open_session(cfg, "planner") as planner,
    ):
        assert planner.wait_alive(["vision"], 5.0)
        inbox: Inbox[Truth] = Inbox()
        planner.subscribe(keys.truth_key("rov1"), Truth, inbox.put)
        assert wait_for(lambda: vision.has_subscribers(keys.truth_key("rov1"), Truth), 2.0)
        vision.publish(keys.truth_key("rov1"), Truth(stamp=0.0, k=7, state=[-1, 0, 0, 0]))
        got = inbox.get(timeout=2.0)
        assert got is not None and got.k == 7


def test_client_without_a_router_fails_with_bus_error() -> None:
    (port,) = free_tcp_ports(1)
    cfg = build_config(None, {"bus.mode": "client", "bus.connect": [f"tcp/127.0.0.1:{port}"]})
    with pytest.raises(BusError, match="planner"):
        open_session(cfg, "planner")


def test_embedded_mesh_connects_services_and_survives_a_restart() -> None:
    cfg = build_config(None, peer_port_overrides())  # the default mesh on free ports
    launcher = open_session(cfg, "launcher", alive=False)
    vision = open_session(cfg, "vision")
    try:
        planner = open_session(cfg, "planner")
        assert launcher.wait_alive(["vision", "planner"], 5.0)
        key = keys.estimate_key("rov1")
        for _round in range(2):  # the second round after the planner restarted
            inbox: Inbox[Estimate] = Inbox()
            planner.subscribe(key, Estimate, inbox.put)
            assert wait_for(lambda: vision.has_subscribers(key, Estimate), 5.0)
            vision.publish(
                key, Estimate(stamp=0.0, k=1, ok=False, frame_stamp=0.0, reason="no target")
            )
            got = inbox.get(timeout=2.0)
            assert got is not None and got.reason == "no target"
            planner.close()
            assert launcher.wait_gone("planner", 2.0)
            planner = open_session(cfg, "planner")
            assert launcher.wait_alive(["planner"], 5.0)
        planner.close()
    finally:
        vision.close()
        launcher.close()


def test_inbox_wake_ends_a_long_wait_and_stop_event_runs_its_callbacks() -> None:
    """A stop request wakes a service loop blocked on an inbox at once, not at its timeout
    (the vision service waits up to a health period while asleep)."""
    import threading
    import time

    from common.bus import Inbox
    from common.service_main import StopEvent

    inbox: Inbox[int] = Inbox()
    stop = StopEvent()
    stop.on_set(inbox.wake)
    got: list[object] = []

    def wait() -> None:
        got.append(inbox.get(timeout=30.0))

    t = threading.Thread(target=wait)
    t0 = time.monotonic()
    t.start()
    time.sleep(0.2)
    stop.set()
    t.join(timeout=5.0)
    assert not t.is_alive() and got == [None]
    assert time.monotonic() - t0 < 5.0
    inbox.put(7)
    assert inbox.get(timeout=0.0) == 7  # a wake does not swallow items
    late: list[int] = []
    stop.on_set(lambda: late.append(1))  # registered after the stop: runs at once
    assert late == [1]


def test_inbox_keeps_order_drops_the_oldest_and_never_wakes_early_or_late() -> None:
    """The inbox's FIFO and its wait: the oldest dropped (counted) when full; a drained or
    emptied inbox waits its whole timeout (no stale wake-up); a put from another thread
    ends a wait at once; three producers' items all arrive, each producer's in order."""
    import threading
    import time

    inbox: Inbox[int] = Inbox(maxsize=3)
    for i in range(5):
        inbox.put(i)
    assert inbox.dropped == 2 and len(inbox) == 3
    assert [inbox.get(timeout=0.0) for _ in range(3)] == [2, 3, 4]
    assert inbox.get(timeout=-1.0) is None  # empty: None at once, also for a past deadline
    inbox.put(9)
    assert inbox.drain() == [9]
    for wait_s in (0.0, 0.2):  # after a drain, and after the last item was taken
        t0 = time.monotonic()
        assert inbox.get(timeout=wait_s) is None
        assert wait_s - 0.01 <= time.monotonic() - t0 < wait_s + 1.0
        inbox.put(1)
        assert inbox.get() == 1

    timer = threading.Timer(0.2, inbox.put, args=(5,))
    t0 = time.monotonic()
    timer.start()
    assert inbox.get(timeout=10.0) == 5
    assert time.monotonic() - t0 < 5.0
    timer.join()

    many: Inbox[tuple[int, int]] = Inbox(maxsize=100_000)
    n = 3000

    def produce(p: int) -> None:
        for i in range(n):
            many.put((p, i))

    producers = [threading.Thread(target=produce, args=(p,)) for p in range(3)]
    for t in producers:
        t.start()
    got: list[tuple[int, int]] = []
    deadline = time.monotonic() + 30.0
    while len(got) < 3 * n and time.monotonic() < deadline:
        item = many.get(timeout=1.0)
        if item is not None:
            got.append(item)
    for t in producers:
        t.join()
    assert len(got) == 3 * n and many.dropped == 0 and many.get(timeout=0.0) is None
    for p in range(3):
        assert [i for q, i in got if q == p] == list(range(n))


def test_frame_encoding_is_checked() -> None:
    from common.config import ConfigError, default_config

    assert default_config().simplant.frame_encoding == "gray8"
    assert default_config(simplant__frame_encoding="bgr8").simplant.frame_encoding == "bgr8"
    with pytest.raises(ConfigError, match="frame_encoding"):
        default_config(simplant__frame_encoding="rgb8")
