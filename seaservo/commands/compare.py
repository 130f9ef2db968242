"""``seaservo compare``: every trigger rule on one scenario and seed: periodic, the paper's
(19), the rule of issue 9 (``lipschitz``) and the certified self-triggered default."""

from __future__ import annotations

import argparse
from pathlib import Path

from seaservo.commands._common import (
    Progress,
    add_mission_arguments,
    config_from_args,
    measurer_for,
    print_json,
    say,
)

HELP = "Run every trigger policy on the same scenario and seed, side by side."
POLICIES = ("periodic", "paper", "lipschitz", "selftriggered")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo compare``."""
    add_mission_arguments(parser, "runs/compare")


def run(args: argparse.Namespace) -> int:
    """Run one mission per policy; return 0 when all kept the constraints, 1 otherwise."""
    from seaservo.commands.sim import progress_hook
    from seaservo.loop.mission import run_mission
    from seaservo.report import print_table, write_comparison, write_run

    cfg = config_from_args(args)
    out = Path(args.out)
    results = []
    for policy in POLICIES:
        progress = Progress(policy, cfg.scenario.duration_s, quiet=args.quiet)
        hook = progress_hook(cfg, progress)
        results.append(run_mission(cfg, policy, measurer=measurer_for(args, cfg), on_step=hook))
        progress.done()
    for res in results:
        write_run(res, out / res.policy)
    summaries = write_comparison(results, out)
    bad = [s for s in summaries if s["max_state_violation"] > 0 or s["max_input_violation"] > 0]
    if args.json:
        print_json(summaries)
        return 1 if bad else 0
    if not args.quiet:
        print_table(summaries)
    say(args, f"wrote {out}/comparison.json, comparison.png and one folder per policy")
    return 1 if bad else 0
