"""The start-up the service processes share (``python -m services.<name>``).

Owns: the command line (``--config``, ``--log-level``, plus a service's own options),
logging, loading the config once (refused: exit 2), SIGINT / SIGTERM as a stop event,
opening the Zenoh session (failed: exit 1), building the service before its liveliness
token says it is ready, and closing the session whatever happens. Used by vision,
simplant, the planner and the actuator; the recorder keeps its own start-up (its Rerun
stream is opened before and closed after the bus session). Nothing runs at import time.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence

from common.bus import Bus, open_session
from common.config import Config, ConfigError, load_config

__all__ = ["StopEvent", "serve"]


class StopEvent(threading.Event):
    """The stop request of a service: an Event that also runs the callbacks registered
    with :meth:`on_set` when set (e.g. :meth:`common.bus.Inbox.wake`), so that a loop
    blocked on an inbox for a long time ends at once instead of at its next timeout."""

    def __init__(self) -> None:
        super().__init__()
        self._callbacks: list[Callable[[], None]] = []

    def on_set(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` when the event is set (at once if it already is)."""
        self._callbacks.append(callback)
        if self.is_set():
            callback()

    def set(self) -> None:
        """Set the event, then run the registered callbacks."""
        super().set()
        for callback in list(self._callbacks):
            callback()


#: builds the service from (config, bus, stop, the parsed command line) and returns its
#: run function (-> exit code)
ServiceFactory = Callable[[Config, Bus, StopEvent, argparse.Namespace], Callable[[], int]]


def serve(
    service: str,
    description: str | None,
    make: ServiceFactory,
    argv: Sequence[str] | None = None,
    *,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    log_level: str = "WARNING",
    declare_alive: bool = True,
) -> int:
    """Run ``service`` until SIGINT / SIGTERM and return the process exit code.

    ``add_arguments`` adds the service's own options to the parser; ``log_level`` is the
    default of ``--log-level``; ``declare_alive`` False leaves the liveliness token to the
    service, which declares it (``bus.declare_alive()``) once it is ready (the actuator:
    after its vehicle was heard). Returns what ``run`` returns (0 after a requested stop),
    2 for a refused config, 1 when the bus cannot be opened.
    """
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}", description=description)
    parser.add_argument("--config", help="TOML config merged over the defaults")
    parser.add_argument("--log-level", default=log_level, help=f"(default {log_level})")
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    level = logging.getLevelName(str(args.log_level).upper())
    logging.basicConfig(
        level=level if isinstance(level, int) else logging.INFO,
        format=f"%(asctime)s {service} %(name)s %(levelname)s %(message)s",
    )
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"{service}: configuration refused: {exc}", file=sys.stderr)
        return 2
    stop = StopEvent()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bus = open_session(cfg, service, alive=False)
    except Exception as exc:
        print(f"{service}: cannot open the bus: {exc}", file=sys.stderr)
        return 1
    try:
        run = make(cfg, bus, stop, args)  # built before the liveliness token says "ready"
        if declare_alive:
            bus.declare_alive()
        return run()
    finally:
        bus.close()
