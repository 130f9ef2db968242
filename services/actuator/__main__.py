"""``python -m services.actuator --config F``: run the actuator service alone.

Loads the config once, opens the actuator's Zenoh session (declaring its liveliness),
opens the vehicle link named by ``[actuator] link`` and runs
:class:`services.actuator.service.ActuatorService` until SIGINT or SIGTERM, then sends
neutral, disarms and closes. Exit codes: 0 after a requested stop, 1 for a bad config or
an unusable bus, 2 when the vehicle link failed to start.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from types import FrameType

from common.bus import BusError, open_session
from common.config import ConfigError, load_config
from services.actuator.link import open_link
from services.actuator.service import ActuatorService

log = logging.getLogger("seaservo.actuator")


def main(argv: list[str] | None = None) -> int:
    """Run the actuator service; return the process exit code."""
    parser = argparse.ArgumentParser(prog="python -m services.actuator", description=__doc__)
    parser.add_argument("--config", help="TOML config merged over the defaults")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return 1
    try:
        bus = open_session(cfg, "actuator")
    except BusError as exc:
        log.error("%s", exc)
        return 1
    try:
        service = ActuatorService(cfg, bus, open_link(cfg))

        def on_signal(signum: int, frame: FrameType | None) -> None:
            service.request_stop()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        return service.run()
    finally:
        bus.close()


if __name__ == "__main__":
    sys.exit(main())
