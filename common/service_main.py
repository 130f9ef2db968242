"""The start-up every simple service process shares (``python -m services.<name>``).

Owns: the command line (``--config``, ``--log-level``), logging, loading the config once
(refused: exit 2), SIGINT / SIGTERM as a stop event, opening the Zenoh session (failed:
exit 1), building the service before its liveliness token says it is ready, and closing
the session whatever happens. Nothing runs at import time.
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


#: builds the service from (config, bus, stop) and returns its run function (-> exit code)
ServiceFactory = Callable[[Config, Bus, threading.Event], Callable[[], int]]


def serve(
    service: str,
    description: str | None,
    make: ServiceFactory,
    argv: Sequence[str] | None = None,
) -> int:
    """Run ``service`` until SIGINT / SIGTERM and return the process exit code.

    0 after a requested stop (whatever ``run`` returns), 2 for a refused config, 1 when the
    bus cannot be opened.
    """
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}", description=description)
    parser.add_argument("--config", help="TOML config merged over the defaults")
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format=f"%(asctime)s {service} %(levelname)s %(message)s"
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
        run = make(cfg, bus, stop)  # built before the liveliness token says "ready"
        bus.declare_alive()
        return run()
    finally:
        bus.close()
