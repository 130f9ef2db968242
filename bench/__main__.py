"""Run every ``bench/bench_*.py`` module and merge their results into bench/results.json.

Usage: ``python -m bench [NAME ...] [--out FILE] [--no-doc]`` where NAME is a module name
with or without its ``bench_`` prefix (default: all modules). Exit status 1 if a module
failed; its error is recorded under its name and the other modules still run. Every
result carries the machine (CPU, cores, load at its start and end, versions, date) and
the command; afterwards the tables of docs/performance.md are regenerated from the
results file (``bench.report``) unless ``--no-doc`` or ``--out`` names another file.

Whole suite (``make bench``) on the 2-core machine: about 5-6 minutes. Heavier variants:
``python -m bench.bench_nmpc --all`` (every solver variant, ~10 min),
``python -m bench.bench_missions --seeds 10``, ``python -m bench.bench_sweep --seeds 5``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from bench.util import BENCH_DIR, RESULTS, merge_results


def discover() -> list[str]:
    """Return the names of the ``bench_*`` modules of this package, sorted."""
    return sorted(
        m.name for m in pkgutil.iter_modules([str(BENCH_DIR)]) if m.name.startswith("bench_")
    )


def run_module(name: str, command: str = "python -m bench") -> tuple[dict[str, Any], str]:
    """Import ``bench.<name>``, call its ``run()`` and return (result, report text).

    The result gets ``machine`` (when the module gives none; ``loadavg_after`` in any
    case), ``command`` (the suite's command line unless the module set its own) and
    ``bench_wall_s``.
    """
    from bench.util import machine_info

    mod = importlib.import_module(f"bench.{name}")
    info = machine_info()
    t0 = time.perf_counter()
    result = dict(mod.run())
    result.setdefault("bench_wall_s", round(time.perf_counter() - t0, 2))
    machine = result.setdefault("machine", info)
    if isinstance(machine, dict):
        machine.setdefault("loadavg_after", [round(v, 2) for v in os.getloadavg()])
    result.setdefault("command", command)
    report = getattr(mod, "report", None)
    text = report(result) if callable(report) else json.dumps(result, indent=1)[:4000]
    return result, text


def main(argv: list[str] | None = None) -> int:
    """Run the selected benchmark modules; return the exit status (1 if any failed)."""
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("names", nargs="*", help="modules to run (default: all bench_* modules)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results file to merge into")
    ap.add_argument("--no-doc", action="store_true", help="do not regenerate the doc tables")
    args = ap.parse_args(argv)
    available = discover()
    wanted = [n if n.startswith("bench_") else f"bench_{n}" for n in args.names] or available
    unknown = [n for n in wanted if n not in available]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; have: {', '.join(available)}")
        return 2
    command = " ".join(["python -m bench", *(sys.argv[1:] if argv is None else argv)])
    failed = False
    for name in wanted:
        print(f"== {name}", flush=True)
        try:
            result, text = run_module(name, command)
        except Exception as exc:  # one broken module must not hide the others' figures
            failed = True
            result, text = {"error": f"{type(exc).__name__}: {exc}"}, traceback.format_exc()
        print(text, flush=True)
        merged = merge_results(args.out, {name: result})
    print(f"wrote {args.out}")
    if not args.no_doc and args.out.resolve() == RESULTS.resolve():
        from bench.report import DOC, write_doc

        write_doc(merged)
        print(f"updated {DOC.relative_to(BENCH_DIR.parent)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
