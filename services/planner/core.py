"""The planner's core: measured state in, plan and open-loop length d_i out (no Zenoh).

Owns: the previous plan, the feasible candidate of (15) built from it (shifted plan
completed by the terminal controller h), the adaptive terminal level alpha_f, the warm
start, the choice between the solver's plan and the (15) fallback, and the trigger
decision. ``services.planner`` (the process) and ``seaservo.loop.mission`` (one process) both use
:class:`Planner` the same way: ``plan(x_measured, k)`` at every trigger.

Terminal controller h(x) = 0: with zero input the nominal model (3) stands still, so the
shifted plan extended by zeros is feasible for the nominal system whenever the previous
plan was (docs/math.md section 4; Assumption 2 cannot hold for this model with P = I,
which is why the self-triggered rule accounts for the tail cost explicitly).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.model import constants_from_config, rollout, ultimate_level
from services.planner.ocp import OcpSolver
from services.planner.trigger import TriggerContext, TriggerDecision, make_policy

__all__ = ["PlanResult", "Planner"]

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("seaservo.planner")

#: alpha_f of the very first solve: no previous plan, so no terminal level to keep.
_ALPHA_FIRST = 1e6


@dataclass(frozen=True)
class PlanResult:
    """One plan, made at step ``k_start`` from a measured state.

    ``controls`` (N, 3) [u, w, r] with controls[0] applied at k_start; ``states`` (N+1, 4)
    the nominal predictions in G; ``d``: how many controls run open loop (d_i);
    ``status``: "optimal", "fallback" (the (15) sequence) or "hold" (zero input, no
    previous plan); ``solver_status``: the solver's own words; ``cost``: J of the applied
    sequence; ``alpha_f``: the terminal level used; ``solve_ms``; ``decision``.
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

    @property
    def open_loop_controls(self) -> FloatArray:
        """The controls V*(k_i .. k_i + d_i - 1) that run open loop, shape (d, 3)."""
        return self.controls[: self.d]


class Planner:
    """NMPC (10a)-(10d) + trigger policy, with the (15) fallback."""

    def __init__(self, cfg: Config, policy: str | None = None, solver: str | None = None):
        self.cfg = cfg
        self.ocp = OcpSolver(cfg, solver=solver)
        self.N = self.ocp.N
        self.policy = make_policy(policy or cfg.trigger.policy)
        self.consts = constants_from_config(cfg)
        self.J_ub = ultimate_level(cfg)  # J_ub, fixed or scaled to the disturbance bound
        self.x_d = np.asarray(cfg.scenario.x_d, dtype=float)
        self._Q = np.asarray(cfg.cost.Q, dtype=float)
        self._R = np.asarray(cfg.cost.R, dtype=float)
        self._P = np.asarray(cfg.cost.P, dtype=float)
        self.alpha_min = cfg.mpc.terminal_radius_m**2
        self.d_max = max(1, min(self.N - 1, cfg.trigger.max_open_loop_steps))
        self.last: PlanResult | None = None
        self.failures = 0
        #: after this many consecutive failed solves the planner raises an alarm and plans
        #: neutral (zero input) instead of the (15) fallback
        self.max_failures = cfg.planner.neutral_after_failures

    def reset(self) -> None:
        """Forget the previous plan (after a restart or a lost target)."""
        self.last = None
        self.failures = 0

    def candidate(self, x0: npt.ArrayLike, k: int) -> tuple[FloatArray, FloatArray] | None:
        """Return the feasible sequence (15) at step ``k`` from ``x0``, or None.

        Controls: the previous plan shifted by m = k - k_prev steps and completed by
        h(x) = 0; states: their nominal rollout from ``x0``. None without a usable
        previous plan (none, or older than the horizon).
        """
        if self.last is None:
            return None
        m = k - self.last.k_start
        if m < 0 or m >= self.N:
            return None
        controls = np.zeros((self.N, 3))
        controls[: self.N - m] = self.last.controls[m:]
        return rollout(x0, controls, self.ocp.dt), controls

    def _terminal_cost(self, state: FloatArray) -> float:
        e = state - self.x_d
        return float(np.sum(self._P * e * e))

    def plan(self, x0: npt.ArrayLike, k: int) -> PlanResult:
        """Return the plan for step ``k`` from the measured state ``x0`` (G, m/rad).

        Never raises on a solver problem: a failed or late solve yields the (15)
        fallback with d = 1, so that the next step re-solves from a fresh measurement;
        from the ``planner.neutral_after_failures``-th failure in a row on, a zero-input
        "hold" plan (neutral) with an alarm instead.
        """
        x0a = np.asarray(x0, dtype=float)
        cand = self.candidate(x0a, k)
        if cand is not None:
            guess_states, guess_controls = cand
            alpha_f = max(self.alpha_min, self._terminal_cost(guess_states[-1]) * (1 + 1e-6))
        else:
            guess_controls = np.zeros((self.N, 3))
            guess_states = rollout(x0a, guess_controls, self.ocp.dt)
            alpha_f = _ALPHA_FIRST
        sol = self.ocp.solve(x0a, alpha_f, guess_states, guess_controls)
        alarms: list[str] = []
        if sol.ok:
            self.failures = 0
            controls, states, cost, status = sol.controls, sol.states, sol.cost, "optimal"
            ctx = TriggerContext(
                errors=states - self.x_d,
                controls=controls,
                cost=cost,
                Q=self._Q,
                R=self._R,
                P=self._P,
                consts=self.consts,
                sigma=self.cfg.trigger.sigma,
                d_max=self.d_max,
                ultimate_level=self.J_ub,
            )
            decision = self.policy.decide(ctx)
        else:
            self.failures += 1
            controls, states = guess_controls, guess_states
            cost = self.ocp.cost_of(states, controls)
            status = "fallback" if cand is not None else "hold"
            decision = TriggerDecision(1, f"solver failed ({sol.status}): {status}")
            log.warning("step %d: solve failed (%s); applying %s", k, sol.status, status)
            if self.failures >= self.max_failures:
                # The solver keeps failing: stop steering on an ageing sequence, hold still.
                controls = np.zeros((self.N, 3))
                states = rollout(x0a, controls, self.ocp.dt)
                cost = self.ocp.cost_of(states, controls)
                status = "hold"
                decision = TriggerDecision(1, f"{self.failures} solver failures: neutral")
                alarms.append(f"{self.failures} consecutive solver failures: neutral")
        result = PlanResult(
            k_start=k,
            controls=np.asarray(controls, dtype=float),
            states=np.asarray(states, dtype=float),
            d=int(decision.d),
            status=status,
            solver_status=sol.status,
            cost=float(cost),
            alpha_f=float(alpha_f),
            solve_ms=sol.solve_ms,
            decision=decision,
            consecutive_failures=self.failures,
            alarms=tuple(alarms),
        )
        self.last = result
        return result
