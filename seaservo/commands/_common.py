"""Arguments, config layering and output shared by the sub-commands.

Every command that takes a config builds it the same way: the defaults, the files of
``SEASERVO_CONFIG``, ``--config`` files in order, then ``--set`` values
(:mod:`common.config_layers`). The mission commands (sim, compare, demo) share
``--quiet`` / ``--json`` and the progress line (:class:`Progress`, on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TextIO

from common.config import Config
from common.config_layers import ENV_VAR, Layer, build_layered, user_layers

if TYPE_CHECKING:
    from seaservo.loop.mission import Measurer


def add_config_arguments(parser: argparse.ArgumentParser, config_help: str | None = None) -> None:
    """Add ``--config`` (repeatable; ``config_help`` its help) and ``--set`` to ``parser``."""
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="TOML",
        help=config_help
        or f"a TOML file merged over the defaults (and over ${ENV_VAR}'s files); repeat it"
        " to layer several, each over the ones before (default: none)",
    )
    add_set_argument(parser)


def add_set_argument(parser: argparse.ArgumentParser, over: str = "the files") -> None:
    """Add ``--set SECTION.KEY=VALUE`` (repeatable) to ``parser``: values over ``over``."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        dest="set",
        metavar="SECTION.KEY=VALUE",
        help=f"one value over {over}, TOML syntax (mpc.N=20, trigger.policy=periodic);"
        " repeatable (default: none)",
    )


def config_layers(args: argparse.Namespace, *, use_env: bool = True) -> list[Layer]:
    """Return the layers of ``args``: ``SEASERVO_CONFIG`` (unless ``use_env`` is False),
    ``--config``, ``--set``."""
    return user_layers(
        getattr(args, "config", None) or [], getattr(args, "set", None) or [], use_env=use_env
    )


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--quiet`` and ``--json`` to ``parser`` (the mission commands)."""
    parser.add_argument(
        "--quiet", action="store_true", help="print nothing but errors (no progress, no table)"
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the end summary as JSON on stdout, and nothing else there",
    )


def add_mission_arguments(parser: argparse.ArgumentParser, out_default: str) -> None:
    """Add the config, --out, --seed, --duration, --vision and output options."""
    add_config_arguments(parser)
    parser.add_argument("--out", default=out_default, help="output directory")
    parser.add_argument(
        "--seed", type=int, help="seed of the plant and disturbances (default: scenario.seed)"
    )
    parser.add_argument(
        "--duration", type=float, help="mission length, s (default: scenario.duration_s)"
    )
    parser.add_argument(
        "--vision",
        action="store_true",
        help="measure through the camera: render frames and estimate the pose (no ground truth)",
    )
    add_output_arguments(parser)


def measurer_for(args: argparse.Namespace, cfg: Config) -> Measurer | None:
    """Return the vision measurer when --vision is given, else None (true state)."""
    if not getattr(args, "vision", False):
        return None
    from seaservo.loop.vision import VisionMeasurer

    return VisionMeasurer(cfg, seed=cfg.scenario.seed)


def config_from_args(args: argparse.Namespace, **extra: Any) -> Config:
    """Return the Config of the layers of ``args`` with --seed / --duration and ``extra``
    dotted overrides (the command's own). Raises ConfigError naming the key and layer."""
    overrides: dict[str, Any] = dict(extra)
    if getattr(args, "seed", None) is not None:
        overrides["scenario.seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        overrides["scenario.duration_s"] = args.duration
    cfg, _, _ = build_layered(config_layers(args), overrides)
    return cfg


def say(args: argparse.Namespace, text: str) -> None:
    """Print ``text`` on stdout unless --quiet or --json."""
    if not (getattr(args, "quiet", False) or getattr(args, "json", False)):
        print(text, flush=True)


def warn(command: str, text: str) -> None:
    """Print ``seaservo COMMAND: text`` on stderr."""
    print(f"seaservo {command}: {text}", file=sys.stderr, flush=True)


def print_json(value: Any) -> None:
    """Print ``value`` as JSON on stdout (NaN -> null, arrays -> lists)."""
    from seaservo.report import _jsonable

    print(json.dumps(_jsonable(value), indent=2, allow_nan=False, default=str))


class Progress:
    """The progress line of a long run on ``stream`` (stderr): on a terminal one line
    rewritten in place, elsewhere a line every ``every_s`` s (the first at once, the last
    at :meth:`done`); nothing when ``quiet``.

    :meth:`update` takes the mission time (s), the error to x_d (the norm of
    :func:`seaservo.report.errors_of`) and the triggers so far.
    """

    def __init__(
        self,
        label: str,
        duration_s: float,
        *,
        quiet: bool = False,
        every_s: float = 10.0,
        stream: TextIO | None = None,
    ) -> None:
        self.label = label
        self.duration_s = duration_s
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every_s = 0.5 if self.tty else every_s
        self._last = -float("inf")
        self._text: str | None = None  # the latest progress
        self._shown: str | None = None  # the latest written

    def line(self, t_s: float, error: float | None, triggers: int) -> str:
        """Return the progress text at mission time ``t_s``."""
        err = "-" if error is None else f"{error:.3f}"
        t = min(max(0.0, t_s), self.duration_s)  # a distributed run goes on a little
        return (
            f"{self.label}: mission {t:5.1f} / {self.duration_s:.0f} s,"
            f" error {err} m, {triggers} triggers"
        )

    def update(self, t_s: float, error: float | None, triggers: int) -> None:
        """Note the progress at mission time ``t_s``; show it once the period has passed."""
        if self.quiet:
            return
        self._text = self.line(t_s, error, triggers)
        wall = time.monotonic()
        if wall - self._last >= self.every_s:
            self._last = wall
            self._write(self._text)

    def _write(self, text: str) -> None:
        self.stream.write(f"\r{text}\x1b[K" if self.tty else text + "\n")
        self.stream.flush()
        self._shown = text

    def done(self) -> None:
        """Show the latest progress if it was not yet, and end the line on a terminal."""
        if self.quiet or self._text is None:
            return
        if self._shown != self._text:
            self._write(self._text)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def error_to(x: Sequence[float], x_d: Sequence[float]) -> float:
    """Return ||x - x_d|| over the four states (as :func:`seaservo.report.errors_of`)."""
    return float(sum((a - b) ** 2 for a, b in zip(x, x_d, strict=True)) ** 0.5)
