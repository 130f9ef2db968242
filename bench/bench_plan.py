"""The whole plan call (solve + candidate + certificate + trigger + checks), variant against
variant, interleaved on the same states (issue 17).

Every variant is a ``Planner`` with the periodic policy (every step plans) in this one
process; the reference plant is stepped with the first variant's plans and every state goes
to every planner in turn, the order rotating from step to step, each call timed (wall ms and
the thread's CPU ms) with the solver's ``solve_ms``. So the variants meet the same states
under the same load, microseconds apart, and the ratio of their medians is the figure
(absolute times on the shared 2-core machine moved 2.5x with load). The plans are compared
with the reference's (the largest difference of the first control; the plans whose status
or open-loop length differ).

Variants: ``casadi`` (CasADi's FATROP, ``mpc.codegen = false``), ``generated`` (FATROP
generated to C, ``mpc.codegen = true``, services/planner/codegen.py) and, with
``--baseline REV``, ``baseline``: the planner of git revision REV ("today's" plan call of
issue 17), extracted to a temporary directory and imported beside this tree's (its modules
are swapped into ``sys.modules`` while it is imported and built, then set aside: its
functions keep their own module globals).

``python -m bench.bench_plan [--baseline REV] [--repeats R] [--no-save]``; ``run()`` is what
``python -m bench`` calls (casadi against generated, two closed loops).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from io import BytesIO
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from bench.util import BENCH_DIR, RESULTS, load1, machine_info, merge_results, stats
from common.config import Config, default_config
from services.planner.core import Planner
from services.simplant.plant import Plant

ROOT = BENCH_DIR.parent
_PACKAGES = ("common", "services")

#: a planner variant: (name, a factory of its planner)
Variant = tuple[str, Callable[[], Any]]


def extract_revision(rev: str, into: Path) -> Path:
    """Extract the tree of git revision ``rev`` of this repository into ``into``; return it."""
    data = subprocess.run(
        ["git", "archive", "--format=tar", rev], cwd=ROOT, capture_output=True, check=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


@contextlib.contextmanager
def _modules_of(root: Path, saved: dict[str, Any]) -> Iterator[None]:
    """Make ``import common...`` / ``services...`` import from ``root`` inside the block:
    this tree's modules are set aside and restored after; those of ``root`` imported in the
    block are kept in ``saved`` for the next block (the baseline's planners are built in
    one)."""
    ours = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _PACKAGES}
    for k in ours:
        del sys.modules[k]
    sys.modules.update(saved)
    sys.path.insert(0, str(root))
    try:
        yield
    finally:
        sys.path.remove(str(root))
        theirs = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _PACKAGES}
        for k in theirs:
            del sys.modules[k]
        saved.update(theirs)
        sys.modules.update(ours)


def baseline_variant(root: Path) -> Variant:
    """Return the variant of the planner in the tree ``root`` (its own default config)."""
    saved: dict[str, Any] = {}

    def make() -> Any:
        with _modules_of(root, saved):
            import common.config as their_config
            import services.planner.core as their_core

            return their_core.Planner(their_config.default_config(), policy="periodic")

    return "baseline", make


def config_variant(name: str, cfg: Config, **mpc: Any) -> Variant:
    """Return the variant of this tree's planner on ``cfg`` with the ``mpc`` changes."""
    vcfg = msgspec.structs.replace(cfg, mpc=msgspec.structs.replace(cfg.mpc, **mpc))
    return name, lambda: Planner(vcfg, policy="periodic")


def interleaved(
    variants: Sequence[Variant], repeats: int = 2, steps: int | None = None
) -> dict[str, Any]:
    """Return the figures of the plan call of every variant over ``repeats`` closed loops
    of the reference mission (its first ``steps``; default all), each with fresh planners.

    Per variant: ``plan_ms`` and ``plan_cpu_ms`` (the whole call), ``solve_ms``,
    ``rest_ms`` (plan minus solve, per call), ``ratio`` (median plan_ms over the first
    variant's, and the CPU's), ``max_du0`` (the largest difference of a first control from
    the first variant's, m/s or rad/s), ``status_differs`` (plans whose status or d differ).
    """
    cfg = default_config()
    steps = steps or round(cfg.scenario.duration_s / cfg.scenario.dt)
    names = [name for name, _ in variants]
    rec: dict[str, dict[str, list[float]]] = {
        n: {"wall": [], "cpu": [], "solve": []} for n in names
    }
    du = dict.fromkeys(names, 0.0)
    differs = dict.fromkeys(names, 0)
    codegen: dict[str, bool] = {}
    load = [load1()]
    t0 = time.perf_counter()
    logging.disable(logging.WARNING)  # the planners' warnings are the same in every variant
    try:
        for rep in range(repeats):
            planners = {name: make() for name, make in variants}
            for name, pl in planners.items():
                codegen[name] = bool(getattr(pl.ocp, "codegen", False))
            plant = Plant(cfg)
            for k in range(steps):
                x = plant.state.copy()
                plans = {}
                shift = (k + rep) % len(names)
                for name in names[shift:] + names[:shift]:
                    tw, tc = time.perf_counter(), time.thread_time()
                    plans[name] = planners[name].plan(x, k)
                    cpu, wall = time.thread_time() - tc, time.perf_counter() - tw
                    rec[name]["wall"].append(wall * 1e3)
                    rec[name]["cpu"].append(cpu * 1e3)
                    rec[name]["solve"].append(plans[name].solve_ms)
                ref = plans[names[0]]
                for name, p in plans.items():
                    du[name] = max(du[name], float(np.max(np.abs(p.controls[0] - ref.controls[0]))))
                    differs[name] += int(p.status != ref.status or p.d != ref.d)
                plant.step(ref.controls[0])
            load.append(load1())
    finally:
        logging.disable(logging.NOTSET)
    first = rec[names[0]]
    out: dict[str, Any] = {}
    for name in names:
        r = rec[name]
        walls, solves = np.asarray(r["wall"]), np.asarray(r["solve"])
        out[name] = {
            "codegen": codegen.get(name, False),
            "plan_ms": stats(r["wall"]),
            "plan_cpu_ms": stats(r["cpu"]),
            "solve_ms": stats(r["solve"]),
            "rest_ms": stats(list(walls - solves)),
            "ratio": round(float(np.median(walls) / np.median(first["wall"])), 3),
            "ratio_cpu": round(float(np.median(r["cpu"]) / np.median(first["cpu"])), 3),
            "max_du0": du[name],
            "status_differs": differs[name],
        }
    return {
        "variants": out,
        "order": names,
        "steps": steps,
        "repeats": repeats,
        "load1": load,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run(baseline: str | None = None, repeats: int = 2, steps: int | None = None) -> dict[str, Any]:
    """Return :func:`interleaved` of the variants (with ``baseline`` first when given)."""
    info = machine_info()
    cfg = default_config()
    with tempfile.TemporaryDirectory() as tmp:
        variants: list[Variant] = []
        if baseline:
            variants.append(baseline_variant(extract_revision(baseline, Path(tmp))))
        variants += [
            config_variant("casadi", cfg, codegen=False),
            config_variant("generated", cfg, codegen=True),
        ]
        result = interleaved(variants, repeats, steps)
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    result["machine"] = info
    result["baseline_rev"] = baseline
    return result


def report(result: dict[str, Any]) -> str:
    """Return the figures of :func:`run` as plain text (ms)."""
    lines = [
        f"plan call, periodic reference mission, {result['steps']} states x "
        f"{result['repeats']} loops, interleaved; load {result['load1']}",
        f"{'variant':10s} {'plan med':>8s} {'p95':>6s} {'cpu med':>7s} {'solve med':>9s} "
        f"{'rest med':>8s} {'ratio':>6s} {'cpu ratio':>9s} {'max du0':>8s} {'differ':>6s}",
    ]
    for name in result["order"]:
        v = result["variants"][name]
        lines.append(
            f"{name:10s} {v['plan_ms']['median']:8.3f} {v['plan_ms']['p95']:6.2f} "
            f"{v['plan_cpu_ms']['median']:7.3f} {v['solve_ms']['median']:9.3f} "
            f"{v['rest_ms']['median']:8.3f} {v['ratio']:6.3f} {v['ratio_cpu']:9.3f} "
            f"{v['max_du0']:8.1e} {v['status_differs']:6d}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the plan-call benchmark from the command line, print it and save it."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_plan", description=__doc__)
    ap.add_argument("--baseline", default=None, help="git revision of today's plan call")
    ap.add_argument("--repeats", type=int, default=2, help="closed loops")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    args = ap.parse_args(argv)
    result = run(args.baseline, args.repeats)
    result["command"] = "python -m bench.bench_plan " + " ".join(argv or sys.argv[1:])
    print(report(result))
    if not args.no_save:
        key = "bench_plan_baseline" if args.baseline else "bench_plan"
        merge_results(RESULTS, {key: result})
        print(f"saved under {key} in {RESULTS.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
