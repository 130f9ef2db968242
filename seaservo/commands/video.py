"""``seaservo video``: render a mission with the simulated camera into a video file.

The states come from a CSV with columns chi, y, z, psi (a ``trajectory.csv`` of
``seaservo sim``) or a straight path from ``--from`` to ``--to`` (default x_in -> x_d).
Next to the video, ``<video>.states.csv`` holds the true state of every frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HELP = "Render a mission (trajectory CSV or straight path) to a video file."


def _state(text: str) -> list[float]:
    values = [float(v) for v in text.replace(",", " ").split()]
    if len(values) != 4:
        raise argparse.ArgumentTypeError("a state is 4 numbers: chi,y,z,psi (m, m, m, rad)")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo video``."""
    from seaservo.commands._common import add_config_arguments

    parser.add_argument("--out", required=True, help="video file (.mkv for ffv1, .avi for mjpg)")
    add_config_arguments(parser)
    parser.add_argument("--seed", type=int, help="camera seed (default: scenario.seed)")
    parser.add_argument(
        "--trajectory", help="CSV with columns chi, y, z, psi, one frame each (default: none)"
    )
    parser.add_argument(
        "--from", dest="x_from", type=_state, help="start state (default: scenario.x_in)"
    )
    parser.add_argument("--to", dest="x_to", type=_state, help="end state (default: scenario.x_d)")
    parser.add_argument("--frames", type=int, default=100, help="frames of the straight path")
    parser.add_argument(
        "--codec",
        choices=["ffv1", "mjpg"],
        default="ffv1",
        help="ffv1: lossless (.mkv); mjpg: Motion JPEG (.avi)",
    )


def run(args: argparse.Namespace) -> int:
    """Render and write the video and its states CSV; return 0, or 2 on bad input."""
    from seaservo.commands._common import config_from_args
    from services.simplant.camera import UnderwaterCamera
    from services.vision.sources import VideoWriter, read_states_csv, write_states_csv

    cfg = config_from_args(args)
    seed = cfg.scenario.seed if args.seed is None else args.seed
    if args.trajectory:
        try:
            states = read_states_csv(args.trajectory)
        except (OSError, ValueError) as exc:
            print(f"seaservo video: {exc}", file=sys.stderr)
            return 2
    else:
        if args.frames < 1:
            print("seaservo video: --frames must be >= 1", file=sys.stderr)
            return 2
        a = np.asarray(args.x_from or cfg.scenario.x_in, dtype=float)
        b = np.asarray(args.x_to or cfg.scenario.x_d, dtype=float)
        s = np.linspace(0.0, 1.0, args.frames)[:, None]
        states = a[None, :] * (1.0 - s) + b[None, :] * s
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    camera = UnderwaterCamera(cfg, seed)
    size = (cfg.camera.width, cfg.camera.height)
    try:
        with VideoWriter(out, 1.0 / cfg.scenario.dt, size, args.codec) as rec:
            for k, x in enumerate(states):
                rec.write(camera.render(x, k))
    except OSError as exc:
        print(f"seaservo video: {exc}", file=sys.stderr)
        return 2
    sidecar = out.with_name(out.name + ".states.csv")
    write_states_csv(sidecar, states.tolist(), cfg.scenario.dt)
    print(f"wrote {out} ({len(states)} frames, {args.codec}, seed {seed}) and {sidecar}")
    return 0
