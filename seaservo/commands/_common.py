"""Arguments and config loading shared by the mission sub-commands."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from common.config import Config, load_config

if TYPE_CHECKING:
    from seaservo.loop.mission import Measurer


def add_mission_arguments(parser: argparse.ArgumentParser, out_default: str) -> None:
    """Add --config, --out, --seed and --duration to ``parser``."""
    parser.add_argument("--config", help="TOML file merged over the defaults")
    parser.add_argument("--out", default=out_default, help="output directory")
    parser.add_argument("--seed", type=int, help="seed of the plant and disturbances")
    parser.add_argument("--duration", type=float, help="mission length in seconds")
    parser.add_argument(
        "--vision",
        action="store_true",
        help="measure through the camera: render frames and estimate the pose (no ground truth)",
    )


def measurer_for(args: argparse.Namespace, cfg: Config) -> Measurer | None:
    """Return the vision measurer when --vision is given, else None (true state)."""
    if not getattr(args, "vision", False):
        return None
    from seaservo.loop.vision import VisionMeasurer

    return VisionMeasurer(cfg, seed=cfg.scenario.seed)


def config_from_args(args: argparse.Namespace, **extra: Any) -> Config:
    """Return the Config of --config with --seed/--duration and ``extra`` dotted overrides."""
    overrides: dict[str, Any] = dict(extra)
    if getattr(args, "seed", None) is not None:
        overrides["scenario.seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        overrides["scenario.duration_s"] = args.duration
    return load_config(args.config, overrides)
