"""A minimal bus process for tests: opens a session as ``--service`` and stays alive.

Run as ``python tests/bus_peer.py --config F --service NAME [--truth-hz HZ]``. With
``--truth-hz`` it publishes a Truth message at that rate on the truth key. SIGINT or
SIGTERM close the bus and exit 0.
"""

from __future__ import annotations

import argparse
import signal
import threading

from common.bus import open_session
from common.clock import now
from common.config import load_config
from common.keys import truth_key
from common.messages import Truth


def main() -> int:
    """Run the peer until SIGINT / SIGTERM; return the exit code."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", required=True)
    parser.add_argument("--service", required=True)
    parser.add_argument("--truth-hz", type=float, default=0.0)
    args = parser.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = load_config(args.config)
    with open_session(cfg, args.service) as bus:
        k = 0
        period = 1.0 / args.truth_hz if args.truth_hz > 0 else 3600.0
        while not stop.wait(period):
            if args.truth_hz > 0:
                bus.publish(truth_key(bus.vehicle_id), Truth(stamp=now(), k=k, state=[-1, 0, 0, 0]))
                k += 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
