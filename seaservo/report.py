"""Mission reports: summary.json, trajectory.csv and the figures of the paper (Fig. 5-7).

Owns: turning a :class:`seaservo.loop.mission.MissionResult` into the documented summary fields,
writing the run directory, and the comparison of several runs.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config
from common.constraints import FovGeometry, input_violation, state_violation
from common.model import constants_from_config, ultimate_level
from seaservo.loop.mission import MissionResult
from services.planner.feasibility import station_keeping

__all__ = ["build_summary", "print_table", "write_comparison", "write_run"]

STATE_LABELS = ("chi [m]", "y [m]", "z [m]", "psi [rad]")
INPUT_LABELS = ("u [m/s]", "w [m/s]", "r [rad/s]")


def _stats_ms(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"median": 0.0, "p95": 0.0, "max": 0.0}
    arr = np.asarray(values, dtype=float)
    return {
        "median": float(np.median(arr)),
        "p95": float(np.percentile(arr, 95)),
        "max": float(np.max(arr)),
    }


def params_of(cfg: Config) -> dict[str, Any]:
    """Return the parameter values a run used (the ``params`` field of summary.json)."""
    c = constants_from_config(cfg)
    return {
        "dt": cfg.scenario.dt,
        "N": cfg.mpc.N,
        "sigma": cfg.trigger.sigma,
        "a": cfg.a,
        "b": cfg.b,
        "y_T": cfg.target.y_T,
        "z_T": cfg.target.z_T,
        "R_max": cfg.target.R_max,
        "u_bar": cfg.limits.u_bar,
        "w_bar": cfg.limits.w_bar,
        "r_bar": cfg.limits.r_bar,
        "w_bar_total": c.w_bar_total,
        "L_f": c.L_f,
        "L_F": c.L_F,
        "L_E": c.L_E,
        "L_f_tight": c.L_f_tight,
        "constants": c.kind,
        "ultimate_level": cfg.trigger.ultimate_level,
        "J_ub": ultimate_level(cfg),
        "current_mean": cfg.disturbance.current_mean,
        "current_bar": cfg.disturbance.current_bar,
        "sway_bar": cfg.disturbance.sway_bar,
        "x_in": list(cfg.scenario.x_in),
        "x_d": list(cfg.scenario.x_d),
    }


def errors_of(result: MissionResult) -> np.ndarray:
    """Return ||x_k - x_d|| (m, rad mixed as in the paper), k = 0..steps."""
    xd = np.asarray(result.cfg.scenario.x_d, dtype=float)
    return np.linalg.norm(result.states - xd, axis=1)


def position_errors_of(result: MissionResult) -> np.ndarray:
    """Return the position error ||(chi, y, z)_k - x_d|| (m), k = 0..steps."""
    xd = np.asarray(result.cfg.scenario.x_d, dtype=float)
    return np.linalg.norm(result.states[:, :3] - xd[:3], axis=1)


def certificates_of(plans: Sequence[Any], sigma: float) -> dict[str, Any]:
    """Return the ``certificates`` of summary.json from the Plan messages: how many triggers
    a condition certified (decrease, ultimate, partial) and how many none did, per
    condition, and for "partial" (sigma missed) the certified fraction I(d) / L_Q(d)
    (docs/math.md section 8); ``held_promise``: how many triggers were certified with the
    next observer update held below its own gains, and the smallest such promise;
    plans made before the certificate existed count as "none"."""
    by = {c: 0 for c in ("decrease", "ultimate", "partial", "none")}
    fractions: list[float] = []
    promises: list[float] = []
    for p in plans:
        cond = getattr(p, "certificate", "") or "none"
        by[cond] = by.get(cond, 0) + 1
        if cond == "partial":
            fractions.append(float(p.certificate_fraction))
        promise = float(getattr(p, "certificate_promise", 1.0))
        if cond != "none" and promise < 1.0:
            promises.append(promise)
    out: dict[str, Any] = {
        "certified": len(plans) - by["none"],
        "uncertified": by["none"],
        "by_condition": by,
        "sigma": sigma,
        "held_promise": {
            "triggers": len(promises),
            "smallest": min(promises) if promises else 1.0,
        },
    }
    if fractions:
        out["partial_fraction"] = {"median": float(np.median(fractions)),
                                   "max": float(np.max(fractions))}  # fmt: skip
    return out


def current_estimate_of(result: MissionResult) -> dict[str, Any] | None:
    """Return the ``current_estimate`` of summary.json: the planner's last estimate of the
    current's velocity in G (m/s), the true one during the last step and the norm of their
    difference (m/s); None without an estimate in the plans."""
    last = next((p for p in reversed(result.plans) if getattr(p, "current", None)), None)
    if last is None:
        return None
    final = [float(v) for v in last.current]
    out: dict[str, Any] = {"final": final}
    if result.currents is not None and len(result.currents):
        truth = [float(v) for v in result.currents[-1]]
        out["truth"] = truth
        out["error"] = float(np.linalg.norm(np.asarray(final) - np.asarray(truth)))
    return out


def time_to_reach(result: MissionResult, radius: float) -> float | None:
    """Return the first time (s) after which the error stays below ``radius``, or None."""
    err = errors_of(result)
    outside = np.nonzero(err >= radius)[0]
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    return None if last >= len(err) - 1 else float(result.t[last + 1])


def build_summary(result: MissionResult) -> dict[str, Any]:
    """Return the summary.json content of a run (fields documented in docs/outputs.md).

    Position and heading errors are kept apart (``settled_position_error`` m,
    ``settled_yaw_error`` rad; ``settled_error`` mixes them as the paper's norm does);
    ``converged`` compares the position error with ``scenario.tolerance_m``;
    ``certificates`` counts the triggers by the condition that certified them and
    ``current_estimate`` compares the planner's last estimate with the truth.
    """

    cfg = result.cfg
    geo = FovGeometry.from_config(cfg)
    err = errors_of(result)
    settle_n = max(1, round(5.0 / cfg.scenario.dt))
    bounds = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    statuses = [p.status for p in result.plans]
    settled = float(np.mean(err[-settle_n:]))
    settled_pos = float(np.mean(position_errors_of(result)[-settle_n:]))
    yaw = np.abs(np.angle(np.exp(1j * (result.states[:, 3] - cfg.scenario.x_d[3]))))
    summary: dict[str, Any] = {
        "policy": result.policy,
        "steps": result.steps,
        "solves": len(result.plans),
        "fallbacks": sum(s in ("fallback", "hold") for s in statuses),
        "candidates_kept": sum(s == "suboptimal" for s in statuses),
        "final_error": float(err[-1]),
        "settled_error": settled,
        "settled_position_error": settled_pos,
        "settled_yaw_error": float(np.mean(yaw[-settle_n:])),
        "converged": bool(settled_pos <= cfg.scenario.tolerance_m),
        "certificates": certificates_of(result.plans, cfg.trigger.sigma),
        "current_estimate": current_estimate_of(result),
        "observer": dict(result.observer),
        "time_to_5cm_s": time_to_reach(result, 0.05),
        "max_state_violation": state_violation(result.states, geo),
        "max_input_violation": input_violation(result.controls, bounds),
        "solve_ms": _stats_ms([p.solve_ms for p in result.plans]),
        "triggers": [p.k_start for p in result.plans],
        "open_loop_steps": [p.d_i for p in result.plans],
        "failed_measurements": len(result.failed_measurements),
        "vision_frames": result.frames,
        "wall_s": result.wall_s,
        "station_keeping": station_keeping(cfg).as_dict(),
        "params": params_of(cfg),
    }
    if result.measured and result.frames:
        idx = np.array([k for k, _ in result.measured])
        est = np.array([s for _, s in result.measured])
        truth = result.states[idx]
        pos = np.linalg.norm(est[:, :3] - truth[:, :3], axis=1)
        yaw = np.abs(np.angle(np.exp(1j * (est[:, 3] - truth[:, 3]))))
        summary["estimate_error"] = {
            "median": float(np.median(pos)),
            "p95": float(np.percentile(pos, 95)),
            "yaw_median": float(np.median(yaw)),
            "yaw_p95": float(np.percentile(yaw, 95)),
        }
    return summary


def write_trajectory_csv(result: MissionResult, path: Path) -> None:
    """Write one row per step: k, t, true state (before the step), applied control, trigger."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["k", "t", "chi", "y", "z", "psi", "u", "w", "r", "triggered"])
        for k in range(result.steps):
            x, V = result.states[k], result.controls[k]
            row = [k, f"{result.t[k]:.4f}", *(f"{v:.6f}" for v in (*x, *V))]
            w.writerow([*row, int(result.triggered[k])])


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_states(results: Sequence[MissionResult], path: Path) -> None:
    """Fig. 5 analogue: chi, y, z, psi against time with x_d, one line per run."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for res in results:
        for i, ax in enumerate(axes):
            ax.plot(res.t, res.states[:, i], label=res.policy, lw=1.2)
    xd = results[0].cfg.scenario.x_d
    for i, ax in enumerate(axes):
        ax.axhline(xd[i], color="k", ls="--", lw=0.8, label="x_d" if i == 0 else None)
        ax.set_ylabel(STATE_LABELS[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("State of the vehicle wrt the target frame G (cf. paper Fig. 5)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_triggers(results: Sequence[MissionResult], path: Path) -> None:
    """Fig. 6 analogue: 1 where the NMPC was triggered (measure + solve), 0 open loop."""
    plt = _plt()
    fig, axes = plt.subplots(len(results), 1, figsize=(8, 1.8 * len(results) + 0.8), squeeze=False)
    for ax, res in zip(axes[:, 0], results, strict=True):
        ax.vlines(res.t[:-1][res.triggered == 1], 0, 1, lw=0.8)
        ax.set_ylim(-0.05, 1.1)
        ax.set_yticks([0, 1])
        ax.set_title(
            f"{res.policy}: {int(res.triggered.sum())} triggers / {res.steps} steps", fontsize=9
        )
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_inputs(results: Sequence[MissionResult], path: Path) -> None:
    """Fig. 7 analogue: u, w, r against time with the bounds of (9)."""
    plt = _plt()
    cfg = results[0].cfg
    bounds = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for res in results:
        for i, ax in enumerate(axes):
            ax.step(res.t[:-1], res.controls[:, i], where="post", label=res.policy, lw=1.0)
    for i, ax in enumerate(axes):
        for s in (-1, 1):
            ax.axhline(s * bounds[i], color="r", ls=":", lw=0.8)
        ax.set_ylabel(INPUT_LABELS[i])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Control inputs and their bounds (cf. paper Fig. 7)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def write_run(
    result: MissionResult, out: Path, summary: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write summary.json, trajectory.csv, states.png, triggers.png, inputs.png into ``out``.

    Returns the summary.
    """
    out.mkdir(parents=True, exist_ok=True)
    summary = summary or build_summary(result)
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    write_trajectory_csv(result, out / "trajectory.csv")
    plot_states([result], out / "states.png")
    plot_triggers([result], out / "triggers.png")
    plot_inputs([result], out / "inputs.png")
    return summary


def write_comparison(results: Sequence[MissionResult], out: Path) -> list[dict[str, Any]]:
    """Write comparison.json (a list of summaries) and comparison.png; return the list."""
    out.mkdir(parents=True, exist_ok=True)
    summaries = [build_summary(r) for r in results]
    (out / "comparison.json").write_text(json.dumps(_jsonable(summaries), indent=2))
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for res in results:
        err = errors_of(res)
        axes[0].plot(res.t, err, label=res.policy)
        axes[1].step(res.t[:-1], np.cumsum(res.triggered), where="post", label=res.policy)
        axes[2].step(res.t[:-1], res.controls[:, 0], where="post", label=res.policy, lw=0.9)
    axes[0].set_ylabel("||x - x_d||")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("solves (cumulative)")
    axes[2].set_ylabel("u [m/s]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("periodic vs paper (19) vs self-triggered, same scenario and seed")
    fig.tight_layout()
    fig.savefig(out / "comparison.png", dpi=110)
    plt.close(fig)
    return summaries


def print_table(summaries: Sequence[dict[str, Any]]) -> None:
    """Print one line per run: policy, solves, errors (settled: the paper's norm, and the
    position's), certified triggers, violations, solve times."""

    head = (
        f"{'policy':<14}{'steps':>6}{'solves':>7}{'fallbk':>7}{'final[m]':>10}"
        f"{'settled[m]':>11}{'pos[m]':>8}{'certif':>8}{'viol_x':>8}{'viol_u':>8}"
        f"{'ms med':>8}{'ms p95':>8}"
    )
    print(head)
    print("-" * len(head))
    for s in summaries:
        print(
            f"{s['policy']:<14}{s['steps']:>6}{s['solves']:>7}{s['fallbacks']:>7}"
            f"{s['final_error']:>10.4f}{s['settled_error']:>11.4f}"
            f"{s['settled_position_error']:>8.4f}{s['certificates']['certified']:>8d}"
            f"{s['max_state_violation']:>8.3g}{s['max_input_violation']:>8.3g}"
            f"{s['solve_ms']['median']:>8.2f}{s['solve_ms']['p95']:>8.2f}"
        )
