"""OCP solve time along the closed loop of the reference scenario (issues 2 and 9).

For every solver variant (IPOPT, FATROP, SQP with qrqp; each with and without the gcc JIT
build of the NLP functions) and N = 10, 20, 30:

- warm: the reference mission run with the ``periodic`` policy (every step solves), the
  Planner warm starting each solve at the shifted previous plan, as in operation;
- cold: the same OCPs (the observer's start state, the terminal level and the parameters:
  current estimate, tightening, targets, of every warm solve) re-solved from the
  zero-input guess rolled out with the current, as a solve without a previous plan.
  (Until 2026-12-15 the cold solves dropped the instance's parameters, solving another
  OCP with the warm one's terminal level: at N = 30 391 of 400 of those failed; with the
  parameters 399 of 400 converge.)

Per case: median / p95 / max of the solver call (wall ms: the figure the targets are
about); the CPU time of the thread over the whole ``Planner.plan`` call (warm) or the
solve (cold), which on a shared machine leaves out the time the process was preempted;
iteration counts; how many solves converged and how many plans were the (15) fallback;
and the final error of the warm mission (to see that the quality held).

``python -m bench.bench_nmpc [--solvers ipopt,fatrop-jit] [--N 20] [--repeats R]``
measures the chosen solver of ``common/default.toml`` (``mpc.solver``, ``mpc.jit``) by
default and saves it under ``bench_nmpc`` in bench/results.json; ``--all`` measures every
variant (about 10 minutes) and saves it under ``bench_nmpc_variants``. ``run()`` is what
``python -m bench`` calls: the chosen solver, three closed loops per case.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import casadi as ca
import msgspec
import numpy as np

from bench.util import finish
from common.config import Config, default_config
from services.planner.core import Planner, rollout_with
from services.planner.ocp import OcpParams, OcpSolver
from services.simplant.plant import Plant

#: variant name -> (mpc.solver, mpc.jit, nlpsol options over the built-in ones); every
#: variant runs CasADi's solver (``mpc.codegen = false``) but those of :data:`CODEGEN`
VARIANTS: dict[str, tuple[str, bool, dict[str, Any]]] = {
    "ipopt": ("ipopt", False, {}),
    "ipopt-jit": ("ipopt", True, {}),
    # monotone mu from 1e-3 with IPOPT's warm-start init point (primal guess only)
    "ipopt-ws-jit": (
        "ipopt",
        True,
        {
            "ipopt.mu_strategy": "monotone",
            "ipopt.mu_init": 1e-3,
            "ipopt.warm_start_init_point": "yes",
        },
    ),
    "fatrop": ("fatrop", False, {}),
    "fatrop-jit": ("fatrop", True, {}),
    # FATROP's own default barrier start instead of 1e-5
    "fatrop-mu0.1": ("fatrop", False, {"fatrop.mu_init": 1e-1}),
    "sqp": ("sqp", False, {}),
    "sqp-jit": ("sqp", True, {}),
    # the whole FATROP solver generated to C (services/planner/codegen.py, mpc.codegen)
    "fatrop-codegen": ("fatrop", False, {}),
}
#: the variants that run the solver generated to C (``mpc.codegen = true``)
CODEGEN = frozenset({"fatrop-codegen"})
HORIZONS = (10, 20, 30)


def machine_info() -> dict[str, Any]:
    """Return the machine and software the figures come from (CPU, cores, load, versions)."""
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model,
        "nproc": os.cpu_count(),
        "loadavg": [round(v, 2) for v in os.getloadavg()],
        "python": platform.python_version(),
        "casadi": ca.CasadiMeta.version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def stats_ms(values: list[float]) -> dict[str, float]:
    """Return median / p95 / max / mean (ms, 3 decimals) of ``values``; NaN when empty."""
    if not values:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    a = np.asarray(values, dtype=float)
    return {
        "median": round(float(np.median(a)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "max": round(float(np.max(a)), 3),
        "mean": round(float(np.mean(a)), 3),
        "n": len(values),
    }


@contextlib.contextmanager
def _env(name: str, value: str) -> Iterator[None]:
    """Set the environment variable ``name`` to ``value`` for the duration of the block."""
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            del os.environ[name]
        else:
            os.environ[name] = old


def variant_config(cfg: Config, solver: str, jit: bool, N: int, codegen: bool = False) -> Config:
    """Return ``cfg`` with ``mpc.solver``, ``mpc.jit``, ``mpc.N`` and ``mpc.codegen`` replaced."""
    mpc = msgspec.structs.replace(cfg.mpc, solver=solver, jit=jit, N=N, codegen=codegen)
    return msgspec.structs.replace(cfg, mpc=mpc)


def bench_case(
    cfg: Config,
    solver: str,
    jit: bool,
    N: int,
    repeats: int = 1,
    options: dict[str, Any] | None = None,
    codegen: bool = False,
) -> dict[str, Any]:
    """Return the figures of one (solver, jit, N, options, codegen) case over ``repeats``
    loops.

    Times in ms; ``build_s``: OCP solver construction including any compilation or the
    load of a cached compiled library (s); ``codegen``: the solver generated to C ran.
    """
    vcfg = variant_config(cfg, solver, jit, N, codegen)
    planner = Planner(vcfg, policy="periodic")
    if options:
        planner.ocp = OcpSolver(vcfg, options=options)
    ocp = planner.ocp
    build_s = ocp.build_s
    compile_s = None
    if jit or codegen:  # the first construction: compile into an empty cache
        with tempfile.TemporaryDirectory() as tmp, _env("SEASERVO_CACHE_DIR", tmp):
            compile_s = round(OcpSolver(vcfg, options=options).build_s, 3)
    dt = vcfg.scenario.dt
    steps = round(vcfg.scenario.duration_s / dt)
    warm_ms: list[float] = []
    plan_ms: list[float] = []
    plan_cpu_ms: list[float] = []
    cold_cpu_ms: list[float] = []
    warm_iter: list[int] = []
    cold_ms: list[float] = []
    cold_iter: list[int] = []
    counts = {"optimal": 0, "fallback": 0, "hold": 0}
    cold_ok = 0
    bad_status: dict[str, int] = {}
    final_errors: list[float] = []
    x_d = np.asarray(vcfg.scenario.x_d, dtype=float)
    rep_ms: list[list[float]] = []
    rep_x: list[list[np.ndarray]] = []
    for _rep in range(repeats):
        planner.reset()
        plant = Plant(vcfg)
        points: list[tuple[np.ndarray, float, OcpParams]] = []
        rep_ms.append([])
        rep_x.append([])
        for k in range(steps):
            x = plant.state
            rep_x[-1].append(np.array(x, dtype=float))
            tp, tc = time.perf_counter(), time.thread_time()
            plan = planner.plan(x, k)
            plan_cpu_ms.append((time.thread_time() - tc) * 1000.0)
            plan_ms.append((time.perf_counter() - tp) * 1000.0)
            if ocp.last is not None:
                warm_iter.append(ocp.last.iterations)
            warm_ms.append(plan.solve_ms)
            rep_ms[-1].append(plan.solve_ms)
            counts[plan.status] = counts.get(plan.status, 0) + 1
            if plan.status != "optimal":
                bad_status[plan.solver_status] = bad_status.get(plan.solver_status, 0) + 1
            if plan.ocp_params is not None:  # a solve (not a hold): its OCP, cold
                points.append((plan.states[0], plan.alpha_f, plan.ocp_params))
            plant.step(plan.controls[0])
        final_errors.append(float(np.linalg.norm(plant.state - x_d)))
        zeros = np.zeros((N, 3))
        for x0, alpha_f, params in points:
            guess = rollout_with(x0, zeros, params.c, dt)
            tc = time.thread_time()
            sol = ocp.solve(x0, alpha_f, guess, zeros, params)
            cold_cpu_ms.append((time.thread_time() - tc) * 1000.0)
            cold_ms.append(sol.solve_ms)
            cold_iter.append(sol.iterations)
            cold_ok += int(sol.ok)
    repeat_min = min_over_repeats(rep_ms, rep_x)
    return {
        "solver": solver,
        "jit": bool(ocp.jit),
        "codegen": bool(ocp.codegen),
        "jit_requested": jit,
        "N": N,
        "build_s": round(build_s, 3),
        "jit_compile_s": compile_s,
        "solves": len(warm_ms),
        "warm": {
            "solve_ms": stats_ms(warm_ms),
            "plan_ms": stats_ms(plan_ms),
            "plan_cpu_ms": stats_ms(plan_cpu_ms),
            "solve_ms_repeat_min": stats_ms(repeat_min) if repeat_min else None,
            "repeat_min_steps": len(repeat_min),
            "optimal": counts["optimal"],
            "fallback": counts["fallback"],
            "hold": counts["hold"],
            "failed_status": bad_status,
            "final_error_m": round(float(np.mean(final_errors)), 4),
            "iterations_median": float(np.median(warm_iter)) if warm_iter else float("nan"),
            "iterations_max": int(max(warm_iter)) if warm_iter else -1,
        },
        "cold": {
            "solve_ms": stats_ms(cold_ms),
            "solve_cpu_ms": stats_ms(cold_cpu_ms),
            "converged": cold_ok,
            "failed": len(cold_ms) - cold_ok,
            "iterations_median": float(np.median(cold_iter)) if cold_iter else float("nan"),
            "iterations_max": int(max(cold_iter)) if cold_iter else -1,
        },
    }


def min_over_repeats(rep_ms: list[list[float]], rep_x: list[list[np.ndarray]]) -> list[float]:
    """Return, for every step whose measured state is the same in all repeated closed
    loops, the smallest of that step's solve times (ms) over the loops.

    The loops are deterministic (same seed, same warm starts) unless a solve went over
    its budget, so the same step solves the same problem in each; a stall of the machine
    (a vCPU descheduled by the host, see :func:`stall_probe`) hits one loop's solve, not
    all of them. The max of these minima is the longest solve the mission needs; the raw
    max also holds the machine's stalls. Empty with fewer than two loops.
    """
    if len(rep_ms) < 2:
        return []
    out = []
    for k in range(min(len(r) for r in rep_ms)):
        if all(np.array_equal(rep_x[0][k], xs[k]) for xs in rep_x[1:]):
            out.append(min(r[k] for r in rep_ms))
    return out


def stall_probe(n: int = 2400) -> dict[str, float]:
    """Time a fixed workload (six 120 x 120 matrix products, ~0.5 ms, one thread) ``n``
    times and return its wall-time stats (ms) and ``stalls``: how many took more than 10x
    the median. The work is the same each time: its spread is the machine's, not the
    code's (on the shared VM of docs/performance.md single calls stall for tens of ms
    while the thread's own CPU counter runs on, with no page fault or context switch)."""
    rng = np.random.default_rng(0)
    a = rng.random((120, 120))
    times = []
    for _ in range(n):
        t = time.perf_counter()
        x = a
        for _ in range(6):
            x = x @ a
            x /= float(np.abs(x).max())
        times.append((time.perf_counter() - t) * 1000.0)
    stats = stats_ms(times)
    stats["stalls"] = int(sum(1 for v in times if v > 10 * stats["median"]))
    return stats


def chosen_variant(cfg: Config) -> str:
    """Return the name of the variant that ``cfg`` (``mpc.solver``, ``mpc.jit``) selects."""
    for name, (solver, jit, options) in VARIANTS.items():
        codegen = name in CODEGEN
        if codegen != (cfg.mpc.codegen and cfg.mpc.solver == "fatrop"):
            continue
        if solver == cfg.mpc.solver and (codegen or jit == cfg.mpc.jit) and not options:
            return name
    raise ValueError(f"no benchmark variant for solver {cfg.mpc.solver!r}, jit {cfg.mpc.jit}")


def run(
    variants: list[str] | None = None,
    horizons: tuple[int, ...] = HORIZONS,
    repeats: int = 3,
) -> dict[str, Any]:
    """Return the NMPC solve-time figures of ``variants`` (default: the configured solver
    only) at every horizon (see module doc).

    Keys: ``machine`` (CPU, cores, load before and after, versions, date), ``cases``: a
    list of :func:`bench_case` results, ``command``.
    """
    cfg = default_config()
    names = variants or [chosen_variant(cfg)]
    info = machine_info()
    cases = []
    for name in names:
        solver, jit, options = VARIANTS[name]
        for N in horizons:
            case = bench_case(cfg, solver, jit, N, repeats, options, name in CODEGEN)
            case["variant"] = name
            case["options"] = options
            cases.append(case)
            print(_row(case), file=sys.stderr, flush=True)
    probe = stall_probe()
    print(f"stall probe: {probe}", file=sys.stderr, flush=True)
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    return {
        "machine": info,
        "stall_probe_ms": probe,
        "scenario": {
            "steps": round(cfg.scenario.duration_s / cfg.scenario.dt),
            "policy": "periodic",
            "repeats": repeats,
            "default_solver": cfg.mpc.solver,
            "default_jit": cfg.mpc.jit,
        },
        "cases": cases,
    }


_HEADER = " ".join(
    [
        f"{'variant':13s} {'N':>3s} {'build s':>7s} {'cc s':>5s} |",
        f"{'warm med':>8s} {'p95':>6s} {'max':>6s} {'cpu med':>7s} {'p95':>6s}",
        f"{'opt':>4s} {'fb':>3s} |",
        f"{'cold med':>8s} {'p95':>6s} {'max':>6s} {'fail':>4s} | {'final m':>7s}",
    ]
)


def _row(c: dict[str, Any]) -> str:
    w, co = c["warm"], c["cold"]
    ws, cs = w["solve_ms"], co["solve_ms"]
    cc = "-" if c.get("jit_compile_s") is None else f"{c['jit_compile_s']:.1f}"
    name = c.get("variant", c["solver"]) + ("" if c["jit"] == c["jit_requested"] else "(!)")
    return " ".join(
        [
            f"{name:13s} {c['N']:3d} {c['build_s']:7.2f} {cc:>5s} |",
            f"{ws['median']:8.2f} {ws['p95']:6.2f} {ws['max']:6.2f}",
            f"{w['plan_cpu_ms']['median']:7.2f} {w['plan_cpu_ms']['p95']:6.2f}",
            f"{w['optimal']:4d} {w['fallback']:3d} |",
            f"{cs['median']:8.2f} {cs['p95']:6.2f} {cs['max']:6.2f} {co['failed']:4d} |",
            f"{w['final_error_m']:7.4f}",
        ]
    )


def report(result: dict[str, Any]) -> str:
    """Return the figures of :func:`run` as a plain-text table (ms)."""
    m = result["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['nproc']} cores, load {m['loadavg']} -> "
        f"{m.get('loadavg_after')}, casadi {m['casadi']}, python {m['python']}, {m['date']}",
        "solve ms along the periodic mission; opt/fb = optimal / (15) fallback plans;"
        " cold fail = cold solves not converged",
        _HEADER,
    ]
    lines += [_row(c) for c in result["cases"]]
    return "\n".join(lines)


def markdown(result: dict[str, Any]) -> str:
    """Return the figures of :func:`run` as a Markdown table (ms) for docs/performance.md."""
    head = (
        "| variant | N | warm median | warm p95 | warm max | optimal / fallback "
        "| plan CPU median / p95 | iterations median / max "
        "| cold median | cold p95 | cold max | cold not converged "
        "| JIT compile s |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    rows = [head]
    for c in result["cases"]:
        w, co = c["warm"], c["cold"]
        ws, cs = w["solve_ms"], co["solve_ms"]
        cc = "-" if c.get("jit_compile_s") is None else f"{c['jit_compile_s']:.1f}"
        rows.append(
            f"| {c['variant']} | {c['N']} | {ws['median']:.2f} | {ws['p95']:.2f} "
            f"| {ws['max']:.1f} | {w['optimal']} / {w['fallback']} "
            f"| {w['plan_cpu_ms']['median']:.2f} / {w['plan_cpu_ms']['p95']:.2f} "
            f"| {w['iterations_median']:.0f} / {w['iterations_max']} "
            f"| {cs['median']:.2f} "
            f"| {cs['p95']:.2f} | {cs['max']:.1f} | {co['failed']} | {cc} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the NMPC benchmark from the command line, print it and merge it into results."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_nmpc", description=__doc__)
    ap.add_argument(
        "--solvers", default="", help="comma-separated variants (default: the configured one)"
    )
    ap.add_argument(
        "--all",
        action="store_true",
        help="every variant (about 10 min); saved under bench_nmpc_variants",
    )
    ap.add_argument("--N", default="10,20,30", help="comma-separated horizons")
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per case")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    ap.add_argument(
        "--markdown", action="store_true", help="print the saved results as a Markdown table"
    )
    args = ap.parse_args(argv)
    if args.markdown:
        from bench.util import RESULTS

        key = "bench_nmpc_variants" if args.all else "bench_nmpc"
        print(markdown(json.loads(RESULTS.read_text())[key]))
        return 0
    variants = list(VARIANTS) if args.all else [v for v in args.solvers.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"unknown variant(s) {unknown}; have {list(VARIANTS)}")
        return 2
    horizons = tuple(int(n) for n in args.N.split(","))
    result = run(variants or None, horizons, args.repeats)
    command = "python -m bench.bench_nmpc " + " ".join(argv or sys.argv[1:])
    key = "bench_nmpc_variants" if args.all else "bench_nmpc"
    finish(result, key, command, report(result), save=not args.no_save)
    if args.no_save:
        print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
