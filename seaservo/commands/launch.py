"""``seaservo launch``: one host of a deployment (vehicle, topside, or all in one: sim)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

HELP = (
    "Run this host's Zenoh router and the services of its role (vehicle, topside or sim) under"
    " one supervisor until the mission has flown scenario.duration_s (then write"
    " <run-dir>/summary.json) or SIGINT / SIGTERM. Exit 1 when a required service keeps"
    " failing, 2 for a refused config."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo launch``."""
    parser.add_argument(
        "--role",
        required=True,
        choices=["vehicle", "topside", "sim"],
        help="this host's role: vehicle (companion computer), topside (the pilot's computer)"
        " or sim (every service on one host, a simulated vehicle)",
    )
    from seaservo.commands._common import add_config_arguments

    add_config_arguments(
        parser,
        "the role's TOML (e.g. deploy/vehicle.toml); repeat it for overlays, each merged over"
        " the ones before (e.g. deploy/sim-vehicle.toml), after $SEASERVO_CONFIG's files"
        " (default: none)",
    )
    parser.add_argument(
        "--run-dir", help="where the run config and logs/ go (default: runs/launch-<role>)"
    )
    start = parser.add_mutually_exclusive_group()
    start.add_argument(
        "--start-in",
        type=float,
        metavar="S",
        help="mission step 0 this many s from now (one launcher running planner and actuator;"
        " default: the planner's own clock)",
    )
    start.add_argument(
        "--start-at",
        type=float,
        metavar="UNIX_S",
        help="mission step 0 at this wall-clock time (both hosts NTP/PTP-synchronised;"
        " default: the planner's own clock)",
    )
    parser.add_argument("--log-level", default="INFO", help="launcher logging level")


def run(args: argparse.Namespace) -> int:
    """Run the role until its mission ends or a signal; return 0 on a clean stop, 1 when a
    service gave up or the router cannot open."""
    from common.clock import now
    from seaservo.commands._common import config_layers
    from seaservo.launch import LaunchError, launch, monotonic_of_wall

    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    t0: float | None = None
    if args.start_in is not None:
        t0 = now() + args.start_in
    elif args.start_at is not None:
        t0 = monotonic_of_wall(args.start_at)
    run_dir = Path(args.run_dir or f"runs/launch-{args.role}")

    def report(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    try:
        return launch(
            args.role,
            config_layers(args),
            run_dir,
            t0=t0,
            start_in=args.start_in is not None,
            stop=stop,
            report=report,
        )
    except LaunchError as exc:
        report(f"seaservo launch: {exc}")
        return 1
