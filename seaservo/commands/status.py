"""``seaservo status``: the mission as this host sees it, from the host's router."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

HELP = (
    "Print the mission as it flies, seen from this host's router: step, error (the estimate"
    " against x_d; the truth too when a simulated vehicle publishes it), solves, open-loop"
    " steps left, the vehicle's state, the routers' refusals. Reads the run config that"
    " seaservo launch wrote (<run-dir>/config.toml)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo status``."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--run-dir", help="the launcher's run directory (its config.toml)")
    where.add_argument("--config", help="a run config (e.g. <run-dir>/config.toml)")
    from seaservo.commands._common import add_set_argument

    add_set_argument(parser, "the run config")
    parser.add_argument(
        "--once", action="store_true", help="print one line after --wait s and exit"
    )
    parser.add_argument(
        "--wait", type=float, default=3.0, help="seconds of listening before the first line"
    )
    parser.add_argument("--period", type=float, default=5.0, help="seconds between lines")


def run(args: argparse.Namespace) -> int:
    """Print status lines (one with --once); return 0, or 1 when the router is unreachable."""
    from common.bus import BusError, open_session
    from common.config_layers import build_layered, user_layers
    from seaservo.observe import MissionMonitor

    path = Path(args.config) if args.config else Path(args.run_dir) / "config.toml"
    # the run config is complete (the launcher wrote it): SEASERVO_CONFIG is not layered in
    cfg, _, _ = build_layered(user_layers([path], args.set, use_env=False))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    monitor = MissionMonitor(cfg)
    try:
        bus = open_session(cfg, "status", alive=False)
    except BusError as exc:
        print(f"seaservo status: cannot reach this host's router: {exc}", file=sys.stderr)
        return 1
    with bus:
        monitor.attach(bus)
        stop.wait(max(0.0, args.wait))
        while True:
            print(monitor.status_line(), flush=True)
            if args.once or stop.wait(max(0.5, args.period)):
                return 0
