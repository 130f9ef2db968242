"""Trigger latency of the distributed system: planner wakes -> first new control sent.

Runs :func:`seaservo.demo.run_distributed` (simplant, vision, planner and actuator as
processes over Zenoh on this host, no recorder) with the ``periodic`` policy, so that
every step is a trigger, ``repeats`` times for ``duration_s`` each, and reports from the
observer's record of every trigger (ms; median / p95 / max of the per-run figures and
the run-by-run medians):

- ``plan``: wake -> the plan leaves the planner (frame exposure and transport, estimate,
  solve, publish);
- ``plan_after_frame``: frame stamp -> plan (estimate, solve and the hops, without the
  wait for the frame);
- ``frame_wait`` (derived): median of ``plan`` minus median of ``plan_after_frame``;
- ``solve``: the planner's own solve time (``Plan.solve_ms``);
- ``first_control``: wake -> the first control of that plan leaves the actuator. The
  planner wakes ``planner.wake_lead_s`` (60 ms) before the trigger step so that this
  control leaves at its step start: this figure is the lead by design, and the margin
  ``first_control - plan`` is how early the plan was ready.

``python -m bench.bench_trigger [--duration 20] [--repeats 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench.util import load1, machine_info
from common.config import default_config


def run(duration_s: float = 20.0, repeats: int = 2, policy: str = "periodic") -> dict[str, Any]:
    """Return the trigger latency figures (see the module docstring)."""
    from seaservo.demo import run_distributed  # heavy imports only when used

    info = machine_info()
    runs: list[dict[str, Any]] = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            load = load1()
            s = run_distributed({}, Path(tmp), policy, duration_s=duration_s, recording=False)
        lat = s["trigger_latency_ms"]
        runs.append(
            {
                "load1_before": load,
                "solves": s["solves"],
                "vision_frames": s["vision_frames"],
                "fallbacks": s["fallbacks"],
                "neutral_commands": s.get("neutral_commands"),
                "plan": lat["plan"],
                "plan_after_frame": lat["plan_after_frame"],
                "first_control": lat["first_control"],
                "solve": s["solve_ms"],
            }
        )
    parts = ("plan", "plan_after_frame", "first_control", "solve")

    def pooled(part: str, key: str) -> float:
        # per-run medians are robust; the pooled figure is their median, p95 the worst run's
        vals = [r[part][key] for r in runs]
        return round(max(vals) if key in ("p95", "max") else sorted(vals)[len(vals) // 2], 3)

    summary = {part: {key: pooled(part, key) for key in ("median", "p95", "max")} for part in parts}
    summary["frame_wait"] = {
        "median": round(summary["plan"]["median"] - summary["plan_after_frame"]["median"], 3)
    }
    summary["slack"] = {
        "median": round(summary["first_control"]["median"] - summary["plan"]["median"], 3)
    }
    lead_ms = default_config().planner.wake_lead_s * 1000.0
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    return {
        "machine": info,
        "policy": policy,
        "duration_s": duration_s,
        "repeats": repeats,
        "wake_lead_ms": lead_ms,
        "runs": runs,
        "summary": summary,
    }


def report(result: dict[str, Any]) -> str:
    """Return the figures as a plain-text table (ms)."""
    lines = [
        f"{result['repeats']} x {result['duration_s']} s, {result['policy']}, wake lead "
        f"{result['wake_lead_ms']:.0f} ms; ms median / p95 (worst run) / max"
    ]
    for part, s in result["summary"].items():
        figs = " / ".join(f"{s[k]:.2f}" for k in ("median", "p95", "max") if k in s)
        lines.append(f"  {part:18s} {figs}")
    for i, r in enumerate(result["runs"]):
        lines.append(
            f"  run {i}: load {r['load1_before']}, solves {r['solves']}, plan median "
            f"{r['plan']['median']:.2f} (n {r['plan']['n']}), first control median "
            f"{r['first_control']['median']:.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print and merge into bench/results.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_trigger", description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0, help="mission length, s")
    ap.add_argument("--repeats", type=int, default=2, help="distributed runs")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    args = ap.parse_args(argv)
    result = run(args.duration, args.repeats)
    result["command"] = " ".join(["python -m bench.bench_trigger", *(argv or sys.argv[1:])])
    print(report(result))
    if not args.no_save:
        from bench.util import RESULTS, merge_results

        merge_results(RESULTS, {"bench_trigger": result})
    else:
        print(json.dumps(result["machine"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
