"""Per mission: periodic against self-triggered on the same seeds, through vision (issues
9 and 15).

For each current strength (mean magnitude with its bound ``current_bar`` 1.17 x the mean,
as in the defaults: 0.03 / 0.035 and 0.015 / 0.0175 m/s), each seed and each policy, the
reference mission of ``common/default.toml`` (60 s, x_in -> x_d) runs in one process
(:func:`seaservo.loop.mission.run_mission`) with the vision pipeline in the loop
(:class:`seaservo.loop.vision.VisionMeasurer`: render the frame at the true state,
estimate the pose from it). Per mission: solves, frames processed, fallbacks, failed
measurements, final error |x_end - x_d|, settled error (mean of the last 5 s; the paper's
norm, and the position's alone), the triggers the certificate certified and not (and by
which condition), the current estimate's error at the end, the observer's resets, time
after which the error stays below 5 cm, and the **in-process CPU seconds** of

- vision: ``time.process_time()`` accumulated around every ``measure`` call (render +
  detection + pose);
- planner: the same around every ``Planner.plan`` call (OCP solve, candidate (15),
  trigger rule).

These are CPU seconds of this one process spent in those calls, not of the services.
Then, once per policy (one seed, the default current), the distributed system
(:func:`seaservo.demo.run_distributed`: simplant, vision, planner, actuator as processes
over Zenoh) gives the CPU seconds of each **process** over the mission window, which
include the services' idle loops, Zenoh and the messages.

Two checks of issue 15 follow (``--no-checks`` leaves them out): the horizons N = 10, 20
and 30 (self-triggered, seeds 1-3, the default current) and a current step of -0.02 m/s
at 30 s (seeds 1-5): how long until the position error stays below 1.5 cm.

Averages over the seeds per (current, policy) and the ratios self-triggered / periodic
of the averages. ``python -m bench.bench_missions [--seeds 10] [--no-distributed]
[--no-checks] [--set section__key=value ...] [--key NAME]``: ``--set`` changes the config
of every mission (e.g. ``trigger__ultimate_level=1.0``, to show a trade-off), ``--key``
saves the result under another name (``bench_missions_<NAME>``) next to the default run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import numpy.typing as npt

import seaservo.loop.mission
from bench.util import finish, load1, machine_info, pairs_text
from common.config import Config, default_config
from seaservo.loop.vision import VisionMeasurement, VisionMeasurer
from seaservo.report import build_summary
from services.planner.core import Planner, PlanResult

POLICIES = ("periodic", "selftriggered")
#: the processes that run on the vehicle's companion computer (docs/deploy.md)
VEHICLE_PROCESSES = ("vision", "planner", "actuator")
#: the figure of the vehicle side's CPU (:func:`draw_vehicle_cpu`)
VEHICLE_PLOT = Path(__file__).resolve().parents[1] / "docs" / "vehicle_cpu.png"
#: (current_mean, current_bar) in m/s
CURRENTS = ((0.03, 0.035), (0.015, 0.0175))
#: the run of record (issue 15): ten seeds
SEEDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
#: the horizons of the horizon check (issue 15: N = 10, 20, 30), seeds 1..HORIZON_SEEDS
HORIZONS = (10, 20, 30)
HORIZON_SEEDS = 3
#: the current step of the step check: (t_s, change m/s) at the default current
CURRENT_STEP = (30.0, -0.02)
STEP_SEEDS = 5
#: a position error below this after the step counts as recovered (m)
RECOVERED_M = 0.015


class CpuMeter:
    """Accumulated ``time.process_time()`` (s) and call counts of two kinds of call."""

    def __init__(self) -> None:
        self.vision_s = 0.0
        self.planner_s = 0.0
        self.plans = 0

    @contextlib.contextmanager
    def planner_patched(self) -> Iterator[None]:
        """Make :func:`seaservo.loop.mission.run_mission` build a timed Planner."""
        meter = self

        class TimedPlanner(Planner):
            def plan(
                self, x0: npt.ArrayLike, k: int, error_bound: npt.ArrayLike | None = None
            ) -> PlanResult:
                t0 = time.process_time()
                try:
                    return super().plan(x0, k, error_bound)

                finally:
                    meter.planner_s += time.process_time() - t0
                    meter.plans += 1

        with mock.patch.object(seaservo.loop.mission, "Planner", TimedPlanner):
            yield


class TimedVisionMeasurer(VisionMeasurer):
    """A :class:`VisionMeasurer` whose ``measure`` calls are timed into ``meter``."""

    meter: CpuMeter | None = None

    def measure(
        self,
        x_true: Any,
        x_pred: Any,
        k: int,
    ) -> VisionMeasurement:
        """Measure as the parent does, adding the process CPU time of the call."""
        t0 = time.process_time()
        try:
            return super().measure(x_true, x_pred, k)
        finally:
            if self.meter is not None:
                self.meter.vision_s += time.process_time() - t0


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """Return ``section__key=value`` strings as default_config overrides (TOML values)."""
    import tomllib

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or "__" not in key:
            raise ValueError(f"expected section__key=value, got {item!r}")
        out[key] = tomllib.loads(f"v = {value}")["v"]
    return out


def mission_config(current: tuple[float, float], **overrides: Any) -> Config:
    """Return the default config with the current's mean and bound (and ``overrides``)."""
    mean, bar = current
    return default_config(disturbance__current_mean=mean, disturbance__current_bar=bar, **overrides)


def one_mission(
    cfg: Config, policy: str, seed: int, duration_s: float, vision: bool = True
) -> dict[str, Any]:
    """Run one mission and return its figures (see the module docstring)."""
    meter = CpuMeter()
    measurer: Any = None
    if vision:
        measurer = TimedVisionMeasurer(cfg, seed)
        measurer.meter = meter
    t_cpu = time.process_time()
    with meter.planner_patched():
        result = seaservo.loop.mission.run_mission(
            cfg, policy, measurer=measurer, duration_s=duration_s, seed=seed
        )
    total_cpu = time.process_time() - t_cpu
    s = build_summary(result)
    cert = s["certificates"]
    est = s["current_estimate"] or {}
    return {
        "policy": policy,
        "seed": seed,
        "solves": s["solves"],
        "frames": s["vision_frames"],
        "fallbacks": s["fallbacks"],
        "failed_measurements": s["failed_measurements"],
        "final_error_m": round(s["final_error"], 5),
        "settled_error_m": round(s["settled_error"], 5),
        "settled_position_error_m": round(s["settled_position_error"], 5),
        "settled_yaw_error_rad": round(s["settled_yaw_error"], 5),
        "certified": cert["certified"],
        "uncertified": cert["uncertified"],
        "by_condition": cert["by_condition"],
        "current_error_mps": round(est.get("error", float("nan")), 5),
        "observer": s["observer"],
        "time_to_5cm_s": s["time_to_5cm_s"],
        "max_state_violation": s["max_state_violation"],
        "max_input_violation": s["max_input_violation"],
        "cpu_vision_s": round(meter.vision_s, 4),
        "cpu_planner_s": round(meter.planner_s, 4),
        "cpu_mission_s": round(total_cpu, 4),
        "solve_ms_median": round(s["solve_ms"]["median"], 3),
        "wall_s": round(result.wall_s, 3),
    }


def _mean(values: list[float]) -> float:
    return round(float(np.mean(values)), 5) if values else float("nan")


def aggregate(missions: list[dict[str, Any]]) -> dict[str, Any]:
    """Return the per-policy averages over the seeds and the ratios self / periodic."""
    out: dict[str, Any] = {}
    for policy in POLICIES:
        ms = [m for m in missions if m["policy"] == policy]
        reached = [m["time_to_5cm_s"] for m in ms if m["time_to_5cm_s"] is not None]
        out[policy] = {
            "missions": len(ms),
            **{
                key: _mean([m[key] for m in ms])
                for key in (
                    "solves",
                    "frames",
                    "fallbacks",
                    "failed_measurements",
                    "final_error_m",
                    "settled_error_m",
                    "settled_position_error_m",
                    "settled_yaw_error_rad",
                    "current_error_mps",
                    "certified",
                    "uncertified",
                    "cpu_vision_s",
                    "cpu_planner_s",
                    "cpu_mission_s",
                )
            },
            "cpu_vision_planner_s": _mean([m["cpu_vision_s"] + m["cpu_planner_s"] for m in ms]),
            "time_to_5cm_s": _mean(reached),
            "reached_5cm": len(reached),
            "settled_position_error_max_m": max(
                (m["settled_position_error_m"] for m in ms), default=float("nan")
            ),
            "certified_fraction": round(
                sum(m["certified"] for m in ms) / max(1, sum(m["solves"] for m in ms)), 4
            ),
            "by_condition": {
                c: sum(m["by_condition"].get(c, 0) for m in ms)
                for c in ("decrease", "ultimate", "partial", "none")
            },
            "max_state_violation": max((m["max_state_violation"] for m in ms), default=0.0),
            "max_input_violation": max((m["max_input_violation"] for m in ms), default=0.0),
        }

    p, s = out["periodic"], out["selftriggered"]

    def ratio(key: str) -> float:
        return round(s[key] / p[key], 4) if p[key] else float("nan")

    diffs = [
        b["final_error_m"] - a["final_error_m"]
        for a in missions
        if a["policy"] == "periodic"
        for b in missions
        if b["policy"] == "selftriggered" and b["seed"] == a["seed"]
    ]
    out["ratio"] = {
        "solves": ratio("solves"),
        "frames": ratio("frames"),
        "cpu_vision": ratio("cpu_vision_s"),
        "cpu_planner": ratio("cpu_planner_s"),
        "cpu_vision_planner": ratio("cpu_vision_planner_s"),
        "final_error_diff_m": round(s["final_error_m"] - p["final_error_m"], 5),
        "final_error_diff_max_m": round(max(diffs), 5) if diffs else float("nan"),
    }
    return out


def horizons(
    seeds: tuple[int, ...], duration_s: float, current: tuple[float, float]
) -> list[dict[str, Any]]:
    """Return, per horizon N of :data:`HORIZONS`, the self-triggered missions through
    vision on ``seeds`` (d_max = N - 1) and their mean and worst settled position error."""
    out = []
    for N in HORIZONS:
        cfg = mission_config(current, mpc__N=N, trigger__max_open_loop_steps=N - 1)
        ms = [one_mission(cfg, "selftriggered", seed, duration_s) for seed in seeds]
        pos = [m["settled_position_error_m"] for m in ms]
        out.append({
            "N": N,
            "missions": ms,
            "settled_position_error_m": _mean(pos),
            "settled_position_error_max_m": max(pos),
            "solves": _mean([m["solves"] for m in ms]),
            "uncertified": _mean([m["uncertified"] for m in ms]),
        })  # fmt: skip
        print(f"horizon N = {N}: settled {_mean(pos):.4f} m (worst {max(pos):.4f})",
              file=sys.stderr, flush=True)  # fmt: skip
    return out


def current_step(seeds: tuple[int, ...], duration_s: float) -> dict[str, Any]:
    """Return the step check: the default current steps by :data:`CURRENT_STEP` mid-mission
    (beyond the rate bound on purpose); per seed, through vision, self-triggered: the
    time after the step until the position error stays below :data:`RECOVERED_M`, the
    largest error after the step, and the estimate's error at the end."""
    t_step, change = CURRENT_STEP
    cfg = mission_config(CURRENTS[0], disturbance__current_steps=[[t_step, change]])
    k_step = round(t_step / cfg.scenario.dt)
    xd = np.asarray(cfg.scenario.x_d, dtype=float)
    rows = []
    for seed in seeds:
        result = seaservo.loop.mission.run_mission(
            cfg, "selftriggered", measurer=VisionMeasurer(cfg, seed), duration_s=duration_s,
            seed=seed,
        )  # fmt: skip
        s = build_summary(result)
        err = np.linalg.norm(result.states[k_step:, :3] - xd[:3], axis=1)
        late = np.flatnonzero(err >= RECOVERED_M)
        recovered: float | None = 0.0 if late.size == 0 else float((late[-1] + 1) * cfg.scenario.dt)
        if err.size == 0 or (late.size and late[-1] == err.size - 1):
            recovered = None  # the mission ended before the step, or before the recovery
        rows.append({
            "seed": seed,
            "recovered_s": recovered,
            "peak_error_m": round(float(err.max()), 5) if err.size else float("nan"),

            "current_error_mps": round((s["current_estimate"] or {}).get("error", float("nan")), 5),
            "solves": s["solves"],
            "observer": s["observer"],
            "max_state_violation": s["max_state_violation"],
        })  # fmt: skip
        print(f"current step seed {seed}: recovered after {rows[-1]['recovered_s']} s, peak "
              f"{rows[-1]['peak_error_m']:.4f} m", file=sys.stderr, flush=True)  # fmt: skip
    times = [r["recovered_s"] for r in rows]
    return {
        "t_step_s": t_step,
        "change_mps": change,
        "current_mean": CURRENTS[0][0],
        "recovered_m": RECOVERED_M,
        "missions": rows,
        "recovered_max_s": max(times) if None not in times else None,
        "recovered_mean_s": _mean([t for t in times if t is not None]),
    }


def distributed(
    seed: int, duration_s: float, current: tuple[float, float], pairs: int = 1
) -> dict[str, Any]:
    """Return, per policy, the distributed mission's figures (process CPU seconds).

    ``pairs`` > 1 runs that many missions per policy, the two policies alternated and the
    order swapped every pair (a drift of the machine's load hits both alike): the CPU
    figures are then the means over the runs (the ratio the pooled one, mean over mean),
    every other figure is the first run's, and ``pairs`` lists each pair's vehicle side
    and ratio. A single mission's vehicle side moves +-0.05 s from run to run here and
    periodic's +-0.4 s (docs/performance.md, "Vehicle side").
    """
    mean, bar = current
    table = {
        "scenario": {"seed": seed},
        "disturbance": {"current_mean": mean, "current_bar": bar},
    }
    from seaservo.demo import run_distributed  # heavy imports only when used

    runs: dict[str, list[dict[str, Any]]] = {policy: [] for policy in POLICIES}
    for i in range(max(1, pairs)):
        for policy in POLICIES if i % 2 == 0 else POLICIES[::-1]:
            with tempfile.TemporaryDirectory() as tmp:
                load = load1()
                s = run_distributed(
                    table, Path(tmp), policy, duration_s=duration_s, recording=False
                )
            cpu = {k: round(v, 3) for k, v in s["cpu_s"].items()}
            runs[policy].append({
                "seed": seed,
                "duration_s": duration_s,
                "load1_before": load,
                "solves": s["solves"],
                "frames": s["vision_frames"],
                "frames_rendered": s.get("frames_rendered"),
                "final_error_m": round(s["final_error"], 5),
                "settled_position_error_m": round(s["settled_position_error"], 5),
                "certified": s["certificates"]["certified"],
                "uncertified": s["certificates"]["uncertified"],
                "fallbacks": s["fallbacks"],
                "max_state_violation": s["max_state_violation"],
                "time_to_5cm_s": s["time_to_5cm_s"],
                "cpu_s": cpu,
                "cpu_vision_planner_s": round(cpu.get("vision", 0.0) + cpu.get("planner", 0.0), 3),
                # the vehicle side: what runs on the companion computer (docs/deploy.md)
                "cpu_vehicle_s": round(sum(cpu.get(n, 0.0) for n in VEHICLE_PROCESSES), 3),
            })  # fmt: skip
            print(
                f"distributed pair {i + 1} {policy:13s} vehicle side "
                f"{runs[policy][-1]['cpu_vehicle_s']:.3f} s (load {load})",
                file=sys.stderr,
                flush=True,
            )
    out: dict[str, Any] = {}
    for policy, rs in runs.items():
        first = dict(rs[0])
        names = sorted({n for r in rs for n in r["cpu_s"]})
        first["cpu_s"] = {n: round(_mean([r["cpu_s"].get(n, 0.0) for r in rs]), 3) for n in names}
        for key in ("cpu_vision_planner_s", "cpu_vehicle_s"):
            first[key] = round(_mean([r[key] for r in rs]), 3)
        first["runs"] = len(rs)
        out[policy] = first
    p, st = out["periodic"], out["selftriggered"]
    out["ratio"] = {
        key: round(st[key] / p[key], 4) if p[key] else float("nan")
        for key in ("solves", "frames", "cpu_vision_planner_s", "cpu_vehicle_s")
    }
    out["pairs"] = [
        {
            "selftriggered_s": a["cpu_vehicle_s"],
            "periodic_s": b["cpu_vehicle_s"],
            "ratio": round(a["cpu_vehicle_s"] / b["cpu_vehicle_s"], 4),
            "load1_before": [a["load1_before"], b["load1_before"]],
        }
        for a, b in zip(runs["selftriggered"], runs["periodic"], strict=True)
    ]
    return out


def draw_vehicle_cpu(d: dict[str, Any], path: Path) -> None:
    """Draw the vehicle side's process CPU (vision, planner, actuator and their sum) of the
    distributed missions ``d`` (:func:`distributed`), periodic against self-triggered, as a
    PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [*VEHICLE_PROCESSES, "vehicle side"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    width = 0.38
    for i, policy in enumerate(POLICIES):
        cpu = d[policy]["cpu_s"]
        values = [cpu.get(n, 0.0) for n in VEHICLE_PROCESSES] + [d[policy]["cpu_vehicle_s"]]
        xs = [j + (i - 0.5) * width for j in range(len(names))]
        bars = ax.bar(xs, values, width, label=f"{policy} ({d[policy]['solves']} solves)")
        ax.bar_label(bars, fmt="%.1f", fontsize=8)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel(f"process CPU s over {d['periodic']['duration_s']:.0f} s")
    ratio = d["ratio"]["cpu_vehicle_s"]
    ax.set_title(f"Vehicle-side CPU, demo mission: self-triggered / periodic = {ratio:.3f}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(
    seeds: tuple[int, ...] = SEEDS,
    currents: tuple[tuple[float, float], ...] = CURRENTS,
    duration_s: float = 60.0,
    with_distributed: bool = True,
    distributed_s: float = 60.0,
    overrides: dict[str, Any] | None = None,
    with_checks: bool = True,
    pairs: int = 1,
) -> dict[str, Any]:
    """Return the per-mission comparison (see the module docstring); ``overrides``
    (``section__key`` -> value) change the config of the one-process missions."""
    info = machine_info()
    cases: list[dict[str, Any]] = []
    for current in currents:
        cfg = mission_config(current, **(overrides or {}))
        missions: list[dict[str, Any]] = []
        for seed in seeds:
            for policy in POLICIES:  # interleaved, so that the load affects both alike
                m = one_mission(cfg, policy, seed, duration_s)
                missions.append(m)
                print(
                    f"current {current[0]} seed {seed} {policy:13s} solves {m['solves']:4d} "
                    f"frames {m['frames']:4d} cpu v {m['cpu_vision_s']:.2f} "
                    f"p {m['cpu_planner_s']:.2f} final {m['final_error_m']:.4f}",
                    file=sys.stderr,
                    flush=True,
                )
        cases.append(
            {
                "current_mean": current[0],
                "current_bar": current[1],
                "missions": missions,
                "summary": aggregate(missions),
            }
        )
    out: dict[str, Any] = {
        "machine": info,
        "measurement": "vision (rendered frame, pose estimator)",
        "duration_s": duration_s,
        "seeds": list(seeds),
        "overrides": dict(overrides or {}),
        "cases": cases,
    }
    if with_checks:
        out["horizons"] = horizons(seeds[:HORIZON_SEEDS], duration_s, currents[0])
        out["current_step"] = current_step(seeds[:STEP_SEEDS], duration_s)
    if with_distributed:
        out["distributed"] = distributed(seeds[0], distributed_s, currents[0], pairs)
        with contextlib.suppress(ImportError):  # matplotlib: the topside's (dev installs it)
            draw_vehicle_cpu(out["distributed"], VEHICLE_PLOT)
            out["distributed"]["plot"] = f"docs/{VEHICLE_PLOT.name}"
    out["machine"]["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    return out


def report(result: dict[str, Any]) -> str:
    """Return the averages and ratios as a plain-text table."""
    lines = [f"seeds {result['seeds']}, {result['duration_s']} s, {result['measurement']}"]
    for case in result["cases"]:
        sm = case["summary"]
        lines.append(f"current {case['current_mean']} / {case['current_bar']} m/s")
        for policy in POLICIES:
            a = sm[policy]
            lines.append(
                f"  {policy:13s} solves {a['solves']:7.1f} frames {a['frames']:7.1f} "
                f"cpu vision {a['cpu_vision_s']:.3f} planner {a['cpu_planner_s']:.3f} s "
                f"final {a['final_error_m']:.4f} m t5cm {a['time_to_5cm_s']}"
            )
        lines.append(f"  ratio {sm['ratio']}")
    if "distributed" in result:
        d = result["distributed"]
        for policy in POLICIES:
            lines.append(f"  distributed {policy}: {d[policy]}")
        lines.append(f"  distributed ratio {d['ratio']}")
    return "\n".join(lines)


def _only_distributed(args: argparse.Namespace, argv: list[str] | None) -> int:
    """Run only the distributed missions, draw :data:`VEHICLE_PLOT` and put them in the
    saved ``bench_missions`` result (its other parts stay)."""
    from bench.util import RESULTS, merge_results

    d = distributed(1, args.duration, CURRENTS[0], args.pairs)
    d["command"] = " ".join(["python -m bench.bench_missions", *(argv or sys.argv[1:])])
    d["machine"] = machine_info()
    draw_vehicle_cpu(d, VEHICLE_PLOT)
    d["plot"] = f"docs/{VEHICLE_PLOT.name}"
    for policy in POLICIES:
        print(f"distributed {policy}: {d[policy]}")
    print(f"distributed ratio {d['ratio']}; figure {d['plot']}")
    if len(d["pairs"]) > 1:
        print(f"pairs (vehicle side self / periodic): {pairs_text(d['pairs'])}")
    if not args.no_save:
        saved = (
            json.loads(RESULTS.read_text()).get("bench_missions", {}) if RESULTS.exists() else {}
        )
        merge_results(RESULTS, {"bench_missions": {**saved, "distributed": d}})
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print and merge into bench/results.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_missions", description=__doc__)
    ap.add_argument("--seeds", type=int, default=len(SEEDS), help="seeds 1..S")
    ap.add_argument("--duration", type=float, default=60.0, help="mission length, s")
    ap.add_argument("--no-distributed", action="store_true", help="skip the distributed runs")
    ap.add_argument("--no-checks", action="store_true", help="skip the horizon and step checks")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    ap.add_argument("--set", action="append", default=[], help="section__key=value override")
    ap.add_argument("--key", default="", help="save as bench_missions_<KEY>")
    ap.add_argument(
        "--pairs",
        type=int,
        default=1,
        help="distributed missions per policy, alternated (CPU: their mean; ratio pooled)",
    )
    ap.add_argument(
        "--only-distributed",
        action="store_true",
        help="only the distributed runs (and the vehicle-CPU figure): replaces the saved "
        "result's 'distributed' part",
    )
    args = ap.parse_args(argv)
    if args.only_distributed:
        return _only_distributed(args, argv)
    result = run(
        tuple(range(1, args.seeds + 1)),
        duration_s=args.duration,
        with_distributed=not args.no_distributed,
        overrides=parse_overrides(args.set),
        with_checks=not args.no_checks,
        pairs=args.pairs,
    )
    command = " ".join(["python -m bench.bench_missions", *(argv or sys.argv[1:])])
    key = f"bench_missions_{args.key}" if args.key else "bench_missions"
    return finish(result, key, command, report(result), save=not args.no_save)


if __name__ == "__main__":
    sys.exit(main())
