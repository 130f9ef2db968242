"""Why a trigger of the approach needs a held promise: the increase bound I(1) taken apart.

The missions run with the next observer update at its own gains only
(``trigger.promise_scales = []``). For every trigger whose certificate is then "none"
(docs/math.md 8.4: no d whose bound ``J - L_Q(d) + I(d)`` shows a decrease), the same plan
is certified again with one part of the error bound removed at a time, and the ratio
``I(1) / L_Q(1)`` (the increase bound over the first stage cost; >= 1: no decrease) is
recorded for each:

- ``as flown``: the certificate the planner computed;
- ``no measurement error``: ``eta = 0`` (the next update then trusts the measurement
  fully: its gain, and the candidate's shift, grow);
- ``no current jump``: the current estimate may not move at the next update
  (``max_jump = 0``);
- ``no sway`` / ``no thrust lag``: those bounds at 0;
- ``exact observer``: the observer's prediction bound ``B(j)`` and ``eta`` at 0 (the state
  and the current known exactly);
- ``no terminal cost``: ``P_f = 0`` (the share of the terminal stage in I);
- ``every bound at 0``: exact observer, no jump, sway, lag or drift;
- ``feedback in ...``: the bound of a candidate with feedback that is not built: the
  shift of its start decaying along the horizon with a 1 s time constant in those axes
  (``certify``'s ``shift_decay_s``) instead of persisting as the open-loop candidate's;
- ``held promise (the default)``: the default ``trigger.promise_scales``: the ratio at
  the promise the certificate settled on, and the conditions it reached.

The missions are the one-process loop through vision (``VisionMeasurer``), the default
config with ``trigger.promise_scales = []``, seeds 1-3, 20 s. The planner's own
``certify`` is wrapped for the run (the wrapper returns the planner's certificate
unchanged: the missions are those of ``seaservo sim --vision`` with that setting).
``python -m bench.bench_certificate [--seeds 3]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections import Counter
from typing import Any

import numpy as np

from bench.util import finish, load1, machine_info

#: The ablations: name -> what is replaced in the call to ``certify``.
ABLATIONS = (
    "no measurement error",
    "no current jump",
    "no sway",
    "no thrust lag",
    "exact observer",
    "no terminal cost",
    "every bound at 0",
    "feedback in chi, z (tau 1 s)",
    "feedback in y (tau 1 s)",
    "feedback in chi, y, z (tau 1 s)",
    "held promise (the default)",
)


def _ablated(name: str, args: dict[str, Any]) -> dict[str, Any]:
    """Return the arguments of ``certify`` with the ablation ``name`` applied."""
    s = args["s"]
    zero_base = np.zeros((args["d_max"] + 3, 4))
    if name == "no measurement error":
        return {**args, "eta": np.zeros(4)}
    if name == "no current jump":
        return {**args, "s": dataclasses.replace(s, max_jump=0.0)}
    if name == "no sway":
        return {**args, "s": dataclasses.replace(s, sway=0.0)}
    if name == "no thrust lag":
        return {**args, "s": dataclasses.replace(s, tau=0.0)}
    if name == "exact observer":
        return {**args, "eta": np.zeros(4), "base": zero_base}
    if name == "no terminal cost":
        return {**args, "s": dataclasses.replace(s, P_f=np.zeros((4, 4)))}
    inf = math.inf
    if name == "feedback in chi, z (tau 1 s)":
        return {**args, "shift_decay_s": (1.0, inf, 1.0)}
    if name == "feedback in y (tau 1 s)":
        return {**args, "shift_decay_s": (inf, 1.0, inf)}
    if name == "feedback in chi, y, z (tau 1 s)":
        return {**args, "shift_decay_s": (1.0, 1.0, 1.0)}
    if name == "held promise (the default)":
        from common.config import default_config

        scales = tuple(default_config().trigger.promise_scales)
        return {**args, "s": dataclasses.replace(s, promise_scales=scales)}
    every = dataclasses.replace(s, sway=0.0, tau=0.0, drift=0.0, max_jump=0.0)
    return {**args, "eta": np.zeros(4), "base": zero_base, "s": every}


def run(seeds: int = 3, duration_s: float = 20.0) -> dict[str, Any]:
    """Return, over the uncertified triggers of ``seeds`` missions, the median I(1)/L_Q(1)
    and the conditions each ablation reaches (see the module docstring)."""
    import services.planner.core as core
    from common.config import default_config
    from seaservo.loop.mission import run_mission
    from seaservo.loop.vision import VisionMeasurer

    info = machine_info()
    load = load1()
    original = core.certify
    rows: list[dict[str, Any]] = []
    conditions: Counter[str] = Counter()

    def wrapped(*a: Any, **kw: Any) -> Any:
        names = ("states", "controls", "J", "c", "psi_s", "V_s", "eta", "observer",
                 "V_prev", "lag0", "d_max", "s", "base")  # fmt: skip
        args = {**dict(zip(names, a, strict=False)), **kw}
        cert = original(**args)
        conditions[cert.condition] += 1
        if cert.condition == "none" and cert.decrease.size and cert.decrease[0] > 0:
            s = args["s"]
            row: dict[str, Any] = {
                "distance_m": float(np.linalg.norm(args["states"][0][:3] - s.x_d[:3])),
                "eta_y_m": float(args["eta"][1]),
                "as flown": (cert.condition, float(cert.increase[0] / cert.decrease[0])),
            }
            for name in ABLATIONS:
                c2 = original(**_ablated(name, args))
                row[name] = (c2.condition, float(c2.increase[0] / c2.decrease[0]))
            rows.append(row)
        return cert

    cfg = default_config(trigger__promise_scales=[])
    core.certify = wrapped
    try:
        for seed in range(1, seeds + 1):
            run_mission(cfg, measurer=VisionMeasurer(cfg, seed=seed), seed=seed,
                        duration_s=duration_s)  # fmt: skip
    finally:
        core.certify = original
    dist = [r["distance_m"] for r in rows]
    summary: dict[str, Any] = {}
    for name in ("as flown", *ABLATIONS):
        ratios = [r[name][1] for r in rows]
        summary[name] = {
            "median_ratio": round(float(np.median(ratios)), 2) if ratios else None,
            "conditions": dict(Counter(r[name][0] for r in rows)),
        }
    return {
        "machine": info,
        "load1_before": load,
        "seeds": seeds,
        "duration_s": duration_s,
        "triggers": dict(conditions),
        "uncertified": len(rows),
        "distance_m": [round(min(dist), 3), round(max(dist), 3)] if dist else [],
        "ablations": summary,
    }


def report(result: dict[str, Any]) -> str:
    """Return the figures as plain text."""
    lines = [
        f"{result['seeds']} missions of {result['duration_s']:g} s through vision: triggers"
        f" {result['triggers']}; {result['uncertified']} uncertified, at"
        f" {result['distance_m']} m from x_d",
        "  I(1) / L_Q(1) over them (median), and the conditions reached:",
    ]
    for name, v in result["ablations"].items():
        lines.append(f"  {name:22s} {v['median_ratio']}  {v['conditions']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print and merge into bench/results.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_certificate", description=__doc__)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    args = ap.parse_args(argv)
    result = run(args.seeds)
    command = " ".join(["python -m bench.bench_certificate", *(argv or sys.argv[1:])])
    return finish(result, "bench_certificate", command, report(result), save=not args.no_save)


if __name__ == "__main__":
    sys.exit(main())
