"""The anchors: other MPC tools solving seaservo's OCP on the same states (issue 17).

The OCP instances are those the planner solves along the reference mission (periodic
policy, every step plans, N = ``mpc.N``): the measured state (the observer's), the
terminal level alpha_f and the parameters (the current's estimate, the steady-state
target, the tightening) of every plan, recorded from this tree's planner. Every solver
then solves every instance in turn (the order rotating from one instance to the next),
each warm started from its own previous solution (seaservo's solvers from theirs shifted
by one step and completed by the target input, as the planner does; do-mpc from its own
previous solution, which is what its ``make_step`` does), and every call is timed (wall
ms), so the ratios to seaservo's solver are measured side by side.

Solvers: ``seaservo`` (FATROP generated to C, ``mpc.codegen``), ``seaservo-casadi``
(CasADi's FATROP), ``do-mpc`` (do-mpc's MPC with IPOPT and MUMPS on the same model, cost,
box, tightened field-of-view rows and terminal constraint; the optional ``bench`` extra
of pyproject.toml: ``pip install -e '.[bench]'``), and acados where its Python interface
is installed. A solver that is not installed is skipped with a line saying so (in the
result under ``skipped``). Per solver: the solve time, its ratio to seaservo's (medians),
how many solves converged, the largest difference of the first control from seaservo's
plan (m/s, rad/s) and the largest violation of seaservo's constraints by its plan.

``python -m bench.bench_anchors [--steps K] [--no-save]``; ``run()`` is what
``python -m bench`` calls.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import logging
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import msgspec
import numpy as np
import numpy.typing as npt

from bench.util import RESULTS, load1, machine_info, merge_results, stats
from common.config import Config, default_config
from common.constraints import FovGeometry, state_constraints
from common.model import nominal_step
from services.planner.core import Planner, rollout_with
from services.planner.ocp import OcpParams, OcpSolution, OcpSolver
from services.simplant.plant import Plant

FloatArray = npt.NDArray[np.float64]

#: The do-mpc version the anchor was measured with (the ``bench`` extra pins it).
DO_MPC_VERSION = "5.1.2"


@dataclass(frozen=True)
class Instance:
    """One OCP the planner solved: from ``x0`` (G, m/rad) with terminal level ``alpha_f``
    and ``params``, and the plan the planner's solver found (``states``, ``controls``)."""

    k: int
    x0: FloatArray
    alpha_f: float
    params: OcpParams
    states: FloatArray
    controls: FloatArray


def reference_instances(cfg: Config, steps: int | None = None) -> list[Instance]:
    """Return the OCPs this tree's planner solves along the reference mission (periodic
    policy), the first ``steps`` of them (default: the whole mission)."""
    planner = Planner(cfg, policy="periodic")
    plant = Plant(cfg)
    out: list[Instance] = []
    solve = planner.ocp.solve
    k_now = [0]

    def recording(
        x0: npt.ArrayLike,
        alpha_f: float,
        guess_states: npt.ArrayLike,
        guess_controls: npt.ArrayLike,
        params: OcpParams | None = None,
    ) -> OcpSolution:
        sol = solve(x0, alpha_f, guess_states, guess_controls, params)
        pr = params or planner.ocp.default_params
        x = np.asarray(x0, dtype=float).copy()
        out.append(Instance(k_now[0], x, float(alpha_f), pr, sol.states, sol.controls))
        return sol

    planner.ocp.solve = recording  # type: ignore[method-assign]
    n = steps or round(cfg.scenario.duration_s / cfg.scenario.dt)
    logging.disable(logging.WARNING)
    try:
        for k in range(n):
            k_now[0] = k
            plan = planner.plan(plant.state, k)
            plant.step(plan.controls[0])
    finally:
        logging.disable(logging.NOTSET)
    return out


class SeaservoAnchor:
    """seaservo's own OCP solver, warm started from its previous solution shifted by one
    step and completed by the target input (what the planner's candidate does)."""

    def __init__(self, cfg: Config, codegen: bool) -> None:
        self.ocp = OcpSolver(cfg, codegen=codegen)
        self.codegen = self.ocp.codegen
        self.prev: OcpSolution | None = None

    def solve(self, inst: Instance) -> tuple[bool, FloatArray, FloatArray]:
        """Return (converged, states (N+1, 4), controls (N, 3)) of ``inst``."""
        pr = inst.params
        controls = np.tile(pr.V_s, (self.ocp.N, 1))
        if self.prev is not None:
            controls[:-1] = self.prev.controls[1:]
        states = rollout_with(inst.x0, controls, pr.c, self.ocp.dt)
        sol = self.ocp.solve(inst.x0, inst.alpha_f, states, controls, pr)
        self.prev = sol
        return sol.ok, sol.states, sol.controls


class DoMpcAnchor:
    """do-mpc's MPC (IPOPT, MUMPS) on seaservo's OCP: the discrete model (3) plus the
    current's displacement, the stage cost (10a) against the steady-state target, the
    terminal cost P_f, the box (9), the tightened field-of-view rows of stages 1..N
    (written on x_{k+1} = f(x_k, u_k) + c at stage k, so that the measured x_0 is not
    constrained, as in seaservo's OCP) and the terminal set (10d) at stage N. The
    current, the target and alpha_f are do-mpc parameters, the tightening is
    time-varying."""

    def __init__(self, cfg: Config, N: int, P_f: FloatArray) -> None:
        import do_mpc

        dt = cfg.scenario.dt
        geo = FovGeometry.from_config(cfg)
        x_d = np.asarray(cfg.scenario.x_d, dtype=float)
        Q = np.asarray(cfg.cost.Q, dtype=float)
        R = np.asarray(cfg.cost.R, dtype=float)
        P = np.asarray(cfg.cost.P, dtype=float)
        box = np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar])
        self.N = N
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", shape=(4, 1))
        u = model.set_variable("_u", "u", shape=(3, 1))
        c = model.set_variable("_p", "c", shape=(3, 1))
        psi_s = model.set_variable("_p", "psi_s")
        V_s = model.set_variable("_p", "V_s", shape=(3, 1))
        alpha_f = model.set_variable("_p", "alpha_f")
        rho = model.set_variable("_tvp", "rho")
        dpsi = model.set_variable("_tvp", "dpsi")
        terminal = model.set_variable("_tvp", "terminal")  # 1 at stage N - 1, else 0
        x_next = ca.vertcat(*nominal_step([x[i] for i in range(4)], u, dt, ca)) + ca.vertcat(c, 0.0)
        model.set_rhs("x", x_next)
        model.setup()
        # the expressions below on the model's own symbols (setup rebuilds them)
        x, u = model.x["x"], model.u["u"]
        c, psi_s, V_s, alpha_f = (model.p[n] for n in ("c", "psi_s", "V_s", "alpha_f"))
        rho, dpsi, terminal = (model.tvp[n] for n in ("rho", "dpsi", "terminal"))
        x_next = ca.vertcat(*nominal_step([x[i] for i in range(4)], u, dt, ca)) + ca.vertcat(c, 0.0)
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = N
        mpc.settings.t_step = dt
        mpc.settings.n_robust = 0
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": cfg.mpc.max_iter,
            "ipopt.tol": 1e-6,
        }
        xs = ca.vertcat(ca.DM(x_d[:3]), psi_s)
        e = x - xs
        dU = u - V_s
        lterm = ca.mtimes([e.T, ca.diag(ca.DM(Q)), e]) + ca.mtimes([dU.T, ca.diag(ca.DM(R)), dU])
        mterm = ca.mtimes([e.T, ca.DM(P_f), e])
        mpc.set_objective(mterm=mterm, lterm=lterm)
        mpc.set_rterm(u=0.0)
        mpc.bounds["lower", "_u", "u"] = -box
        mpc.bounds["upper", "_u", "u"] = box
        rows = state_constraints([x_next[i] for i in range(4)], geo, rho, ca, dpsi)
        for i, g in enumerate(rows):
            mpc.set_nl_cons(f"fov_{i}", -g, ub=0.0)
        e_n = x_next - xs
        mpc.set_nl_cons(
            "terminal", terminal * (ca.mtimes([e_n.T, ca.diag(ca.DM(P)), e_n]) - alpha_f), ub=0.0
        )
        self._tvp = mpc.get_tvp_template()
        self._p = mpc.get_p_template(1)
        self._inst: Instance | None = None
        mpc.set_tvp_fun(self._tvp_fun)
        mpc.set_p_fun(self._p_fun)
        mpc.setup()
        self.mpc = mpc
        self._started = False

    def _tvp_fun(self, t_now: float) -> Any:
        inst = self._inst
        if inst is not None:
            for k in range(self.N + 1):
                j = min(k, self.N - 1)  # stage k constrains x_{k+1}: X_{k+1}'s tightening
                self._tvp["_tvp", k, "rho"] = float(inst.params.rho[j])
                self._tvp["_tvp", k, "dpsi"] = float(inst.params.dpsi[j])
                self._tvp["_tvp", k, "terminal"] = 1.0 if k == self.N - 1 else 0.0
        return self._tvp

    def _p_fun(self, t_now: float) -> Any:
        inst = self._inst
        if inst is not None:
            pr = inst.params
            self._p["_p", 0, "c"] = pr.c
            self._p["_p", 0, "psi_s"] = pr.psi_s
            self._p["_p", 0, "V_s"] = pr.V_s
            self._p["_p", 0, "alpha_f"] = inst.alpha_f
        return self._p

    def solve(self, inst: Instance) -> tuple[bool, FloatArray, FloatArray]:
        """Return (converged, states (N+1, 4), controls (N, 3)) of ``inst``."""
        self._inst = inst
        self.mpc.x0 = inst.x0
        if not self._started:  # the first guess: the initial state held, zero inputs
            self.mpc.set_initial_guess()
            self._started = True
        with contextlib.redirect_stdout(io.StringIO()):  # IPOPT's banner, do-mpc's prints
            self.mpc.make_step(inst.x0.reshape(4, 1))
        opt = self.mpc.opt_x_num
        states = np.array([np.asarray(opt["_x", k, 0, -1]).ravel() for k in range(self.N + 1)])
        controls = np.array([np.asarray(opt["_u", k, 0]).ravel() for k in range(self.N)])
        return bool(self.mpc.solver_stats["success"]), states, controls


def _acados_available() -> bool:
    return importlib.util.find_spec("acados_template") is not None


def run(steps: int | None = None) -> dict[str, Any]:
    """Return the anchors' figures on the reference mission's OCPs (see module docstring).

    Keys: ``solvers`` (per solver: ``solve_ms``, ``ratio`` of its median to seaservo's,
    ``converged``, ``max_du0``, ``max_violation``, ``version``), ``skipped`` (solver ->
    why), ``instances``, ``N``, ``load1``, ``machine``.
    """
    info = machine_info()
    cfg = default_config()
    cfg = msgspec.structs.replace(cfg, mpc=msgspec.structs.replace(cfg.mpc, time_budget_ms=1e9))
    load = [load1()]
    instances = reference_instances(cfg, steps)
    ours = SeaservoAnchor(cfg, codegen=True)
    solvers: dict[str, Callable[[Instance], tuple[bool, FloatArray, FloatArray]]] = {
        "seaservo": ours.solve,
        "seaservo-casadi": SeaservoAnchor(cfg, codegen=False).solve,
    }
    casadi_version = str(ca.CasadiMeta.version())
    versions = {"seaservo": f"FATROP generated to C, casadi {casadi_version}",
                "seaservo-casadi": f"casadi {casadi_version}"}  # fmt: skip
    skipped: dict[str, str] = {}
    if importlib.util.find_spec("do_mpc") is None:
        skipped["do-mpc"] = "not installed (pip install -e '.[bench]')"
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its optional features (ONNX, OPC UA, torch)
            import do_mpc
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # CasADi's numpy-mode notice
            solvers["do-mpc"] = DoMpcAnchor(cfg, ours.ocp.N, ours.ocp.P_terminal).solve
        versions["do-mpc"] = str(getattr(do_mpc, "__version__", DO_MPC_VERSION))
    if not _acados_available():
        skipped["acados"] = "not installed (acados_template not importable)"
    else:
        skipped["acados"] = "installed, but this bench has no acados formulation of the OCP yet"
    for name, why in skipped.items():
        print(f"bench_anchors: {name} skipped: {why}", file=sys.stderr, flush=True)
    names = list(solvers)
    times: dict[str, list[float]] = {n: [] for n in names}
    converged = dict.fromkeys(names, 0)
    du = dict.fromkeys(names, 0.0)
    viol = dict.fromkeys(names, 0.0)
    ocp = ours.ocp
    t0 = time.perf_counter()
    for i, inst in enumerate(instances):
        shift = i % len(names)
        results = {}
        for name in names[shift:] + names[:shift]:
            tw = time.perf_counter()
            results[name] = solvers[name](inst)
            times[name].append((time.perf_counter() - tw) * 1e3)
        ref_u0 = results["seaservo"][2][0]
        for name, (ok, states, controls) in results.items():
            converged[name] += int(ok)
            du[name] = max(du[name], float(np.max(np.abs(controls[0] - ref_u0))))
            v = ocp.max_violation(states, controls, inst.x0, inst.alpha_f, inst.params)
            viol[name] = max(viol[name], v)
    load.append(load1())
    info["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    med = float(np.median(times["seaservo"]))
    out = {
        name: {
            "solve_ms": stats(times[name]),
            "ratio": round(float(np.median(times[name])) / med, 3),
            "converged": converged[name],
            "max_du0": du[name],
            "max_violation": viol[name],
            "version": versions[name],
        }
        for name in names
    }
    return {
        "solvers": out,
        "order": names,
        "skipped": skipped,
        "instances": len(instances),
        "N": ocp.N,
        "load1": load,
        "wall_s": round(time.perf_counter() - t0, 1),
        "machine": info,
    }


def report(result: dict[str, Any]) -> str:
    """Return the figures of :func:`run` as plain text (ms)."""
    lines = [
        f"anchors: {result['instances']} OCPs of the reference mission, N = {result['N']}, "
        f"interleaved; load {result['load1']}",
        f"{'solver':16s} {'median':>7s} {'p95':>7s} {'ratio':>6s} {'conv':>5s} "
        f"{'max du0':>8s} {'max viol':>8s}",
    ]
    for name in result["order"]:
        v = result["solvers"][name]
        lines.append(
            f"{name:16s} {v['solve_ms']['median']:7.2f} {v['solve_ms']['p95']:7.2f} "
            f"{v['ratio']:6.2f} {v['converged']:5d} {v['max_du0']:8.1e} {v['max_violation']:8.1e}"
        )
    for name, why in result.get("skipped", {}).items():
        lines.append(f"{name}: skipped, {why}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the anchors from the command line, print them and save them."""
    ap = argparse.ArgumentParser(prog="python -m bench.bench_anchors", description=__doc__)
    ap.add_argument("--steps", type=int, default=None, help="the mission's first K plans")
    ap.add_argument("--no-save", action="store_true", help="do not write bench/results.json")
    args = ap.parse_args(argv)
    result = run(args.steps)
    result["command"] = "python -m bench.bench_anchors " + " ".join(argv or sys.argv[1:])
    print(report(result))
    if not args.no_save:
        merge_results(RESULTS, {"bench_anchors": result})
        print(f"saved under bench_anchors in {RESULTS.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
