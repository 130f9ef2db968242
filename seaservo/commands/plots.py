"""``seaservo plots DIR``: the paper's figures drawn from a run's recording(s)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "Write states.png, triggers.png, inputs.png from DIR's recording(s), runs side by side."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo plots``."""
    parser.add_argument("dir", help="a run directory (seaservo sim/demo --out)")
    parser.add_argument("--out", help="output directory (default DIR/plots)")


def run(args: argparse.Namespace) -> int:
    """Draw the figures; return 0, or 1 when DIR holds no recording."""
    from seaservo.rrd import find_recordings, write_plots

    files = find_recordings(Path(args.dir))
    if not files:
        print(f"seaservo plots: no recording.rrd in {args.dir}", file=sys.stderr)
        return 1
    written = write_plots(files, Path(args.out or Path(args.dir) / "plots"))
    print("wrote " + ", ".join(str(f) for f in written))
    return 0
