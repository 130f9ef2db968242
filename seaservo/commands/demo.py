"""``seaservo demo``: the paper's experiment as the distributed system (four processes).

The demo has no pilot: the actuator arms the simulated vehicle and sets its mode by itself
(``mavlink.engage = "auto"``, :data:`seaservo.demo.PILOTLESS`). A ``--config`` is honoured
key by key; a key the demo must own is refused by name (exit 2, :func:`seaservo.demo.run_config`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from common.config import TRIGGER_POLICIES, ConfigError

HELP = "Run the paper's experiment with the four services over Zenoh and MAVLink."
POLICIES = ("selftriggered", "periodic")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo demo``."""
    parser.add_argument(
        "--policy",
        choices=list(TRIGGER_POLICIES),
        help="one policy (default: selftriggered and periodic, side by side)",
    )
    parser.add_argument("--config", help="TOML file merged over the defaults")
    parser.add_argument("--out", default="runs/demo", help="output directory")
    parser.add_argument("--duration", type=float, help="mission length in seconds")
    parser.add_argument("--startup", type=float, default=8.0, help="seconds before step 0")
    parser.add_argument(
        "--camera",
        choices=["stream", "zenoh"],
        default="stream",
        help="stream: simplant's camera as H.264 over RTP, as a BlueROV2 streams it (default);"
        " zenoh: raw frames over the bus only while vision asks (the unit tests' path)",
    )
    from seaservo.viewer import add_recording_arguments

    add_recording_arguments(parser)


def _table(path: str | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    """Run the mission(s); return 0 only when every run converged without a violation."""
    from common.config import build_config
    from seaservo.demo import PILOTLESS, run_config, run_distributed
    from seaservo.report import _jsonable, print_table

    table = _table(args.config)
    if args.camera == "zenoh":
        table.setdefault("vision", {})["source"] = "sim"
        table.setdefault("simplant", {})["camera_output"] = "zenoh"
    build_config(table)  # refuse a broken or unsafe config before anything starts
    configured = table.get("trigger", {}).get("policy")
    policies = [args.policy or configured] if (args.policy or configured) else list(POLICIES)
    for policy in policies:
        run_config(table, policy, args.startup)  # refuse a key the demo must own, by name
    out = Path(args.out)
    engage = ", ".join(f"{k} = {v!r}" for k, v in PILOTLESS.items())
    print(f"seaservo demo: no pilot: the actuator arms the simulated vehicle itself ({engage},"
          " unless the config sets them)")  # fmt: skip
    from seaservo.viewer import viewer_url

    url = viewer_url(args.viewer)
    summaries = []
    for policy in policies:
        print(f"seaservo demo: {policy} (four processes, startup {args.startup:.0f} s) ...")
        try:
            summary = run_distributed(
                table,
                out / policy,
                policy,
                duration_s=args.duration,
                startup_s=args.startup,
                recording=not args.no_recording,
                viewer_url=url,
            )
        except RuntimeError as exc:  # a service died or did not come up: all are stopped
            print(f"seaservo demo: {policy} run failed: {exc}", file=sys.stderr)
            print(f"seaservo demo: logs in {out / policy / 'logs'}", file=sys.stderr)
            return 1
        (out / policy / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
        summaries.append(summary)
    (out / "summary.json").write_text(json.dumps(_jsonable(summaries[0]), indent=2))
    if len(summaries) > 1:
        (out / "comparison.json").write_text(json.dumps(_jsonable(summaries), indent=2))
    print_table(summaries)
    for s in summaries:
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in s["cpu_s"].items())
        cam = s["camera"]
        print(
            f"{s['policy']}: vision frames {s['vision_frames']}, rendered {s['frames_rendered']},"
            f" MAVLink commands {s['mavlink_commands']}, CPU s: {cpu}; camera"
            f" {cam['transport']}: {cam['decoded_frames']} frames decoded, wake -> estimate"
            f" median {cam['wake_to_estimate_ms']['median']:.1f} ms, vision CPU asleep / awake"
            f" {cam['asleep_to_awake_cpu_rate']:.3f} per s"
        )
    ok = all(
        s["converged"] and s["max_state_violation"] == 0 and s["max_input_violation"] == 0
        for s in summaries
    )
    print(f"wrote {out}/summary.json" + (" and comparison.json" if len(summaries) > 1 else ""))
    if not args.no_recording:
        from seaservo.recording import RECORDING, write_plots

        files = write_plots([out / p / RECORDING for p in policies], out / "plots")
        print(f"wrote {', '.join(map(str, files))} from the recordings (seaservo view {out})")
    return 0 if ok else 1
