"""The optimal control problem (10a)-(10d) in CasADi, built once and solved many times.

Owns: the NLP (multiple shooting over the nominal model (3), on the error e = x - x_d),
its solver (IPOPT or FATROP), warm starts and the solve-time budget. It does not decide
what to do when a solve fails: it reports it, and the planner applies the (15) fallback.

Decision variables, stage-wise (x_0, u_0, x_1, u_1, ..., x_N):
- cost (10a):    sum_{j<N} e_j' Q e_j + V_j' R V_j  +  e_N' P e_N
- (10b):         g_i(x_j; rho_j) >= 0 for j = 1..N: the FOV and range constraints (8a)-(8c)
                 tightened by the Lemma 2 bound rho_j (``common.constraints``)
- (10c):         |u_j| <= u_bar, |w_j| <= w_bar, |r_j| <= r_bar (variable bounds)
- (10d):         e_N' P e_N <= alpha_f (a parameter, see ``services.planner.core``)
- x_0 = measured state (an equality, so that FATROP sees the stage structure).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import numpy.typing as npt

from common.config import Config
from common.constraints import FovGeometry, state_constraints
from common.model import constants_from_config, deviation_bounds, nominal_step

__all__ = ["OcpSolution", "OcpSolver"]

FloatArray = npt.NDArray[np.float64]

#: IPOPT return statuses that count as a usable solution.
_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


@dataclass(frozen=True)
class OcpSolution:
    """One solve of the OCP.

    ``controls`` (N, 3): V*(k+j|k), j = 0..N-1 [u, w, r]; ``states`` (N+1, 4): the nominal
    predictions x_hat(k+j|k) in G; ``cost``: J_N* (10a); ``ok``: the solver converged and
    the result satisfies the constraints; ``status``: the solver's status string;
    ``solve_ms``: wall time of the solver call; ``iterations``.
    """

    controls: FloatArray
    states: FloatArray
    cost: float
    ok: bool
    status: str
    solve_ms: float
    iterations: int


class OcpSolver:
    """The OCP of one config, with a solver built once (construction costs ~0.1-1 s)."""

    def __init__(self, cfg: Config, solver: str | None = None, N: int | None = None):
        self.cfg = cfg
        self.N = N or cfg.mpc.N
        self.dt = cfg.scenario.dt
        self.solver_name = solver or cfg.mpc.solver
        self.geo = FovGeometry.from_config(cfg)
        consts = constants_from_config(cfg, "tight")
        #: rho_j of Lemma 2 with the tight L_f: the tightening of X_j, j = 0..N (m).
        self.rho = deviation_bounds(consts.w_bar_total, consts.L_f_tight, self.N)
        self.bounds = np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar])
        self.x_d = np.asarray(cfg.scenario.x_d, dtype=float)
        self._Q = np.asarray(cfg.cost.Q, dtype=float)
        self._R = np.asarray(cfg.cost.R, dtype=float)
        self._P = np.asarray(cfg.cost.P, dtype=float)
        self._build()

    # -- construction -------------------------------------------------------------------
    def _build(self) -> None:
        N, dt = self.N, self.dt
        nx, nu = 4, 3
        p_x0 = ca.SX.sym("x0", nx)
        p_alpha = ca.SX.sym("alpha_f")
        xd = ca.DM(self.x_d)
        Q, R, P = ca.diag(ca.DM(self._Q)), ca.diag(ca.DM(self._R)), ca.diag(ca.DM(self._P))
        X = [ca.SX.sym(f"x{j}", nx) for j in range(N + 1)]
        U = [ca.SX.sym(f"u{j}", nu) for j in range(N)]
        w: list[ca.SX] = []
        lbw: list[float] = []
        ubw: list[float] = []
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        cost = ca.SX(0)
        inf = float("inf")
        for j in range(N + 1):
            w.append(X[j])
            lbw += [-inf] * nx
            ubw += [inf] * nx
            if j == 0:
                g.append(X[0] - p_x0)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
            else:
                cons = state_constraints(
                    [X[j][i] for i in range(nx)], self.geo, float(self.rho[j]), ca
                )
                g.append(ca.vertcat(*cons))
                lbg += [0.0] * len(cons)
                ubg += [inf] * len(cons)
            e = X[j] - xd
            if j < N:
                w.append(U[j])
                lbw += list(-self.bounds)
                ubw += list(self.bounds)
                cost += ca.mtimes([e.T, Q, e]) + ca.mtimes([U[j].T, R, U[j]])
                xn = ca.vertcat(*nominal_step([X[j][i] for i in range(nx)], U[j], dt, ca))
                g.append(X[j + 1] - xn)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
            else:
                terminal = ca.mtimes([e.T, P, e])
                cost += terminal
                g.append(terminal - p_alpha)
                lbg.append(-inf)
                ubg.append(0.0)
        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(p_x0, p_alpha), "f": cost, "g": ca.vertcat(*g)}
        budget_s = self.cfg.mpc.time_budget_ms / 1000.0
        opts: dict[str, Any]
        if self.solver_name == "ipopt":
            opts = {
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "print_time": False,
                "ipopt.max_iter": self.cfg.mpc.max_iter,
                "ipopt.tol": 1e-6,
                "ipopt.acceptable_tol": 1e-4,
                "ipopt.mu_strategy": "adaptive",
                "ipopt.max_wall_time": budget_s,
                "ipopt.linear_solver": "mumps",
            }
        elif self.solver_name == "fatrop":
            opts = {
                "structure_detection": "auto",
                "expand": True,
                "print_time": False,
                "fatrop.print_level": 0,
                "fatrop.max_iter": self.cfg.mpc.max_iter,
                "fatrop.mu_init": 1e-5,
                "fatrop.tol": 1e-6,
            }
        else:
            raise ValueError(f"unknown solver {self.solver_name!r}")
        self._solver = ca.nlpsol("ocp", self.solver_name, nlp, opts)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._ng = len(lbg)
        self._cost_fn = ca.Function("J", [nlp["x"], nlp["p"]], [cost])
        self._g_fn = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])

    # -- packing ---------------------------------------------------------------------
    def pack(self, states: npt.ArrayLike, controls: npt.ArrayLike) -> FloatArray:
        """Return the stage-wise decision vector for ``states`` (N+1, 4), ``controls`` (N, 3)."""
        X = np.asarray(states, dtype=float).reshape(self.N + 1, 4)
        U = np.asarray(controls, dtype=float).reshape(self.N, 3)
        parts = []
        for j in range(self.N):
            parts += [X[j], U[j]]
        parts.append(X[self.N])
        return np.concatenate(parts)

    def unpack(self, wvec: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Return (states (N+1, 4), controls (N, 3)) from a stage-wise decision vector."""
        wv = np.asarray(wvec, dtype=float).ravel()
        stride = 7
        X = np.empty((self.N + 1, 4))
        U = np.empty((self.N, 3))
        for j in range(self.N):
            X[j] = wv[j * stride : j * stride + 4]
            U[j] = wv[j * stride + 4 : j * stride + 7]
        X[self.N] = wv[self.N * stride : self.N * stride + 4]
        return X, U

    # -- evaluation -----------------------------------------------------------------
    def cost_of(self, states: npt.ArrayLike, controls: npt.ArrayLike) -> float:
        """Return J_N (10a) of a trajectory (states (N+1, 4), controls (N, 3))."""
        wv = self.pack(states, controls)
        return float(self._cost_fn(wv, np.zeros(5)))

    def max_violation(
        self, states: npt.ArrayLike, controls: npt.ArrayLike, x0: npt.ArrayLike, alpha_f: float
    ) -> float:
        """Return the largest violation of (10b)-(10d) and the dynamics by a trajectory.

        Units are those of each constraint (m for the FOV edges); 0 when feasible.
        """
        wv = self.pack(states, controls)
        p = np.concatenate([np.asarray(x0, dtype=float), [alpha_f]])
        gv = np.asarray(self._g_fn(wv, p)).ravel()
        viol_g = np.maximum(self._lbg - gv, gv - self._ubg)
        viol_w = np.maximum(self._lbw - wv, wv - self._ubw)
        return float(max(0.0, np.max(viol_g), np.max(viol_w)))

    # -- solving --------------------------------------------------------------------
    def solve(
        self,
        x0: npt.ArrayLike,
        alpha_f: float,
        guess_states: npt.ArrayLike,
        guess_controls: npt.ArrayLike,
    ) -> OcpSolution:
        """Solve the OCP from the measured state ``x0`` (G, m/rad) with terminal level
        ``alpha_f`` (cost units), warm started at the given guess.

        Never raises on a solver failure: returns ``ok=False`` with the status.
        """
        x0a = np.asarray(x0, dtype=float)
        p = np.concatenate([x0a, [alpha_f]])
        w0 = self.pack(guess_states, guess_controls)
        t0 = time.perf_counter()
        try:
            res = self._solver(
                x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg
            )
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False)) or status in _IPOPT_OK
            iters = int(stats.get("iter_count", -1))
            wv = np.asarray(res["x"]).ravel()
        except Exception as exc:  # a CasADi/solver error must never reach the loop
            status, success, iters = f"exception: {exc}", False, -1
            wv = w0
        solve_ms = (time.perf_counter() - t0) * 1000.0
        states, controls = self.unpack(wv)
        # IPOPT relaxes bounds by ~1e-8: project onto the box (9) so none is ever exceeded.
        controls = np.clip(controls, -self.bounds, self.bounds)
        finite = bool(np.all(np.isfinite(wv)))
        ok = success and finite and solve_ms <= self.cfg.mpc.time_budget_ms
        if ok and self.max_violation(states, controls, x0a, alpha_f) > 1e-5:
            ok, status = False, f"{status} (constraint violation)"
        elif success and solve_ms > self.cfg.mpc.time_budget_ms:
            status = f"{status} (over time budget)"
        cost = self.cost_of(states, controls) if finite else float("inf")
        return OcpSolution(controls, states, cost, ok, status, solve_ms, iters)
