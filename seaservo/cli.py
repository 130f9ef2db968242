"""The ``seaservo`` command line: one sub-command per module in ``seaservo.commands``.

Sub-command modules are imported lazily so that ``seaservo --help`` stays fast and a
command only pays for the libraries it uses.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from common.config import ConfigError

#: sub-command name -> module under seaservo.commands
COMMANDS: dict[str, str] = {
    "sim": "sim",
    "compare": "compare",
    "demo": "demo",
    "target": "target",
    "record": "record",
    "launch": "launch",
    "certs": "certs",
    "status": "status",
    "view": "view",
    "plots": "plots",
    "calibrate": "calibrate",
}

_HELP: dict[str, str] = {
    "sim": "run the closed loop in one process and write summary.json, trajectory.csv, plots",
    "compare": "run periodic, paper and selftriggered on the same scenario and seed",
    "demo": "run the paper's experiment as the distributed system (four processes)",
    "target": "write the printable fiducial target (PNG at true scale with DPI, SVG)",
    "record": "record a rendered mission to a video file (FFV1 lossless) with its true states",
    "launch": "run this host's router and its role's services (vehicle, topside, sim)",
    "certs": "make the CA and the vehicle / topside certificates, or add one (openssl)",
    "status": "the mission as this host sees it: step, error, triggers, vehicle state",
    "view": "open the recording(s) of a finished run in the Rerun viewer",
    "plots": "draw the PNG figures of a run's recording(s), all runs side by side",
    "calibrate": "calibrate the camera (intrinsics, lens distortion) from a ChArUco board",
}


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(prog="seaservo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        sub.add_parser(name, help=_HELP.get(name, name), add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the process exit code (0 success, 2 bad usage or config)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="seaservo", add_help=False)
    parser.add_argument("command", nargs="?")
    known, _ = parser.parse_known_args(argv[:1])
    if known.command not in COMMANDS:
        build_parser().parse_args(argv)  # prints usage / help and exits
        return 2
    module = importlib.import_module(f"seaservo.commands.{COMMANDS[known.command]}")
    sub = argparse.ArgumentParser(
        prog=f"seaservo {known.command}", description=getattr(module, "HELP", None)
    )
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    try:
        return int(module.run(args))
    except ConfigError as exc:
        print(f"seaservo: configuration refused: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("seaservo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
