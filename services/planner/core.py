"""The planner's core: measured state in, plan and open-loop length d_i out (no Zenoh).

Owns: the previous plan, the current estimate (offset-free MPC,
:class:`services.planner.disturbance.CurrentEstimator`, updated from the innovation between
the previous plan's prediction and the measurement), the tightening of the OCP from the
estimate's and the measurement's error bounds, the feasible candidate of (15) built from
the previous plan (shifted plan completed by the terminal controller h), the adaptive
terminal level alpha_f, the warm start, the choice between the solver's plan, the
candidate (kept when the solver's local solution costs more) and the (15) fallback, the
certificate of every plan (:func:`services.planner.certificate.certify`) and the trigger
decision. ``services.planner`` (the process) and ``seaservo.loop.mission`` (one process)
both use :class:`Planner` the same way: ``plan(x_measured, k, error_bound)`` at every
trigger.

Terminal controller h(x) = V_s, the steady-state input that cancels the estimated current
at x_d's heading (h = 0 without an estimate): with it the model stands still at x_d's
heading, so the shifted plan extended by V_s is the (15) candidate (docs/math.md sections
4 and 7; Assumption 2 cannot hold for this model with P = I, which is why the
certificate accounts for the tail cost explicitly).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.model import constants_from_config, nominal_step, ultimate_level
from services.planner.certificate import (
    BoundSettings,
    Certificate,
    certify,
    deviation,
    lag_after,
    safe_steps,
    tightening,
)
from services.planner.disturbance import CurrentEstimator, EstimateUpdate, RawMeasurement
from services.planner.ocp import OcpParams, OcpSolver
from services.planner.trigger import TriggerContext, TriggerDecision, make_policy

__all__ = ["PlanResult", "Planner", "rollout_with"]

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("seaservo.planner")

#: alpha_f of the very first solve: no previous plan, so no terminal level to keep.
_ALPHA_FIRST = 1e6


def rollout_with(
    x0: npt.ArrayLike, controls: npt.ArrayLike, c: npt.ArrayLike, dt: float
) -> FloatArray:
    """Return the predictions x_hat(k+j|k), j = 0..n, of the model x+ = f(x, V) + c under
    ``controls`` (n, 3), ``c`` (3,) the current's displacement per step (m); (n + 1, 4)."""
    V = np.asarray(controls, dtype=float).reshape(-1, 3)
    c0, c1, c2 = np.asarray(c, dtype=float).reshape(3).tolist()
    out = np.empty((V.shape[0] + 1, 4))
    out[0] = np.asarray(x0, dtype=float)
    x = out[0].tolist()
    rows = []
    for Vj in V.tolist():  # on Python floats (lean): the same arithmetic
        nxt = nominal_step(x, Vj, dt, math)
        x = [nxt[0] + c0, nxt[1] + c1, nxt[2] + c2, nxt[3]]
        rows.append(x)
    if rows:
        out[1:] = rows
    return out


@dataclass(frozen=True)
class PlanResult:
    """One plan, made at step ``k_start`` from a measured state.

    ``controls`` (N, 3) [u, w, r] with controls[0] applied at k_start; ``states`` (N+1, 4)
    the predictions of the model (with the current estimate) in G; ``d``: how many controls
    run open loop (d_i); ``status``: "optimal", "suboptimal" (the (15) candidate, kept
    because the solver's local solution cost more), "fallback" (the (15) sequence after a
    failed solve) or "hold" (zero input, no previous plan); ``solver_status``: the
    solver's own words; ``cost``: J of the applied sequence; ``alpha_f``: the terminal
    level used; ``solve_ms``; ``decision``; ``certificate``: its certificate for ``d``
    (docs/math.md section 8); ``current`` (3,) the estimated displacement per step (m)
    and ``current_bound`` (3,) its residual bound; ``error_bound`` (4,) the measurement's;
    ``measured`` (4,) the measurement (``states[0]`` is the observer's filtered state);
    ``base`` (2N+1, 4) the bound of what the observer's errors do j steps ahead;
    ``target`` (3,) the input target V_s and ``target_heading`` the heading target psi_s
    (rad); ``update`` what the estimate's update saw; ``ocp_params`` the OCP's parameters
    of the solve (the current, the tightening, the targets), None for a hold.
    """

    k_start: int
    controls: FloatArray
    states: FloatArray
    d: int
    status: str
    solver_status: str
    cost: float
    alpha_f: float
    solve_ms: float
    decision: TriggerDecision
    consecutive_failures: int = 0
    alarms: tuple[str, ...] = field(default_factory=tuple)
    certificate: Certificate | None = None
    current: FloatArray = field(default_factory=lambda: np.zeros(3))
    current_bound: FloatArray = field(default_factory=lambda: np.zeros(3))
    error_bound: FloatArray = field(default_factory=lambda: np.zeros(4))
    base: FloatArray = field(default_factory=lambda: np.zeros((1, 4)))
    measured: FloatArray = field(default_factory=lambda: np.zeros(4))
    target: FloatArray = field(default_factory=lambda: np.zeros(3))
    target_heading: float = 0.0
    previous_control: FloatArray = field(default_factory=lambda: np.zeros(3))
    lag: FloatArray = field(default_factory=lambda: np.zeros(3))
    update: EstimateUpdate | None = None
    ocp_params: OcpParams | None = None

    @property
    def open_loop_controls(self) -> FloatArray:
        """The controls V*(k_i .. k_i + d_i - 1) that run open loop, shape (d, 3)."""
        return self.controls[: self.d]


class Planner:
    """NMPC (10a)-(10d) with the current estimate + trigger policy, with the (15) fallback."""

    def __init__(self, cfg: Config, policy: str | None = None, solver: str | None = None):
        self.cfg = cfg
        self.ocp = OcpSolver(cfg, solver=solver)
        self.N = self.ocp.N
        self.dt = self.ocp.dt
        self.policy = make_policy(policy or cfg.trigger.policy)
        self.consts = constants_from_config(cfg)
        self.J_ub = ultimate_level(cfg)  # J_ub, fixed or scaled to the disturbance bound
        self.bounds = BoundSettings.from_config(cfg, self.J_ub)
        self.x_d = np.asarray(cfg.scenario.x_d, dtype=float)
        self._Q = np.asarray(cfg.cost.Q, dtype=float)
        self._R = np.asarray(cfg.cost.R, dtype=float)
        self._P = np.asarray(cfg.cost.P, dtype=float)
        #: the terminal weights the rules of TriggerContext see: the largest eigenvalue of
        #: the terminal cost's P_f on every axis, a valid bound for their diagonal formulas
        self._P_bound = np.full(4, float(np.max(np.linalg.eigvalsh(self.ocp.P_terminal))))

        self.alpha_min = cfg.mpc.terminal_radius_m**2
        self.d_max = max(1, min(self.N - 1, cfg.trigger.max_open_loop_steps))
        #: offset-free MPC (``mpc.disturbance_model = "estimate"``): the observer filters the
        #: state and estimates the current; without it the raw measurement, no current
        self.offset_free = cfg.mpc.disturbance_model == "estimate"
        self.estimator: CurrentEstimator | RawMeasurement = (
            CurrentEstimator(cfg) if self.offset_free else RawMeasurement(cfg)
        )
        self.last: PlanResult | None = None
        self.failures = 0
        self._planned = False  # a plan was made since construction (the vehicle moved)
        self._psi_s = float(self.x_d[3])  # the steady-state heading target, set at step
        self._psi_k = 0
        #: after this many consecutive failed solves the planner raises an alarm and plans
        #: neutral (zero input) instead of the (15) fallback
        self.max_failures = cfg.planner.neutral_after_failures
        #: j = 0..2N, the steps of the prediction bound every plan keeps (``base``)
        self._j_base = np.arange(2 * self.N + 1)

    def reset(self) -> None:
        """Forget the previous plan (after a restart or a lost target); the current
        estimate stays (the current does not change because the plan was forgotten)."""
        self.last = None
        self.failures = 0

    # -- the last plan, applied ----------------------------------------------------------

    def applied(self, k: int) -> tuple[FloatArray, FloatArray] | None:
        """Return (states (n+1, 4), controls (n, 3)) of the last plan as applied up to step
        ``k``: its open-loop controls, then neutral (the actuator's underrun) under the
        model with the plan's current estimate; None without a last plan or for k <= its
        start."""
        last = self.last
        if last is None or k <= last.k_start:
            return None
        n = k - last.k_start
        d = min(last.d, n)
        controls = np.zeros((n, 3))
        controls[:d] = last.controls[:d]
        states = np.empty((n + 1, 4))
        states[: d + 1] = last.states[: d + 1]
        if n > d:
            states[d:] = rollout_with(last.states[d], controls[d:], last.current, self.dt)
        return states, controls

    def predicted_at(self, k: int) -> FloatArray | None:
        """Return the last plan's prediction of the state at step ``k`` (G, m, rad), the
        actuator holding neutral after its open-loop part; None without one."""
        seq = self.applied(k)
        return None if seq is None else seq[0][-1]

    def _history(
        self, k: int
    ) -> tuple[FloatArray, FloatArray, FloatArray | None, int, FloatArray | None]:
        """Return (V_prev, lag0, other, n, pred) at step ``k``: the control applied in step
        k-1, the lag's velocity error before step k (signed), the sway / heading / lag part
        (4,) of the last plan's deviation bound at k (None without a last plan, or one too
        old to predict from), the steps since it, and the last plan's prediction of the
        state at k (:meth:`predicted_at`; None without a last plan)."""
        seq = self.applied(k)
        last = self.last
        if seq is None or last is None:
            lag0 = self.bounds.box.copy() if self._planned else np.zeros(3)
            return np.zeros(3), lag0, None, 0, None
        states, controls = seq
        n = controls.shape[0]
        if n >= last.base.shape[0]:
            lag = lag_after(controls, last.previous_control, last.lag, self.bounds.tau, self.dt)
            return controls[-1].copy(), lag[-1], None, n, states[-1]
        dev = deviation(
            states, controls, last.base[: n + 1], last.previous_control, last.lag, self.bounds
        )
        return controls[-1].copy(), dev.lag[-1], dev.other[-1], n, states[-1]

    # -- plans ---------------------------------------------------------------------------

    def candidate(
        self, x0: npt.ArrayLike, k: int, params: OcpParams | None = None
    ) -> tuple[FloatArray, FloatArray] | None:
        """Return the feasible sequence (15) at step ``k`` from ``x0``, or None.

        Controls: the previous plan shifted by m = k - k_prev steps and completed by
        h(x) = V_s (the input target of ``params``); states: their rollout from ``x0``
        under the model with ``params``' current. None without a usable previous plan
        (none, or older than the horizon).
        """
        if self.last is None:
            return None
        m = k - self.last.k_start
        if m < 0 or m >= self.N:
            return None
        pr = params or self.ocp.default_params
        controls = np.empty((self.N, 3))
        controls[: self.N - m], controls[self.N - m :] = self.last.controls[m:], pr.V_s
        return rollout_with(x0, controls, pr.c, self.dt), controls

    def _terminal_cost(self, state: FloatArray, psi_s: float) -> float:
        """Return e' diag(P) e of ``state`` against the target (x_d's position, ``psi_s``)
        (on Python floats, lean: the same sum in the same order as numpy's)."""
        x, P, xd = state.tolist(), self._P.tolist(), self.x_d.tolist()
        e = (x[0] - xd[0], x[1] - xd[1], x[2] - xd[2], x[3] - psi_s)
        return P[0] * e[0] * e[0] + P[1] * e[1] * e[1] + P[2] * e[2] * e[2] + P[3] * e[3] * e[3]

    def plan(
        self, x0: npt.ArrayLike, k: int, error_bound: npt.ArrayLike | None = None
    ) -> PlanResult:
        """Return the plan for step ``k`` from the measured state ``x0`` (G, m/rad) whose
        error is bounded by ``error_bound`` (4,) per axis (m, m, m, rad; None: exact).

        Never raises on a solver problem: a failed or late solve yields the (15)
        fallback with d = 1, so that the next step re-solves from a fresh measurement;
        from the ``planner.neutral_after_failures``-th failure in a row on, a zero-input
        "hold" plan (neutral) with an alarm instead.
        """
        y = np.asarray(x0, dtype=float)
        eta = np.zeros(4) if error_bound is None else np.asarray(error_bound, dtype=float)
        V_prev, lag0, other, n, pred = self._history(k)
        update: EstimateUpdate | None = None
        if pred is not None and other is not None:
            promise = (
                self.last.certificate.promise() if self.last and self.last.certificate else None
            )
            shift_max, jump_max = promise if promise is not None else (None, None)
            x0a, update = self.estimator.update(y, pred, n, eta, other, shift_max, jump_max)
            if update.violated or update.changed:
                log.warning(
                    "step %d: innovation %s beyond its %s %s: %s; the observer is re-anchored",
                    k,
                    np.round(update.innovation, 4),
                    "bound" if update.violated else "filter's spread within the bound",
                    np.round(update.innovation_bound, 4),
                    "an assumption failed" if update.violated else "the current changed",
                )

        else:
            x0a = self.estimator.anchor(y, eta)
        est = self.estimator.estimate()
        c, eps = est.c, est.bound
        base = self.estimator.prediction_bound(self._j_base)
        rho, dpsi = tightening(base[: self.N + 1], lag0, self.bounds)
        if self.offset_free:
            psi_s, V_s = self.bounds.target(c, self._psi_s, k - self._psi_k)
        else:
            psi_s, V_s = float(self.x_d[3]), np.zeros(3)
        self._psi_s, self._psi_k = psi_s, k
        params = OcpParams(c, rho, dpsi, psi_s, V_s)
        x_s = np.array([*self.x_d[:3], psi_s])  # the target state
        cand = self.candidate(x0a, k, params)
        if cand is not None:
            guess_states, guess_controls = cand
            alpha_f = max(self.alpha_min, self._terminal_cost(guess_states[-1], psi_s) * (1 + 1e-6))
        else:
            guess_controls = np.tile(V_s, (self.N, 1))
            guess_states = rollout_with(x0a, guess_controls, c, self.dt)
            alpha_f = _ALPHA_FIRST
        sol = self.ocp.solve(x0a, alpha_f, guess_states, guess_controls, params)
        if not sol.ok and cand is not None and alpha_f < _ALPHA_FIRST:
            # The terminal level of the candidate (15) can leave no plan within the tightened
            # sets, when they grew since the last trigger (docs/math.md 8.4 (b)): solve again
            # with the level of a first solve. The certificate does not rest on the level;
            # the applied plan still costs no more than the candidate (below).
            first = sol
            sol = self.ocp.solve(x0a, _ALPHA_FIRST, guess_states, guess_controls, params)
            sol = replace(
                sol,
                status=f"{sol.status} (terminal level relaxed: {first.status})",
                solve_ms=first.solve_ms + sol.solve_ms,
            )
            if sol.ok:
                alpha_f = _ALPHA_FIRST
        self._planned = True
        alarms: list[str] = []

        def certificate_of(states: FloatArray, controls: FloatArray, cost: float) -> Certificate:
            return certify(states, controls, cost, c, psi_s, V_s, eta, self.estimator,
                           V_prev, lag0, self.d_max, self.bounds, base)  # fmt: skip

        if sol.ok:
            self.failures = 0
            controls, states, cost, status = sol.controls, sol.states, sol.cost, "optimal"
            solver_status = sol.status
            if cand is not None:
                cand_cost = self.ocp.cost_of(cand[0], cand[1], params)
                # whether the candidate can be applied, checked only when it costs less
                # (lean: the solver's plan mostly costs less than the candidate)
                if cand_cost < cost and (
                    safe_steps(cand[0][:2], cand[1][:1], base[:2], V_prev, lag0, self.bounds) == 1
                ):
                    # the certificate's Lyapunov function is the applied plan's cost, which
                    # must not exceed the candidate's: keep the candidate (docs/math.md 8.3)
                    states, controls, cost, status = cand[0], cand[1], cand_cost, "suboptimal"
                    solver_status = (
                        f"{sol.status} (cost {sol.cost:.4g} > candidate's {cand_cost:.4g})"
                    )
            cert = certificate_of(states, controls, cost)
            ctx = TriggerContext(
                errors=states - x_s,
                controls=controls - V_s,
                cost=cost,
                Q=self._Q,
                R=self._R,
                P=self._P_bound,
                consts=self.consts,
                sigma=self.cfg.trigger.sigma,
                d_max=self.d_max,
                ultimate_level=self.J_ub,
                certificate=cert,
            )
            decision = self.policy.decide(ctx)
            cert = cert.at(decision.d)
        else:
            self.failures += 1
            solver_status = sol.status
            controls, states = guess_controls, guess_states
            cost = self.ocp.cost_of(states, controls, params)
            status = "fallback" if cand is not None else "hold"
            decision = TriggerDecision(1, f"solver failed ({sol.status}): {status}")
            log.warning("step %d: solve failed (%s); applying %s", k, sol.status, status)
            if self.failures >= self.max_failures:
                # The solver keeps failing: stop steering on an ageing sequence, hold still.
                controls = np.zeros((self.N, 3))
                states = rollout_with(x0a, controls, c, self.dt)
                cost = self.ocp.cost_of(states, controls, params)
                status = "hold"
                decision = TriggerDecision(1, f"{self.failures} solver failures: neutral")
                alarms.append(f"{self.failures} consecutive solver failures: neutral")
            if status == "hold":
                cert = Certificate(1, "none", float("nan"), "no feasible plan: neutral", cost)
            else:  # the (15) candidate: feasible if the last certificate's assumptions held
                cert = certify(
                    states,
                    controls,
                    cost,
                    c,
                    psi_s,
                    V_s,
                    eta,
                    self.estimator,
                    V_prev,
                    lag0,
                    self.d_max,
                    self.bounds,
                ).at(1)
        result = PlanResult(
            k_start=k,
            controls=np.asarray(controls, dtype=float),
            states=np.asarray(states, dtype=float),
            d=int(decision.d),
            status=status,
            solver_status=solver_status,
            cost=float(cost),
            alpha_f=float(alpha_f),
            solve_ms=sol.solve_ms,
            decision=decision,
            consecutive_failures=self.failures,
            alarms=tuple(alarms),
            certificate=cert,
            current=np.asarray(c, dtype=float).copy(),
            current_bound=np.asarray(eps, dtype=float).copy(),
            error_bound=eta.copy(),
            base=base,
            measured=y.copy(),
            target=V_s,
            target_heading=psi_s,
            previous_control=V_prev,
            lag=np.asarray(lag0, dtype=float),
            update=update,
            ocp_params=params,
        )
        self.last = result
        return result
