"""``seaservo sim``: the closed loop in one process, with its summary, CSV and figures."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from common.config import TRIGGER_POLICIES, Config
from seaservo.commands._common import add_mission_arguments, config_from_args, measurer_for

if TYPE_CHECKING:
    from seaservo.loop.telemetry import SimTelemetry

HELP = "Run the closed loop in one process; write summary.json, trajectory.csv and plots."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo sim``."""
    parser.add_argument("--policy", choices=list(TRIGGER_POLICIES), help="trigger policy")
    add_mission_arguments(parser, "runs/sim")
    from seaservo.viewer import add_recording_arguments

    add_recording_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run one mission; return 0 when it converged without any constraint violation."""
    from seaservo.loop.mission import run_mission
    from seaservo.report import print_table, write_run

    overrides = {"trigger.policy": args.policy} if args.policy else {}
    cfg = config_from_args(args, **overrides)
    measurer = measurer_for(args, cfg)
    telemetry = _telemetry(args, cfg)
    if telemetry is None:
        result = run_mission(cfg, measurer=measurer)
    else:
        try:
            result = run_mission(cfg, measurer=measurer, on_step=telemetry.on_step)
        finally:
            telemetry.close()
    summary = write_run(result, Path(args.out))
    print_table([summary])
    sk = summary["station_keeping"]
    if not sk["feasible"]:
        print(f"warning: x_d cannot be held against the current: {sk['reason']}")
    print(f"wrote {args.out}/summary.json, trajectory.csv, states.png, triggers.png, inputs.png")
    if telemetry is not None and not args.no_recording:
        print(f"wrote {args.out}/recording.rrd (seaservo view {args.out})")
    ok = summary["converged"] and summary["max_state_violation"] == 0.0
    return 0 if ok and summary["max_input_violation"] == 0.0 else 1


def _telemetry(args: argparse.Namespace, cfg: Config) -> SimTelemetry | None:
    """Return the step logger into OUT/recording.rrd and/or a live viewer, or None."""
    if args.no_recording and args.viewer is None:
        return None
    from seaservo.loop.telemetry import SimTelemetry
    from seaservo.viewer import viewer_url
    from services.recorder.telemetry import Telemetry, open_stream

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rrd = None if args.no_recording else str(out / "recording.rrd")
    stream = open_stream(rrd, viewer_url(args.viewer))
    return SimTelemetry(cfg, Telemetry(cfg, stream))
