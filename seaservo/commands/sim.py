"""``seaservo sim``: the closed loop in one process, with its summary, CSV and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from seaservo.commands._common import add_mission_arguments, config_from_args, measurer_for

HELP = "Run the closed loop in one process; write summary.json, trajectory.csv and plots."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo sim``."""
    parser.add_argument(
        "--policy", choices=["periodic", "paper", "selftriggered"], help="trigger policy"
    )
    add_mission_arguments(parser, "runs/sim")


def run(args: argparse.Namespace) -> int:
    """Run one mission; return 0 when it converged without any constraint violation."""
    from seaservo.report import print_table, write_run
    from seaservo.sim import run_mission

    overrides = {"trigger.policy": args.policy} if args.policy else {}
    cfg = config_from_args(args, **overrides)
    result = run_mission(cfg, measurer=measurer_for(args, cfg))
    summary = write_run(result, Path(args.out))
    print_table([summary])
    sk = summary["station_keeping"]
    if not sk["feasible"]:
        print(f"warning: x_d cannot be held against the current: {sk['reason']}")
    print(f"wrote {args.out}/summary.json, trajectory.csv, states.png, triggers.png, inputs.png")
    ok = summary["converged"] and summary["max_state_violation"] == 0.0
    return 0 if ok and summary["max_input_violation"] == 0.0 else 1
