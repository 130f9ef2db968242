"""``python -m services.actuator --config F``: run the actuator service alone.

Loads the config once, opens the actuator's Zenoh session, opens the vehicle link named
by ``[actuator] link`` and runs :class:`services.actuator.service.ActuatorService`, which
declares the liveliness token only once the vehicle was heard and the link set up (the
token means "ready"), until SIGINT or SIGTERM (a handshake in progress ends at once), then
sends neutral, disarms what it armed and closes. Exit codes: 0 after a
requested stop, 2 for a refused config, 1 for an unusable bus, 3 when the vehicle link
failed to start.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from common.bus import Bus
from common.config import Config
from common.service_main import StopEvent, serve
from services.actuator.mavlink_link import open_link
from services.actuator.service import ActuatorService


def main(argv: list[str] | None = None) -> int:
    """Run the actuator service; return the process exit code."""

    def make(
        cfg: Config, bus: Bus, stop: StopEvent, _args: argparse.Namespace
    ) -> Callable[[], int]:
        service = ActuatorService(cfg, bus, open_link(cfg))
        stop.on_set(service.request_stop)
        return service.run

    return serve("actuator", __doc__, make, argv, log_level="INFO", declare_alive=False)


if __name__ == "__main__":
    sys.exit(main())
