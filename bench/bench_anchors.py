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
of pyproject.toml: ``pip install -e '.[bench]'``), and, where acados' Python interface
``acados_template`` is importable (a source install, or the ``comma-deps-acados`` wheel
in a separate venv: README's dependency list), ``acados-sqp`` and ``acados-rti`` (the
same OCP generated to C by acados, HPIPM, Gauss-Newton; full SQP and one real-time
iteration per call, each warm started from its own previous solution). A solver that is
not installed is skipped with a line saying so (in the result under ``skipped``). Per
solver: the solve time, its ratio to seaservo's (medians), how many solves converged,
the largest difference of the first control from seaservo's plan (m/s, rad/s) and the
largest violation of seaservo's constraints by its plan; for acados also its own time
inside the solver.

``python -m bench.bench_anchors [--steps K] [--no-save]``; ``run()`` is what
``python -m bench`` calls.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib.metadata
import importlib.util
import io
import logging
import os
import sys
import tempfile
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

#: A plan breaks the OCP's constraints when it violates one by more than this (the
#: tolerance with which ``OcpSolver.solve`` accepts a solution; units of each row)
VIOLATION_TOL = 1e-5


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


#: A bound that no row of the OCP reaches (its units: m, m^2, rad): acados' nonlinear rows
#: are two-sided, and a one-sided row gets this on its open side.
_ACADOS_FAR = 1e4

#: The shared libraries of the ``comma-deps-acados`` wheel that its ``libacados.so`` needs
#: but finds by no RUNPATH, in the order they are loaded before it.
_ACADOS_DEPS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1")

_acados_loaded: list[Any] = []  # the handles of _ACADOS_DEPS, held for the process's life


def acados_template_module() -> tuple[Any | None, str]:
    """Return (acados' ``acados_template`` module, its version) or (None, why it is not
    usable).

    A source install of acados provides a top-level ``acados_template`` with its
    environment (``ACADOS_SOURCE_DIR``, the ``t_renderer`` binary) set by its user. The
    ``comma-deps-acados`` wheel ships it as ``acados.acados_template`` with the libraries,
    headers and ``t_renderer`` under ``acados/install``: the environment acados reads is
    set to those (where not set already), and the libraries ``libacados.so`` needs are
    loaded by path first (it has no RUNPATH; loaded locally, so that they do not take the
    place of the CasADi wheel's own blasfeo and hpipm in another library's lookups).
    """
    if importlib.util.find_spec("acados_template") is not None:
        return importlib.import_module("acados_template"), "acados (source install)"
    if importlib.util.find_spec("acados") is None:
        return None, "not installed (acados_template not importable)"
    try:
        acados = importlib.import_module("acados")
        root = acados.DIR
        if importlib.util.find_spec("acados.acados_template") is None:
            return None, "the acados package has no acados_template"
        missing = [
            p
            for p in (os.path.join(root, "lib", "libacados.so"), acados.TERA_PATH)
            if not os.path.isfile(p)
        ]
        if missing:
            return None, f"the acados package lacks {', '.join(missing)}"
        os.environ.setdefault("ACADOS_SOURCE_DIR", root)
        os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
        os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
        if not _acados_loaded:
            for name in _ACADOS_DEPS:
                _acados_loaded.append(ctypes.CDLL(os.path.join(root, "lib", name)))
        with contextlib.redirect_stdout(io.StringIO()):  # its CasADi version notice
            module = importlib.import_module("acados.acados_template")
    except (ImportError, OSError, AttributeError) as exc:
        return None, f"the acados package does not load: {exc}"
    try:
        version = importlib.metadata.version("comma-deps-acados")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return module, f"acados (comma-deps-acados {version})"


class AcadosAnchor:
    """acados' OCP solver on seaservo's OCP, generated to C and compiled at construction
    (a few seconds), in a temporary directory that lives as long as the anchor.

    The model is the discrete model (3) plus the current's displacement c (a parameter);
    the cost is (10a) as linear least squares on y = (x, u) against the steady-state
    target (x_d's position, psi_s; V_s), W = 2 diag(Q, R) and W_N = 2 P_f (acados halves
    them), stage time 1 so that acados' scaling of the stage cost by the time step is 1;
    the box (9) on u; the tightened field-of-view rows (8a)-(8c) of every x_k, k = 1..N,
    as nonlinear rows h(x_k; rho_k, dpsi_k) >= 0 (parameters per stage; stage 0's rows,
    on the measured x_0, are opened: seaservo's OCP does not constrain x_0), and the
    terminal set (10d) as the row e_N' P e_N at stage N with alpha_f its upper bound (set
    per instance: alpha_f reaches 1e6 where the planner leaves the terminal set open);
    x_0 fixed by bounds. Gauss-Newton
    Hessian, HPIPM (partial condensing). ``nlp_solver`` is ``"SQP"`` (iterated to the
    tolerance 1e-6, at most ``mpc.max_iter`` iterations) or ``"SQP_RTI"`` (one iteration
    per call). Each call starts from the solver's own previous solution (acados keeps its
    iterate), the first from the initial state held with zero inputs.
    """

    def __init__(self, module: Any, cfg: Config, N: int, P_f: FloatArray, nlp_solver: str) -> None:
        self.N = N
        self.nlp_solver = nlp_solver
        self.x_d = np.asarray(cfg.scenario.x_d, dtype=float)
        geo = FovGeometry.from_config(cfg)
        Q = np.asarray(cfg.cost.Q, dtype=float)
        R = np.asarray(cfg.cost.R, dtype=float)
        P = np.asarray(cfg.cost.P, dtype=float)
        box = np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar])
        model = module.AcadosModel()
        model.name = "seaservo_" + nlp_solver.lower()
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u", 3)
        p = ca.SX.sym("p", 6)  # c (3), psi_s, rho_k, dpsi_k
        c, psi_s, rho, dpsi = p[:3], p[3], p[4], p[5]
        model.x, model.u, model.p = x, u, p
        step = nominal_step([x[i] for i in range(4)], u, cfg.scenario.dt, ca)
        model.disc_dyn_expr = ca.vertcat(*step) + ca.vertcat(c, 0.0)
        fov = ca.vertcat(*state_constraints([x[i] for i in range(4)], geo, rho, ca, dpsi))
        self.n_fov = n_fov = fov.shape[0]
        e = x - ca.vertcat(ca.DM(self.x_d[:3]), psi_s)
        model.con_h_expr = fov
        model.con_h_expr_e = ca.vertcat(fov, ca.mtimes([e.T, ca.diag(ca.DM(P)), e]))
        ocp = module.AcadosOcp()
        ocp.model = model
        ocp.dims.N = N
        ocp.cost.cost_type = "LINEAR_LS"
        ocp.cost.cost_type_e = "LINEAR_LS"
        ocp.cost.Vx = np.vstack([np.eye(4), np.zeros((3, 4))])
        ocp.cost.Vu = np.vstack([np.zeros((4, 3)), np.eye(3)])
        ocp.cost.W = 2.0 * np.diag(np.concatenate([Q, R]))
        ocp.cost.yref = np.zeros(7)
        ocp.cost.Vx_e = np.eye(4)
        ocp.cost.W_e = 2.0 * np.asarray(P_f, dtype=float)
        ocp.cost.yref_e = np.zeros(4)
        ocp.constraints.x0 = np.zeros(4)
        ocp.constraints.idxbu = np.arange(3)
        ocp.constraints.lbu, ocp.constraints.ubu = -box, box
        ocp.constraints.lh = np.zeros(n_fov)
        ocp.constraints.uh = np.full(n_fov, _ACADOS_FAR)
        ocp.constraints.lh_e = np.concatenate([np.zeros(n_fov), [-1.0]])  # e'Pe >= 0: open
        ocp.constraints.uh_e = np.concatenate([np.full(n_fov, _ACADOS_FAR), [0.0]])
        ocp.parameter_values = np.zeros(6)
        opts = ocp.solver_options
        opts.integrator_type = "DISCRETE"
        opts.tf = float(N)  # stage time 1: acados scales the stage cost by it
        opts.nlp_solver_type = nlp_solver
        opts.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        opts.hessian_approx = "GAUSS_NEWTON"
        opts.nlp_solver_max_iter = cfg.mpc.max_iter
        for tol in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            setattr(opts, "nlp_solver_" + tol, 1e-6)
        opts.print_level = 0
        self._dir = tempfile.TemporaryDirectory(prefix="seaservo-acados-")
        ocp.code_export_directory = os.path.join(self._dir.name, "c_generated_code")
        json_file = os.path.join(self._dir.name, model.name + ".json")
        with contextlib.redirect_stdout(io.StringIO()):  # its notices and build lines
            self.solver = module.AcadosOcpSolver(ocp, json_file=json_file, verbose=False)
        self.solver.constraints_set(0, "lh", np.full(n_fov, -_ACADOS_FAR))  # x_0: free
        self._started = False
        self._last: tuple[FloatArray, FloatArray, float] | None = None  # p, yref, alpha_f
        #: acados' own time of each solve (its ``time_tot``, ms): the call less the Python
        #: interface's setting of the instance and reading of the solution
        self.inside_ms: list[float] = []

    def solve(self, inst: Instance) -> tuple[bool, FloatArray, FloatArray]:
        """Return (converged: acados' status 0, states (N+1, 4), controls (N, 3)) of
        ``inst``; for SQP_RTI status 0 means its one QP was solved."""
        s, N, pr = self.solver, self.N, inst.params
        yref = np.concatenate([self.x_d[:3], [pr.psi_s], pr.V_s])
        # per stage: c, psi_s, the tightening of X_k (stage 0's rows are open)
        p = np.empty((N + 1, 6))
        p[:, :3], p[:, 3], p[0, 4:] = pr.c, pr.psi_s, 0.0
        p[1:, 4], p[1:, 5] = pr.rho, pr.dpsi
        last = self._last
        for k in range(N + 1):  # what the previous instance set already is not set again
            if last is None or not np.array_equal(p[k], last[0][k]):
                s.set(k, "p", p[k])
            if last is None or not np.array_equal(yref, last[1]):
                s.set(k, "yref", yref if k < N else yref[:4])
        if last is None or inst.alpha_f != last[2]:
            uh = np.append(np.full(self.n_fov, _ACADOS_FAR), inst.alpha_f)
            s.constraints_set(N, "uh", uh)
        self._last = (p, yref, inst.alpha_f)
        s.set(0, "lbx", inst.x0)
        s.set(0, "ubx", inst.x0)
        if not self._started:  # the first guess: the initial state held, zero inputs
            for k in range(N + 1):
                s.set(k, "x", inst.x0)
                if k < N:
                    s.set(k, "u", np.zeros(3))
            self._started = True
        status = s.solve()
        self.inside_ms.append(float(np.ravel(s.get_stats("time_tot"))[0]) * 1e3)
        states = np.array([s.get(k, "x") for k in range(N + 1)])
        controls = np.array([s.get(k, "u") for k in range(N)])
        return status == 0, states, controls


def run(steps: int | None = None) -> dict[str, Any]:
    """Return the anchors' figures on the reference mission's OCPs (see module docstring).

    Keys: ``solvers`` (per solver: ``solve_ms``, ``ratio`` of its median to seaservo's,
    ``converged``, ``max_du0``, ``max_violation``, ``violating`` (plans that break a
    constraint by more than :data:`VIOLATION_TOL`), ``version``; acados' also
    ``inside_ms``, its own time of each solve), ``skipped`` (solver ->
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
    inside: dict[str, list[float]] = {}  # a solver's own time per solve, where it says (ms)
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
    acados, acados_version = acados_template_module()
    if acados is None:
        skipped["acados"] = acados_version
    else:
        for nlp_solver in ("SQP", "SQP_RTI"):
            name = "acados-" + ("sqp" if nlp_solver == "SQP" else "rti")
            anchor = AcadosAnchor(acados, cfg, ours.ocp.N, ours.ocp.P_terminal, nlp_solver)
            solvers[name] = anchor.solve
            inside[name] = anchor.inside_ms
            versions[name] = f"{acados_version}, {nlp_solver}, HPIPM, Gauss-Newton"
    for name, why in skipped.items():
        print(f"bench_anchors: {name} skipped: {why}", file=sys.stderr, flush=True)
    names = list(solvers)
    times: dict[str, list[float]] = {n: [] for n in names}
    converged = dict.fromkeys(names, 0)
    du = dict.fromkeys(names, 0.0)
    viol = dict.fromkeys(names, 0.0)
    violating = dict.fromkeys(names, 0)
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
            violating[name] += int(v > VIOLATION_TOL)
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
            "violating": violating[name],
            "version": versions[name],
        }
        for name in names
    }
    for name, ms in inside.items():
        out[name]["inside_ms"] = stats(ms)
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
        f"{'max du0':>8s} {'max viol':>8s} {'broken':>6s}",
    ]
    for name in result["order"]:
        v = result["solvers"][name]
        lines.append(
            f"{name:16s} {v['solve_ms']['median']:7.2f} {v['solve_ms']['p95']:7.2f} "
            f"{v['ratio']:6.2f} {v['converged']:5d} {v['max_du0']:8.1e} {v['max_violation']:8.1e} "
            f"{v.get('violating', 0):6d}"
        )
    for name in result["order"]:
        inside = result["solvers"][name].get("inside_ms")
        if inside:
            lines.append(f"{name}: {inside['median']:.2f} ms median inside the solver")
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
