"""The Zenoh session of a seaservo process: opening it from the config, typed pub/sub,
liveliness, and a router opened from Python.

Owns:

- the translation of the ``[bus]`` config into a ``zenoh.Config`` (:func:`zenoh_config`):
  embedded default = peer mode on loopback, multicast scouting off, explicit
  ``tcp/127.0.0.1:PORT`` endpoints (each service listens on its own port of
  ``[bus.ports]`` and connects to the other three), so one machine needs no router;
  client mode connects to a router; :func:`open_router` opens such a router;
- :class:`Bus`, the only object a service talks to: :meth:`Bus.publish` encodes a
  message (and stamps it with Zenoh's source info: the session and publisher it came
  from, a sequence number per publisher), :meth:`Bus.subscribe` decodes, counts and drops
  bad payloads (logged once per key and kind) and never lets an exception or a slow
  consumer into Zenoh's dispatch thread (:meth:`Bus.subscribe_with_source` also hands
  over the sender's session id), :meth:`Bus.watch_liveliness` reports peers appearing
  and disappearing;
- :class:`Inbox`, the bounded queue that hands messages from Zenoh's thread to the
  service's own loop without ever blocking the producer.

Shared memory is off by default (``bus.shared_memory``): every message but a frame is
far below Zenoh's 3 KB SHM threshold, a 640x480 frame crosses loopback TCP in well under
a millisecond at 30 Hz, SHM cannot cross the tether, and segments of a process killed
with SIGKILL stay behind in /dev/shm.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh

from common import keys
from common.config import BusSection, Config
from common.messages import (
    DecodeError,
    Message,
    decode,
    encode,
)

__all__ = [
    "Bus",
    "BusError",
    "Inbox",
    "PeerChange",
    "Router",
    "Subscription",
    "endpoints",
    "open_router",
    "open_session",
    "zenoh_config",
]

log = logging.getLogger("seaservo.bus")

M = TypeVar("M", bound=Message)
T = TypeVar("T")

LOOPBACK = "127.0.0.1"


class BusError(RuntimeError):
    """The session could not be opened, or a call was made on a closed :class:`Bus`."""


def endpoints(bus: BusSection, service: str) -> tuple[list[str], list[str]]:
    """Return the (listen, connect) Zenoh endpoints of ``service`` under ``bus``.

    In client mode the session listens nowhere and connects to ``bus.connect`` (or, if
    empty, ``bus.router.listen``). In peer mode, explicit ``bus.listen`` / ``bus.connect``
    are taken as they are as soon as either is non-empty; with both empty (the embedded
    mesh) a product service listens on ``tcp/127.0.0.1:<bus.ports.service>`` and connects
    to the other three services' ports, and any other process (launcher, test, bench)
    listens nowhere and connects to all four.
    """
    if bus.mode == "client":
        return [], list(bus.connect or bus.router.listen)
    if bus.listen or bus.connect:
        return list(bus.listen), list(bus.connect)
    ports: dict[str, int] = {name: getattr(bus.ports, name) for name in keys.SERVICES}
    own = ports.get(service)
    listen = [f"tcp/{LOOPBACK}:{own}"] if own is not None else []
    connect = [f"tcp/{LOOPBACK}:{p}" for name, p in ports.items() if name != service]
    return listen, connect


def _insert(zc: zenoh.Config, key: str, value: Any) -> None:
    zc.insert_json5(key, json.dumps(value))


def _base_config(bus: BusSection, zenoh_file: str | None = None) -> zenoh.Config:
    """Return the json5 file ``zenoh_file`` (default ``bus.zenoh_config``; none: Zenoh's
    defaults) with our options inserted over it."""
    path = bus.zenoh_config if zenoh_file is None else zenoh_file
    try:
        zc = zenoh.Config.from_file(path) if path else zenoh.Config()
    except zenoh.ZError as exc:
        raise BusError(f"zenoh config {path!r}: {exc}") from exc
    _insert(zc, "scouting/multicast/enabled", bus.multicast_scouting)
    _insert(zc, "transport/shared_memory/enabled", bus.shared_memory)
    _insert(zc, "transport/link/tx/lease", bus.lease_ms)
    _insert(zc, "transport/link/tx/keep_alive", bus.keep_alive)
    return zc


def zenoh_config(cfg: Config, service: str) -> zenoh.Config:
    """Return the ``zenoh.Config`` of ``service``'s session (see :func:`endpoints`).

    The ``[bus]`` keys are inserted over the optional ``bus.zenoh_config`` json5 file,
    which contributes whatever ``[bus]`` does not set (TLS, access control, ...).
    """
    bus = cfg.bus
    zc = _base_config(bus)
    listen, connect = endpoints(bus, service)
    _insert(zc, "mode", bus.mode)
    _insert(zc, "listen/endpoints", listen)
    _insert(zc, "connect/endpoints", connect)
    return zc


class Inbox(Generic[T]):
    """A bounded thread-safe FIFO from Zenoh's dispatch thread to a service's loop.

    :meth:`put` never blocks: when full, the oldest item is dropped and counted in
    ``dropped``. :meth:`get` blocks the consumer up to ``timeout`` s.

    One consumer (the service's loop) takes from it; any thread may put. The consumer
    waits in C, on a ``queue.SimpleQueue`` holding one token per queued item (and one per
    :meth:`wake`), and takes its items without a lock (``deque`` appends and pops are
    atomic). A ``threading.Condition``'s wait is Python code: a get that wakes after a
    sleep cost ~186 us of CPU with one against ~147 us with this (``SimpleQueue`` alone
    ~118) on the 2-core machine of docs/performance.md ("Vehicle side"), and the
    actuator's loop wakes at every step.
    """

    def __init__(self, maxsize: int = 64) -> None:
        if maxsize < 1:
            raise ValueError("Inbox maxsize must be >= 1")
        self._items: collections.deque[T] = collections.deque()
        self._maxsize = maxsize
        self._put_lock = threading.Lock()  # the producers' check-and-drop
        #: one token per item in ``_items`` and per wake not yet taken
        self._tokens: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._woken = False
        self.dropped = 0

    def put(self, item: T) -> None:
        """Append ``item``, dropping the oldest one if the inbox is full; never blocks."""
        with self._put_lock:
            items = self._items
            if len(items) >= self._maxsize:
                with contextlib.suppress(IndexError):  # the consumer took it meanwhile
                    items.popleft()
                    self.dropped += 1
                    items.append(item)  # in the dropped one's place: its token stands
                    return
            items.append(item)
        self._tokens.put(None)  # after the item: a woken consumer finds it

    def get(self, timeout: float | None = None) -> T | None:
        """Return the oldest item, waiting up to ``timeout`` s (None: forever); None if none
        came, or at once after :meth:`wake`. Seldom, None also comes early: after a put
        that raced the end of the last wait or a :meth:`drain`."""
        items = self._items
        try:
            self._tokens.get(True, None if timeout is None else max(0.0, timeout))
        except queue.Empty:
            return items.popleft() if items else None  # a put racing the timeout
        if self._woken:
            self._woken = False
            if items:  # the item's token stays behind the wake's: take it too
                with contextlib.suppress(queue.Empty):
                    self._tokens.get_nowait()
        return items.popleft() if items else None

    def wake(self) -> None:
        """Make the :meth:`get` waiting now, or the next one, return at once (None when
        nothing is queued): how a stop request ends a long wait. Safe in a signal handler
        of the waiting thread (``SimpleQueue.put`` is reentrant)."""
        self._woken = True
        self._tokens.put(None)

    def drain(self) -> list[T]:
        """Return and remove every queued item, oldest first, without waiting."""
        out: list[T] = []
        items = self._items
        while items:
            try:
                out.append(items.popleft())
            except IndexError:
                break
            with contextlib.suppress(queue.Empty):  # its put may not have added it yet
                self._tokens.get_nowait()
        return out

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True, slots=True)
class PeerChange:
    """A liveliness change: ``service`` became ``alive`` (True) or vanished (False)."""

    service: str
    alive: bool


class Subscription:
    """A declared subscriber (data or liveliness); :meth:`undeclare` stops its deliveries."""

    def __init__(self, key: str, subscriber: zenoh.Subscriber[Any], owner: Bus) -> None:
        self.key = key
        self._subscriber: zenoh.Subscriber[Any] | None = subscriber
        self._owner = owner

    def undeclare(self) -> None:
        """Stop deliveries; idempotent, and a no-op after the Bus was closed."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            self._owner._forget(self)
            try:
                sub.undeclare()
            except zenoh.ZError as exc:  # the session is already gone
                log.debug("undeclare %s: %s", self.key, exc)


# Publication QoS, per topic from the topic table (``keys.TOPICS``): frames may be dropped
# when the link is congested (a fresher one follows); every other message blocks the
# publisher until Zenoh's TX queue has room: with "drop", a message queued behind a burst
# on a busy 2-core host was seen dropped after Zenoh's 1 ms wait_before_drop. A dead link
# closes its transport, so "block" does not block forever. Express sends at once instead
# of batching (lower latency for small messages).
_PRIORITY = {
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
}
_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}


class Bus:
    """A service's Zenoh session: typed publish / subscribe, liveliness, counters.

    Made by :func:`open_session`. Thread-safe. Callbacks given to :meth:`subscribe` and
    :meth:`watch_liveliness` run in Zenoh's dispatch thread: they must return quickly
    (hand the message to an :class:`Inbox`); an exception they raise is caught, counted
    and logged once per key. Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, session: zenoh.Session, vehicle_id: str, service: str) -> None:
        self.session = session
        self.vehicle_id = vehicle_id
        self.service = service
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._sn: collections.Counter[str] = collections.Counter()
        self._subscriptions: list[Subscription] = []
        self._token: zenoh.LivelinessToken | None = None
        self._counts: collections.Counter[str] = collections.Counter()
        self._rejected: collections.Counter[tuple[str, str]] = collections.Counter()
        self._logged: set[tuple[str, str]] = set()
        self._alive: set[str] = set()
        self._alive_cond = threading.Condition()
        self._alive_watch: Subscription | None = None

    # -- publishing ----------------------------------------------------------------

    def publish(self, key: str, msg: Message) -> None:
        """Encode ``msg`` (msgpack) and put it on ``key``, with the source info of this
        session's publisher and its sequence number (:meth:`subscribe_with_source`).

        Raises BusError when the bus is closed or Zenoh refuses the put, and DecodeError
        ("size") for a message above its type's size limit.
        """
        data = encode(msg)
        pub = self._publisher(key, type(msg))
        with self._lock:
            self._sn[key] += 1
            sn = self._sn[key]
        try:
            pub.put(data, source_info=zenoh.SourceInfo(pub.id, sn))
        except zenoh.ZError as exc:
            raise BusError(f"publish on {key}: {exc}") from exc
        self._count("tx")

    def has_subscribers(self, key: str, cls: type[Message]) -> bool:
        """Return True when some session (this one included) subscribes to ``key``.

        Declares the publisher of ``key`` for messages of type ``cls`` if needed.
        """
        status: Any = self._publisher(key, cls).matching_status  # a MatchingStatus at run time
        return bool(getattr(status, "matching", status))

    def _publisher(self, key: str, cls: type[Message]) -> zenoh.Publisher:
        """Return the publisher of ``key`` (messages of type ``cls``), declared on first use
        with the topic's QoS (``keys.qos_of``)."""
        with self._lock:
            if self._closed:
                raise BusError(f"publish on {key} after close")
            pub = self._publishers.get(key)
            if pub is None:
                priority, congestion, express = keys.qos_of(key)
                pub = self.session.declare_publisher(
                    key,
                    priority=_PRIORITY[priority],
                    congestion_control=_CONGESTION[congestion],
                    express=express,
                )
                self._publishers[key] = pub
            return pub

    # -- subscribing ---------------------------------------------------------------

    def subscribe(self, key: str, cls: type[M], callback: Callable[[M], None]) -> Subscription:
        """Deliver every valid ``cls`` message on ``key`` to ``callback`` (Zenoh's thread).

        A payload that fails :func:`common.messages.decode` is dropped and counted per
        kind (:meth:`rejected`), logged once per (key, kind). An exception raised by
        ``callback`` is counted as ``callback_errors`` and logged once per key.
        Returns the :class:`Subscription` (undeclared by :meth:`close` at the latest).
        """
        return self._subscribe(key, cls, lambda msg, _sample: callback(msg))

    def subscribe_with_source(
        self, key: str, cls: type[M], callback: Callable[[M, str | None], None]
    ) -> Subscription:
        """As :meth:`subscribe`, and hand ``callback`` the Zenoh session id (hex) of the
        sender too (None when the message carries no source info: a peer that is not a
        seaservo :class:`Bus`). It tells one publisher's messages from another's: a
        service's own record (its Health) names its session."""
        return self._subscribe(key, cls, lambda msg, sample: callback(msg, _source_of(sample)))

    def _subscribe(
        self, key: str, cls: type[M], deliver: Callable[[M, zenoh.Sample], None]
    ) -> Subscription:
        """Declare the subscriber of :meth:`subscribe`: decode, count, then ``deliver``."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != zenoh.SampleKind.PUT:
                    return
                payload = sample.payload
                limit = cls.MAX_SIZE
                if len(payload) > limit:  # before copying the bytes out
                    raise DecodeError("size", f"{len(payload)} B > {limit} B")
                msg = decode(payload.to_bytes(), cls)
            except DecodeError as exc:
                self._reject(str(sample.key_expr), exc)
                return
            except Exception as exc:  # never into Zenoh's thread
                self._reject(str(sample.key_expr), DecodeError("malformed", repr(exc)))
                return
            self._count("rx")
            try:
                deliver(msg, sample)
            except Exception:
                self._count("callback_errors")
                self._log_once(key, "callback", f"callback for {key} raised", exc_info=True)

        return self._declare(key, lambda: self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(
        self, service: str | None, on_change: Callable[[PeerChange], None]
    ) -> Subscription:
        """Report ``service``'s liveliness token (all services if None) to ``on_change``.

        Tokens present at declaration are reported too (alive=True); a token that goes
        (the process exited, was killed, or its lease expired) is reported alive=False.
        ``on_change`` runs in Zenoh's thread, exceptions are caught and logged once.
        """
        pattern = (
            keys.alive_key(self.vehicle_id, service)
            if service is not None
            else keys.alive_pattern(self.vehicle_id)
        )

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                name = keys.service_of_alive_key(str(sample.key_expr))
                on_change(PeerChange(name, sample.kind == zenoh.SampleKind.PUT))
            except Exception:
                self._count("callback_errors")
                self._log_once(pattern, "callback", f"liveliness callback for {pattern} raised")

        return self._declare(
            pattern,
            lambda: self.session.liveliness().declare_subscriber(pattern, on_sample, history=True),
        )

    def declare_alive(self) -> None:
        """Declare this service's liveliness token ``seaservo/<id>/alive/<service>`` (once)."""
        with self._lock:
            if self._closed:
                raise BusError("declare_alive after close")
            if self._token is None:
                key = keys.alive_key(self.vehicle_id, self.service)
                self._token = self.session.liveliness().declare_token(key)

    def alive_services(self) -> set[str]:
        """Return the services whose liveliness token is present now."""
        self._ensure_alive_watch()
        with self._alive_cond:
            return set(self._alive)

    def wait_alive(self, services: Iterable[str], timeout: float) -> bool:
        """Wait up to ``timeout`` s until every one of ``services`` is alive; return whether."""
        wanted = set(services)
        self._ensure_alive_watch()
        with self._alive_cond:
            return self._alive_cond.wait_for(lambda: wanted <= self._alive, timeout)

    def wait_gone(self, service: str, timeout: float) -> bool:
        """Wait up to ``timeout`` s until ``service``'s token is absent; return whether."""
        self._ensure_alive_watch()
        with self._alive_cond:
            return self._alive_cond.wait_for(lambda: service not in self._alive, timeout)

    # -- counters ------------------------------------------------------------------

    def rejected(self) -> dict[str, int]:
        """Return the number of rejected payloads per DecodeError kind (all keys)."""
        with self._lock:
            out: collections.Counter[str] = collections.Counter()
            for (_key, kind), n in self._rejected.items():
                out[kind] += n
            return dict(out)

    def rejected_on(self, key: str) -> dict[str, int]:
        """Return the number of rejected payloads per kind on ``key``."""
        with self._lock:
            return {kind: n for (k, kind), n in self._rejected.items() if k == key}

    def counters(self) -> dict[str, int]:
        """Return the bus counters for a Health message: "tx", "rx", "callback_errors",
        "rejected" and "rejected.<kind>" (counts since the session opened)."""
        with self._lock:
            out = {"tx": 0, "rx": 0, "callback_errors": 0, **self._counts}
            out["rejected"] = sum(self._rejected.values())
            for (_key, kind), n in self._rejected.items():
                name = f"rejected.{kind}"
                out[name] = out.get(name, 0) + n
            return out

    # -- closing -------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare subscribers, the liveliness token and publishers, then close the
        session. Idempotent. Do not call it from inside a Bus callback."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs = list(self._subscriptions)
            token, self._token = self._token, None
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for sub in subs:
            sub.undeclare()
        for entity in ([token] if token is not None else []) + pubs:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare at close: %s", exc)
        self.session.close()

    @property
    def closed(self) -> bool:
        """Return True once :meth:`close` was called."""
        return self._closed

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------

    def _declare(self, key: str, make: Callable[[], zenoh.Subscriber[Any]]) -> Subscription:
        with self._lock:
            if self._closed:
                raise BusError(f"subscribe to {key} after close")
            sub = Subscription(key, make(), self)
            self._subscriptions.append(sub)
            return sub

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subscriptions:
                self._subscriptions.remove(sub)

    def _count(self, name: str) -> None:
        with self._lock:
            self._counts[name] += 1

    def _reject(self, key: str, exc: DecodeError) -> None:
        with self._lock:
            self._rejected[(key, exc.kind)] += 1
        self._log_once(key, exc.kind, f"dropped payload on {key}: {exc}")

    def _log_once(self, key: str, kind: str, text: str, exc_info: bool = False) -> None:
        with self._lock:
            if (key, kind) in self._logged:
                return
            self._logged.add((key, kind))
        log.warning(
            "%s (further ones on this key are counted, not logged)", text, exc_info=exc_info
        )

    def _ensure_alive_watch(self) -> None:
        with self._lock:
            if self._alive_watch is not None or self._closed:
                return

        def on_change(change: PeerChange) -> None:
            with self._alive_cond:
                if change.alive:
                    self._alive.add(change.service)
                else:
                    self._alive.discard(change.service)
                self._alive_cond.notify_all()

        watch = self.watch_liveliness(None, on_change)
        with self._lock:
            if self._alive_watch is None:
                self._alive_watch = watch
                return
        watch.undeclare()


def _source_of(sample: zenoh.Sample) -> str | None:
    """Return the Zenoh session id (hex) of ``sample``'s publisher, or None if unknown."""
    info = sample.source_info
    return None if info is None else str(info.source_id.zid)


def open_session(cfg: Config, service: str, *, alive: bool = True) -> Bus:
    """Open ``service``'s Zenoh session from ``cfg.bus`` and return its :class:`Bus`.

    With ``alive`` the liveliness token ``seaservo/<id>/alive/<service>`` is declared.
    Raises BusError when Zenoh refuses the config or cannot open (e.g. a client that
    reaches no router).
    """
    keys.alive_key(cfg.bus.vehicle_id, service)  # validates the service name
    zc = zenoh_config(cfg, service)
    try:
        session = zenoh.open(zc)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open the Zenoh session of {service}: {exc}") from exc
    bus = Bus(session, cfg.bus.vehicle_id, service)
    if alive:
        try:
            bus.declare_alive()
        except Exception:
            bus.close()
            raise
    return bus


class Router:
    """A Zenoh router running inside this process (there is no zenohd to rely on)."""

    def __init__(self, session: zenoh.Session, listen: list[str]) -> None:
        self.session = session
        self.listen = listen

    def close(self) -> None:
        """Close the router; its clients lose their connection. Idempotent."""
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_router(
    cfg: Config,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    zenoh_file: str | None = None,
    extra: dict[str, Any] | None = None,
) -> Router:
    """Open a Zenoh router in this process, listening on ``bus.router.listen`` and
    connecting to ``bus.router.connect`` (or the given endpoints); return the Router.

    ``zenoh_file`` replaces ``bus.zenoh_config`` as the json5 loaded first (e.g. the
    router's access control); ``extra`` maps Zenoh config keys (``"transport/link/tls"``)
    to values inserted over everything else (e.g. certificate paths).
    Raises BusError if Zenoh cannot open it (e.g. the port is taken).
    """
    bus = cfg.bus
    zc = _base_config(bus, zenoh_file)
    for key, value in (extra or {}).items():
        _insert(zc, key, value)
    listen = list(bus.router.listen if listen is None else listen)
    _insert(zc, "mode", "router")
    _insert(zc, "listen/endpoints", listen)
    _insert(zc, "connect/endpoints", list(bus.router.connect if connect is None else connect))
    try:
        session = zenoh.open(zc)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open the Zenoh router on {listen}: {exc}") from exc
    return Router(session, listen)
