"""``seaservo view DIR``: open a finished run's recording(s) in the Rerun viewer."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

HELP = "Open DIR/recording.rrd (or DIR/*/recording.rrd) in the Rerun viewer."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo view``."""
    parser.add_argument("dir", help="a run directory (seaservo sim/demo --out)")
    parser.add_argument("--port", type=int, default=9876, help="viewer port on 127.0.0.1")


def run(args: argparse.Namespace) -> int:
    """Spawn the viewer on the recordings; return 0, or 1 when none or no display."""
    from seaservo.rrd import find_recordings
    from seaservo.viewer import has_display, spawn_viewer
    from services.recorder.telemetry import rerun_executable

    files = find_recordings(Path(args.dir))
    if not files:
        print(f"seaservo view: no recording.rrd in {args.dir}", file=sys.stderr)
        return 1
    names = " ".join(shlex.quote(str(f)) for f in files)
    if not has_display():
        exe = shlex.quote(rerun_executable())
        print(
            "seaservo view: no display here (DISPLAY / WAYLAND_DISPLAY unset), so no viewer.\n"
            f"  on a machine with a display:  {exe} {names}\n"
            f"  or in a browser:              {exe} --serve-web --bind 127.0.0.1 {names}",
            file=sys.stderr,
        )
        return 1
    spawn_viewer(args.port, *files)
    print(f"seaservo view: opened {names}")
    return 0
