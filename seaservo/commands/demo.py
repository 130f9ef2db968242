"""``seaservo demo``: the paper's experiment as the distributed system (four processes).

The demo has no pilot: the actuator arms the simulated vehicle and sets its mode by itself
(``mavlink.engage = "auto"``, :data:`seaservo.demo.PILOTLESS`). The config layers
(``SEASERVO_CONFIG``, ``--config``, ``--set``) are honoured key by key; a key the demo must
own is refused by name (exit 2, :func:`seaservo.demo.run_config`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from common.config import TRIGGER_POLICIES
from seaservo.commands._common import (
    Progress,
    add_config_arguments,
    add_output_arguments,
    config_layers,
    error_to,
    print_json,
    say,
    warn,
)

HELP = "Run the paper's experiment with the four services over Zenoh and MAVLink."
POLICIES = ("selftriggered", "periodic")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo demo``."""
    parser.add_argument(
        "--policy",
        choices=list(TRIGGER_POLICIES),
        help="one policy (default: trigger.policy if a layer sets it, else selftriggered and"
        " periodic, side by side)",
    )
    add_config_arguments(parser)
    parser.add_argument("--out", default="runs/demo", help="output directory")
    parser.add_argument(
        "--duration", type=float, help="mission length, s (default: scenario.duration_s)"
    )
    parser.add_argument("--startup", type=float, default=8.0, help="seconds before step 0")
    parser.add_argument(
        "--camera",
        choices=["stream", "zenoh"],
        default="stream",
        help="stream: simplant's camera as H.264 over RTP, as a BlueROV2 streams it;"
        " zenoh: raw frames over the bus only while vision asks (the unit tests' path)",
    )
    from seaservo.viewer import add_recording_arguments

    add_recording_arguments(parser)
    add_output_arguments(parser)


def _progress(rec: Any, progress: Progress, x_d: list[float]) -> Any:
    """Return a ``during`` hook of :func:`seaservo.demo.run_distributed` that shows the
    progress from the observer's record: the latest true state's error to x_d and the
    triggers so far (the planner's own plans); it takes nothing down."""

    def during(_group: Any, t_mission: float) -> set[str]:
        with rec.lock:
            k = max(rec.truth, default=None)
            error = error_to(rec.truth[k], x_d) if k is not None else None
            triggers = len(rec.own_plans()[0])
        progress.update(t_mission, error, triggers)
        return set()

    return during


def run(args: argparse.Namespace) -> int:
    """Run the mission(s); return 0 only when every run converged without a violation,
    1 when one did not or a service failed, 2 for a refused config."""
    from common.config_layers import Layer, build_layered
    from seaservo.demo import PILOTLESS, DistributedRun, run_config, run_distributed
    from seaservo.report import _jsonable, print_table

    layers = config_layers(args)
    if args.camera == "zenoh":
        layers.append(
            Layer(
                "--camera zenoh",
                {"vision": {"source": "sim"}, "simplant": {"camera_output": "zenoh"}},
            )
        )
    cfg, table, _ = build_layered(layers)  # refuse a broken or unsafe config before anything starts
    configured = table.get("trigger", {}).get("policy")
    policies = [args.policy or configured] if (args.policy or configured) else list(POLICIES)
    for policy in policies:
        run_config(table, policy, args.startup)  # refuse a key the demo must own, by name
    out = Path(args.out)
    engage = ", ".join(f"{k} = {v!r}" for k, v in PILOTLESS.items())
    say(args, f"seaservo demo: no pilot: the actuator arms the simulated vehicle itself ({engage},"
              " unless the config sets them)")  # fmt: skip
    from seaservo.viewer import viewer_url

    url = viewer_url(args.viewer)
    duration = args.duration or cfg.scenario.duration_s
    if cfg.mpc.codegen:  # run_distributed builds it before each mission's clock is set
        say(args, "seaservo demo: the planner's solver is built before the first mission "
                  "(compiled once per install, ~10 s)")  # fmt: skip
    summaries = []
    for policy in policies:
        say(args, f"seaservo demo: {policy} (four processes, startup {args.startup:.0f} s) ...")
        rec = DistributedRun()
        progress = Progress(policy, duration, quiet=args.quiet)
        try:
            summary = run_distributed(
                table,
                out / policy,
                policy,
                duration_s=args.duration,
                startup_s=args.startup,
                recording=not args.no_recording,
                viewer_url=url,
                record=rec,
                during=_progress(rec, progress, list(cfg.scenario.x_d)),
            )
        except RuntimeError as exc:  # a service died or did not come up: all are stopped
            progress.done()
            warn("demo", f"{policy} run failed: {exc}")
            warn("demo", f"logs in {out / policy / 'logs'}")
            return 1
        progress.done()
        (out / policy / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
        summaries.append(summary)
    (out / "summary.json").write_text(json.dumps(_jsonable(summaries[0]), indent=2))
    if len(summaries) > 1:
        (out / "comparison.json").write_text(json.dumps(_jsonable(summaries), indent=2))
    ok = all(
        s["converged"] and s["max_state_violation"] == 0 and s["max_input_violation"] == 0
        for s in summaries
    )
    plots: list[Path] = []
    if not args.no_recording:
        from seaservo.rrd import RECORDING, write_plots

        plots = write_plots([out / p / RECORDING for p in policies], out / "plots")
    if args.json:
        print_json({"ok": ok, "out": str(out), "runs": summaries, "plots": list(map(str, plots))})
        return 0 if ok else 1
    if not args.quiet:
        print_table(summaries)
    for s in summaries:
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in s["cpu_s"].items())
        cam, plans = s["camera"], s["plans"]
        say(
            args,
            f"{s['policy']}: vision frames {s['vision_frames']}, rendered {s['frames_rendered']},"
            f" MAVLink commands {s['mavlink_commands']}, CPU s: {cpu}; camera"
            f" {cam['transport']}: {cam['decoded_frames']} frames decoded, wake -> estimate"
            f" median {cam['wake_to_estimate_ms']['median']:.1f} ms, vision CPU asleep / awake"
            f" {cam['asleep_to_awake_cpu_rate']:.3f} per s; plans: {plans['planner']} from the"
            f" planner, {plans['applied']} applied, {plans['refused']} refused,"
            f" {plans['foreign']} foreign",
        )
    say(args, f"wrote {out}/summary.json" + (" and comparison.json" if len(summaries) > 1 else ""))
    if plots:
        say(args, f"wrote {', '.join(map(str, plots))} from the recordings (seaservo view {out})")
    return 0 if ok else 1
