"""The ``seaservo`` command line: one sub-command per module in ``seaservo.commands``.

Sub-command modules are imported lazily so that ``seaservo --help`` stays fast and a
command only pays for the libraries it uses (the vehicle's commands never import Rerun
nor matplotlib). Every option's help states its default. Errors go to stderr; the exit
codes are those of :data:`EXIT_CODES` (README.md, "Exit codes").
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import textwrap
from collections.abc import Sequence
from importlib import metadata
from typing import Any

from common.config import ConfigError

#: sub-command name -> module under seaservo.commands
COMMANDS: dict[str, str] = {
    "sim": "sim",
    "compare": "compare",
    "demo": "demo",
    "target": "target",
    "video": "video",
    "launch": "launch",
    "certs": "certs",
    "status": "status",
    "view": "view",
    "plots": "plots",
    "calibrate": "calibrate",
    "config": "config",
}

_HELP: dict[str, str] = {
    "sim": "run the closed loop in one process and write summary.json, trajectory.csv, plots",
    "compare": "run periodic, paper and selftriggered on the same scenario and seed",
    "demo": "run the paper's experiment as the distributed system (four processes)",
    "target": "write the printable fiducial target (PNG at true scale with DPI, SVG)",
    "video": "render a mission to a video file (FFV1 lossless) with its true states",
    "launch": "run this host's router and its role's services (vehicle, topside, sim)",
    "certs": "make the CA and the vehicle / topside certificates, or add one (openssl)",
    "status": "the mission as this host sees it: step, error, triggers, vehicle state",
    "view": "open the recording(s) of a finished run in the Rerun viewer",
    "plots": "draw the PNG figures of a run's recording(s), all runs side by side",
    "calibrate": "calibrate the camera (intrinsics, lens distortion) from a ChArUco board",
    "config": "show the effective configuration and where each value came from",
}

#: exit code -> meaning, for every command (README.md lists them per command)
EXIT_CODES: dict[int, str] = {
    0: "success (a mission: converged without any constraint violation)",
    1: "the work failed: a mission that did not converge or broke a constraint, a service"
    " that died or kept failing, a router or tool that could not run, nothing to open",
    2: "bad usage or a refused configuration (the key and the layer that set it are named)",
    130: "interrupted (Ctrl-C)",
}

#: old command name -> its name now: still run, with a notice on stderr
RENAMED: dict[str, str] = {"record": "video"}

#: what only the topside extra installs (pyproject.toml): a command that needs it says so
TOPSIDE_MODULES = ("rerun", "matplotlib")

_DESCRIPTION = (
    "Self-triggered visual-servoing NMPC for an under-actuated underwater vehicle: the"
    " closed loop in one process (sim, compare), the distributed system over Zenoh and"
    " MAVLink (demo), one host of a deployment (launch, status), and the tools around it."
    " 'seaservo COMMAND --help' for a command's options."
)


def version() -> str:
    """Return the installed seaservo version ("unknown" when run from an uninstalled tree)."""
    try:
        return metadata.version("seaservo")
    except metadata.PackageNotFoundError:
        return "unknown"


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks and adds ``(default: X)`` to an option's help
    when it has a default and does not state one itself."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "(default" in text
            or default in (None, False, [], argparse.SUPPRESS)
            or action.option_strings == []
        ):
            return text
        return f"{text} (default: %(default)s)"


def _epilog() -> str:
    codes = "\n".join(
        textwrap.fill(text, 79, initial_indent=f"  {code:>3}  ", subsequent_indent=" " * 7)
        for code, text in EXIT_CODES.items()
    )
    return f"exit codes:\n{codes}"


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="seaservo",
        description=textwrap.fill(_DESCRIPTION, 79),
        epilog=_epilog(),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"seaservo {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        sub.add_parser(name, help=_HELP.get(name, name), add_help=False)
    return parser


def command_parser(name: str) -> tuple[argparse.ArgumentParser, Any]:
    """Return the parser of sub-command ``name`` with its options, and its module."""
    module = importlib.import_module(f"seaservo.commands.{COMMANDS[name]}")
    sub = argparse.ArgumentParser(
        prog=f"seaservo {name}",
        description=textwrap.fill(getattr(module, "HELP", ""), 79),
        epilog=_epilog(),
        formatter_class=HelpFormatter,
    )
    module.add_arguments(sub)
    return sub, module


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the process exit code (:data:`EXIT_CODES`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in RENAMED:
        print(
            f"seaservo: '{argv[0]}' is now 'seaservo {RENAMED[argv[0]]}' (the old name goes away"
            " in a later release)",
            file=sys.stderr,
        )
        argv[0] = RENAMED[argv[0]]
    if not argv or argv[0] not in COMMANDS:
        try:
            build_parser().parse_args(argv)  # prints usage / help / version and exits
        except SystemExit as exc:
            return int(exc.code or 0)
        return 2
    sub, module = command_parser(argv[0])
    try:
        args = sub.parse_args(argv[1:])
    except SystemExit as exc:  # --help (0) or bad usage (2, message on stderr)
        return int(exc.code or 0)
    try:
        return int(module.run(args))
    except ConfigError as exc:
        print(f"seaservo {argv[0]}: configuration refused: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"seaservo {argv[0]}: interrupted", file=sys.stderr)
        return 130
    except ModuleNotFoundError as exc:
        if exc.name not in TOPSIDE_MODULES:
            raise
        print(
            f"seaservo {argv[0]}: needs {exc.name}, which this install has not: it is the"
            " topside's (pip install 'seaservo[topside]'; README.md, Install per role)",
            file=sys.stderr,
        )
        return 1
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
