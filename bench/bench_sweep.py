"""How the savings of self-triggering grow or shrink with the disturbance bound, sigma, N
(and the ultimate level J_ub).

One-process missions (:func:`seaservo.loop.mission.run_mission`, 60 s from x_in to x_d) with the
**true state as the measurement** (no rendering: the trigger rule and the OCP alone; with
vision a frame is taken exactly at each solve, so the frame ratio equals the solve ratio),
periodic against self-triggered on the same seeds, one parameter varied at a time from
the defaults (``common/default.toml``):

- ``current``: the current's bound ``current_bar`` (the disturbance bound the tightening and
  the trigger rule use), with the simulated mean magnitude at 0.857 x the bound as in the
  defaults (0.03 / 0.035 m/s);
- ``sigma``: the trigger parameter of (19)-(20) (periodic does not depend on it);
- ``N``: the prediction horizon (d_i <= min(N - 1, 19));
- ``ultimate_level``: J_ub of the rule (below it, J* need only stay below J_ub), the
  documented trade-off between solves and the error held at x_d.

Per point, averaged over the seeds: solves of each policy, their ratio, the ratio of the
planner's in-process CPU seconds (``time.process_time()`` around ``Planner.plan``), the
final errors and the time to 5 cm. ``python -m bench.bench_sweep [--seeds 3]
[--plot docs/savings_sweep.png]``; the suite runner draws the plot too.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_missions import one_mission
from bench.util import finish, machine_info
from common.config import Config, default_config

SEEDS = (1, 2, 3)
#: current bounds (m/s); mean = MEAN_OVER_BAR x bound
CURRENT_BARS = (0.0, 0.0175, 0.035, 0.045, 0.055)
MEAN_OVER_BAR = 0.03 / 0.035
SIGMAS = (0.2, 0.35, 0.5, 0.65, 0.8, 0.95)
HORIZONS = (10, 15, 20, 25, 30)
ULTIMATE_LEVELS = (0.5, 1.0, 2.0, 4.0, 8.0)  # J_ub of the certified rule (issue 15)
PLOT = Path(__file__).resolve().parents[1] / "docs" / "savings_sweep.png"


def point_config(param: str, value: float) -> Config:
    """Return the default config with ``param`` ("current", "sigma", "N" or
    "ultimate_level") at ``value``."""
    if param == "current":
        return default_config(
            disturbance__current_bar=value, disturbance__current_mean=MEAN_OVER_BAR * value
        )
    if param == "sigma":
        return default_config(trigger__sigma=value)
    if param == "N":
        return default_config(mpc__N=int(value))
    if param == "ultimate_level":
        return default_config(trigger__ultimate_level=value)
    raise ValueError(f"unknown sweep parameter {param!r}")


def _mean(values: list[float]) -> float:
    return round(float(np.mean(values)), 5) if values else float("nan")


def sweep_point(
    param: str,
    value: float,
    seeds: tuple[int, ...],
    duration_s: float,
    periodic_cache: dict[int, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Return the averaged figures of one sweep point; ``periodic_cache`` (seed -> mission)
    is reused instead of running periodic when given (sigma does not change periodic)."""
    per: list[dict[str, Any]] = []
    st: list[dict[str, Any]] = []
    for seed in seeds:
        cfg = point_config(param, value)
        if periodic_cache is not None and seed in periodic_cache:
            per.append(periodic_cache[seed])
        else:
            per.append(one_mission(cfg, "periodic", seed, duration_s, vision=False))
            if periodic_cache is not None:
                periodic_cache[seed] = per[-1]
        st.append(one_mission(cfg, "selftriggered", seed, duration_s, vision=False))

    def avg(ms: list[dict[str, Any]], key: str) -> float:
        return _mean([m[key] for m in ms if m[key] is not None])

    p_solves, s_solves = avg(per, "solves"), avg(st, "solves")
    p_cpu, s_cpu = avg(per, "cpu_planner_s"), avg(st, "cpu_planner_s")
    return {
        "param": param,
        "value": value,
        "periodic_solves": p_solves,
        "selftriggered_solves": s_solves,
        "solve_ratio": round(s_solves / p_solves, 4),
        "cpu_planner_ratio": round(s_cpu / p_cpu, 4) if p_cpu else float("nan"),
        "periodic_final_error_m": avg(per, "final_error_m"),
        "selftriggered_final_error_m": avg(st, "final_error_m"),
        "periodic_time_to_5cm_s": avg(per, "time_to_5cm_s"),
        "selftriggered_time_to_5cm_s": avg(st, "time_to_5cm_s"),
        "selftriggered_reached_5cm": sum(m["time_to_5cm_s"] is not None for m in st),
        "selftriggered_fallbacks": avg(st, "fallbacks"),
    }


def run(
    seeds: tuple[int, ...] = SEEDS,
    duration_s: float = 60.0,
    grid: dict[str, tuple[float, ...]] | None = None,
    plot: Path | None = PLOT,
) -> dict[str, Any]:
    """Return the sweep (see the module docstring) and draw ``plot`` (PNG) unless None."""
    grid = grid or {
        "current": CURRENT_BARS,
        "sigma": SIGMAS,
        "N": HORIZONS,
        "ultimate_level": ULTIMATE_LEVELS,
    }
    info = machine_info()
    points: list[dict[str, Any]] = []
    for param, values in grid.items():
        # periodic does not depend on the trigger's parameters: run it once per seed
        cache: dict[int, dict[str, Any]] | None = (
            {} if param in ("sigma", "ultimate_level") else None
        )
        for value in values:
            pt = sweep_point(param, value, seeds, duration_s, cache)
            points.append(pt)
            print(
                f"{param} {value}: solves {pt['periodic_solves']} -> "
                f"{pt['selftriggered_solves']} ({pt['solve_ratio']:.3f}), final "
                f"{pt['periodic_final_error_m']:.4f} -> {pt['selftriggered_final_error_m']:.4f}",
                file=sys.stderr,
                flush=True,
            )
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    result = {
        "machine": info,
        "measurement": "truth (no vision)",
        "seeds": list(seeds),
        "duration_s": duration_s,
        "points": points,
    }
    if plot is not None:
        draw(result, plot)
        result["plot"] = f"docs/{plot.name}" if plot.parent.name == "docs" else plot.name
    return result


_LABELS = {
    "current": "current bound current_bar [m/s]",
    "sigma": "trigger sigma",
    "N": "horizon N [steps]",
    "ultimate_level": "ultimate level J_ub",
}


def draw(result: dict[str, Any], path: Path) -> None:
    """Draw the sweep: per parameter, the solve and CPU ratios and the final errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = list(dict.fromkeys(p["param"] for p in result["points"]))
    fig, axes = plt.subplots(2, len(params), figsize=(4.2 * len(params), 6.4), squeeze=False)
    for j, param in enumerate(params):
        pts = [p for p in result["points"] if p["param"] == param]
        x = [p["value"] for p in pts]
        top, bottom = axes[0][j], axes[1][j]
        top.plot(x, [p["solve_ratio"] for p in pts], "o-", label="solves (= frames)")
        top.plot(x, [p["cpu_planner_ratio"] for p in pts], "s--", label="planner CPU")
        top.axhline(0.25, color="grey", lw=0.8, ls=":", label="25 % target")
        top.set_ylim(0, max(0.6, *(p["cpu_planner_ratio"] for p in pts)) * 1.05)
        top.set_ylabel("self-triggered / periodic")
        top.grid(alpha=0.3)
        bottom.plot(x, [100 * p["periodic_final_error_m"] for p in pts], "o-", label="periodic")
        bottom.plot(
            x, [100 * p["selftriggered_final_error_m"] for p in pts], "s-", label="self-triggered"
        )
        bottom.set_ylabel("final error [cm]")
        bottom.set_xlabel(_LABELS.get(param, param))
        bottom.grid(alpha=0.3)
        if j == 0:
            top.legend(fontsize=8)
            bottom.legend(fontsize=8)
    fig.suptitle(
        f"Savings of self-triggering (truth measurement, mean of seeds {result['seeds']}, "
        f"{result['duration_s']:.0f} s missions)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(result: dict[str, Any]) -> str:
    """Return the sweep as a plain-text table."""
    lines = [
        f"{result['measurement']}, seeds {result['seeds']}; param value | solves per -> st "
        "(ratio) | cpu ratio | final error per -> st [cm]"
    ]
    for p in result["points"]:
        lines.append(
            f"  {p['param']:7s} {p['value']:7g} | {p['periodic_solves']:6.1f} -> "
            f"{p['selftriggered_solves']:6.1f} ({p['solve_ratio']:.3f}) | "
            f"{p['cpu_planner_ratio']:.3f} | {100 * p['periodic_final_error_m']:.2f} -> "
            f"{100 * p['selftriggered_final_error_m']:.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print, plot and merge into bench/results.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_sweep", description=__doc__)
    ap.add_argument("--seeds", type=int, default=len(SEEDS), help="seeds 1..S")
    ap.add_argument("--duration", type=float, default=60.0, help="mission length, s")
    ap.add_argument("--plot", type=Path, default=PLOT, help="PNG to write")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    args = ap.parse_args(argv)
    result = run(tuple(range(1, args.seeds + 1)), args.duration, plot=args.plot)
    command = " ".join(["python -m bench.bench_sweep", *(argv or sys.argv[1:])])
    return finish(result, "bench_sweep", command, report(result), save=not args.no_save)


if __name__ == "__main__":
    sys.exit(main())
