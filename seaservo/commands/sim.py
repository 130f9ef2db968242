"""``seaservo sim``: the closed loop in one process, with its summary, CSV and figures."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import TRIGGER_POLICIES, Config
from seaservo.commands._common import (
    Progress,
    add_mission_arguments,
    config_from_args,
    error_to,
    measurer_for,
    print_json,
    say,
    warn,
)

if TYPE_CHECKING:
    from seaservo.loop.mission import StepHook
    from seaservo.loop.telemetry import SimTelemetry

HELP = "Run the closed loop in one process; write summary.json, trajectory.csv and plots."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo sim``."""
    parser.add_argument(
        "--policy",
        choices=list(TRIGGER_POLICIES),
        help="trigger policy (default: trigger.policy)",
    )
    add_mission_arguments(parser, "runs/sim")
    from seaservo.viewer import add_recording_arguments

    add_recording_arguments(parser)


def progress_hook(cfg: Config, progress: Progress, then: StepHook | None = None) -> StepHook:
    """Return an ``on_step`` hook of :func:`seaservo.loop.mission.run_mission` that shows
    the progress (mission time, error to x_d, triggers so far) and then calls ``then``."""
    triggers = 0
    dt, x_d = cfg.scenario.dt, cfg.scenario.x_d

    def on_step(k: int, x_next: Any, cmd: Any, plan: Any, measurement: Any) -> None:
        nonlocal triggers
        triggers += plan is not None
        progress.update((k + 1) * dt, error_to(list(x_next), x_d), triggers)
        if then is not None:
            then(k, x_next, cmd, plan, measurement)

    return on_step


def run(args: argparse.Namespace) -> int:
    """Run one mission; return 0 when it converged without any constraint violation,
    1 otherwise."""
    from seaservo.loop.mission import run_mission
    from seaservo.report import print_table, write_run

    overrides = {"trigger.policy": args.policy} if args.policy else {}
    cfg = config_from_args(args, **overrides)
    measurer = measurer_for(args, cfg)
    telemetry = _telemetry(args, cfg)
    progress = Progress(cfg.trigger.policy, cfg.scenario.duration_s, quiet=args.quiet)
    if telemetry is None:
        result = run_mission(cfg, measurer=measurer, on_step=progress_hook(cfg, progress))
    else:
        try:
            hook = progress_hook(cfg, progress, telemetry.on_step)
            result = run_mission(cfg, measurer=measurer, on_step=hook)
        finally:
            telemetry.close()
    progress.done()
    summary = write_run(result, Path(args.out))
    sk = summary["station_keeping"]
    if not sk["feasible"] and not args.quiet:
        warn("sim", f"x_d cannot be held against the current: {sk['reason']}")
    ok = summary["converged"] and summary["max_state_violation"] == 0.0
    ok = ok and summary["max_input_violation"] == 0.0
    if args.json:
        print_json(summary)
        return 0 if ok else 1
    if not args.quiet:
        print_table([summary])
    say(
        args, f"wrote {args.out}/summary.json, trajectory.csv, states.png, triggers.png, inputs.png"
    )
    if telemetry is not None and not args.no_recording:
        say(args, f"wrote {args.out}/recording.rrd (seaservo view {args.out})")
    return 0 if ok else 1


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
