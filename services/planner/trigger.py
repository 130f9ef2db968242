"""Trigger policies: after a solve, how many planned controls run open loop (d_i).

Owns: the four policies behind one interface (:class:`TriggerPolicy`):

- ``periodic``: classic MPC, d_i = 1 (first control only).
- ``paper``: condition (19) exactly as printed, with d_i chosen as section III-A says:
  (19) is checked for d = 1, 2, ...; the first d at which it is violated is the next
  triggering instant (d_i = that d; d_i = d_max when it never is).
- ``lipschitz``: the rule of issue 9 (docs/math.md section 5), kept for comparison:
  d_i is the largest d whose bound on J*(k_i + d) with Lemma 2's L_f^j growth either
  decreases J* by at least (1 - sigma) of the nominal stage costs, or stays below J_ub; it
  returns d = 1 without a certificate when no d qualifies.
- ``selftriggered`` (the default): the certified rule of docs/math.md section 8, computed
  by :func:`services.planner.certificate.certify` for every plan: the largest d whose true
  states stay in X, whose (15) candidate is feasible for the next OCP and whose bound on
  the next cost, with the exact additive deviation and the estimate's jump, decreases by
  (1 - sigma) L_Q(d) or stays below J_ub.

Each policy is a pure function of a :class:`TriggerContext` built from one OCP solution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from common.model import Constants, deviation_bounds
from services.planner.certificate import Certificate

__all__ = [
    "LipschitzPolicy",
    "PaperPolicy",
    "PeriodicPolicy",
    "SelfTriggeredPolicy",
    "TriggerContext",
    "TriggerDecision",
    "TriggerPolicy",
    "make_policy",
    "paper_condition_19",
    "selftriggered_bound",
    "selftriggered_bounds",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TriggerContext:
    """What a policy sees of one solve at trigger k_i.

    ``errors`` (N+1, 4): e_hat(k_i+j|k_i) = x_hat - x_d; ``controls`` (N, 3);
    ``cost``: J*(k_i); ``Q``, ``R``, ``P``: cost diagonals; ``consts``: the constant set;
    ``sigma``; ``d_max``: the largest allowed d (<= N - 1); ``ultimate_level``: J_ub;
    ``certificate``: the plan's certificate (docs/math.md section 8), None without one.
    """

    errors: FloatArray
    controls: FloatArray
    cost: float
    Q: FloatArray
    R: FloatArray
    P: FloatArray
    consts: Constants
    sigma: float
    d_max: int
    ultimate_level: float
    certificate: Certificate | None = None

    @property
    def N(self) -> int:
        """The horizon N of the solution."""
        return int(self.controls.shape[0])


@dataclass(frozen=True)
class TriggerDecision:
    """The policy's answer: ``d`` open-loop steps (>= 1), and per-d diagnostics."""

    d: int
    reason: str
    lhs: list[float] = field(default_factory=list)
    rhs: list[float] = field(default_factory=list)


class TriggerPolicy(Protocol):
    """A trigger policy: returns how many planned controls to apply open loop."""

    name: str

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        """Return the decision for the solve described by ``ctx``."""
        ...


class PeriodicPolicy:
    """Classic time-triggered MPC: re-solve at every step (d_i = 1)."""

    name = "periodic"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        """Return d = 1."""
        return TriggerDecision(1, "periodic")


def paper_condition_19(ctx: TriggerContext, d: int) -> tuple[float, float]:
    """Return (left, right) of (19) for open-loop length ``d``, exactly as printed.

    left  = (L_E L_f^(N-d) + L_F sum_{i=0}^{N-(d+1)} L_f^i) w_bar
    right = sigma L_Q(d),  L_Q(d) = sum_{i=1}^{d} min(q1..q4, r1..r3) ||x_hat(k+i|k)||

    with x_hat on the error state (the paper's x has x_d = 0). (19) holds when left <= right.
    """
    c, N = ctx.consts, ctx.N
    geometric = sum(c.L_f**i for i in range(N - d))
    left = (c.L_E * c.L_f ** (N - d) + c.L_F * geometric) * c.w_bar_total
    norms = np.linalg.norm(ctx.errors[1 : d + 1], axis=1)
    right = ctx.sigma * c.q_min * float(np.sum(norms))
    return float(left), right


class PaperPolicy:
    """Condition (19) as printed; the next trigger is the first d at which it fails."""

    name = "paper"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        """Return the first d in 1..d_max violating (19), or d_max if none does."""
        lhs: list[float] = []
        rhs: list[float] = []
        for d in range(1, ctx.d_max + 1):
            left, right = paper_condition_19(ctx, d)
            lhs.append(left)
            rhs.append(right)
            if left > right:
                return TriggerDecision(d, f"(19) violated at d={d}", lhs, rhs)
        return TriggerDecision(ctx.d_max, "(19) holds up to d_max", lhs, rhs)


def _stage_costs(ctx: TriggerContext) -> FloatArray:
    """Return F(e_j, V_j), j = 0..N-1, of the nominal prediction (cost units)."""
    e, V = ctx.errors[:-1], ctx.controls
    return np.sum(ctx.Q * e * e, axis=1) + np.sum(ctx.R * V * V, axis=1)


def _quad_increase(weights: FloatArray, e: FloatArray, delta: FloatArray | float) -> FloatArray:
    """Return the largest increase of e' W e (W diagonal) when e moves by ||d|| <= delta:
    2 ||W e|| delta + sigma_max(W) delta^2 (exact for a quadratic)."""
    we = np.linalg.norm(weights * e, axis=-1)
    return 2.0 * we * delta + float(np.max(weights)) * np.asarray(delta) ** 2


def selftriggered_bound(ctx: TriggerContext, d: int) -> tuple[float, float]:
    """Return (increase, decrease) for open-loop length ``d`` (docs/math.md section 5).

    ``decrease`` = L_Q(d) = sum_{j<d} F(e_j, V_j): what the nominal prediction earns.
    ``increase``  = the tail extension with h = 0 (d F(e_N, 0)) plus the worst-case effect
    of the deviation allowed by Lemma 2 on the remaining stage costs and the terminal cost.
    J*(k_i + d) <= J*(k_i) - decrease + increase.

    With the tight constant set the cost deviations are the exact quadratic bounds
    2||Q e|| delta + sigma_max(Q) delta^2; with the paper's, the Lipschitz bounds
    L_F delta and L_E delta of Lemma 4 and Assumption 3.
    """
    c, N = ctx.consts, ctx.N
    stage = _stage_costs(ctx)
    decrease = float(np.sum(stage[:d]))
    rho_d = float(deviation_bounds(c.w_bar_total, c.L_f, d)[-1])
    # deviation of x(k_i + j) for j = d..N, from the true state at k_i + d (Lemma 2)
    delta = rho_d * c.L_f ** np.arange(0, N - d + 1, dtype=float)
    e_tail = ctx.errors[d:]
    e_N = ctx.errors[N]
    ext = d * float(np.sum(ctx.Q * e_N * e_N))
    if c.kind == "tight":
        dev_stage = float(np.sum(_quad_increase(ctx.Q, e_tail[:-1], delta[:-1])))
        dev_ext = d * float(_quad_increase(ctx.Q, e_N, delta[-1]))
        dev_term = float(_quad_increase(ctx.P, e_N, delta[-1]))
    else:
        dev_stage = c.L_F * float(np.sum(delta[:-1]))
        dev_ext = d * c.L_F * float(delta[-1])
        dev_term = c.L_E * float(delta[-1])
    return ext + dev_stage + dev_ext + dev_term, decrease


def selftriggered_bounds(ctx: TriggerContext) -> tuple[FloatArray, FloatArray]:
    """Return (increase, decrease) of :func:`selftriggered_bound` for d = 1..d_max at once.

    Element d - 1 equals ``selftriggered_bound(ctx, d)`` up to rounding (the sums run in
    another order); the policy evaluates every d, so this does it in one pass of array
    operations instead of one Python-level pass per d.
    """
    c, N, D = ctx.consts, ctx.N, ctx.d_max
    stage = _stage_costs(ctx)
    decrease = np.cumsum(stage)[:D]
    d = np.arange(1, D + 1, dtype=float)[:, None]  # (D, 1)
    i = np.arange(N + 1, dtype=float)[None, :]  # (1, N + 1)
    rho = c.w_bar_total * np.cumsum(c.L_f ** np.arange(D, dtype=float))  # rho_d, d = 1..D
    # delta[d, i] = rho_d L_f^(i - d): the deviation bound of x(k_i + i), i >= d
    tail = i >= d
    delta = np.where(tail, rho[:, None] * c.L_f ** np.where(tail, i - d, 0.0), 0.0)
    stage_mask = tail & (i < N)  # the remaining stage costs j = d..N-1
    delta_N = delta[:, N]
    e_N = ctx.errors[N]
    ext = d[:, 0] * float(np.sum(ctx.Q * e_N * e_N))
    if c.kind == "tight":
        qe = np.linalg.norm(ctx.Q * ctx.errors, axis=1)[None, :]  # (1, N + 1)
        q_max = float(np.max(ctx.Q))
        dev_stage = np.sum(
            np.where(stage_mask, 2.0 * qe * delta + q_max * delta * delta, 0.0), axis=1
        )
        dev_ext = d[:, 0] * _quad_increase(ctx.Q, e_N, delta_N)
        dev_term = _quad_increase(ctx.P, e_N, delta_N)
    else:
        dev_stage = c.L_F * np.sum(np.where(stage_mask, delta, 0.0), axis=1)
        dev_ext = d[:, 0] * c.L_F * delta_N
        dev_term = c.L_E * delta_N
    return ext + dev_stage + dev_ext + dev_term, decrease


class LipschitzPolicy:
    """The rule of issue 9: the largest d with a decrease or a stay in the ultimate set
    {J* <= J_ub} under Lemma 2's L_f^j bound (no estimate, no feasibility check)."""

    name = "lipschitz"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        """Return the largest admissible d in 1..d_max (1 when none is admissible)."""
        best, reason = 1, "no d certified: re-solve next step"
        increase, decrease = selftriggered_bounds(ctx)
        rhs_a = ctx.sigma * decrease
        decreasing = increase <= rhs_a
        stays = ctx.cost - decrease + increase <= ctx.ultimate_level
        ok = np.flatnonzero(decreasing | stays)
        if ok.size:
            j = int(ok[-1])
            best = j + 1
            reason = "decrease certified" if decreasing[j] else "stays in ultimate set"
        lhs = [float(v) for v in increase]
        rhs = [float(v) for v in rhs_a]
        if not math.isfinite(ctx.cost):
            return TriggerDecision(1, "non-finite cost", lhs, rhs)
        return TriggerDecision(best, reason, lhs, rhs)


class SelfTriggeredPolicy:
    """The certified rule (docs/math.md section 8): the d its certificate chose."""

    name = "selftriggered"

    def decide(self, ctx: TriggerContext) -> TriggerDecision:
        """Return the certificate's d (1 when the plan has no certificate)."""
        cert = ctx.certificate
        if cert is None:
            return TriggerDecision(1, "no certificate: re-solve next step")
        return TriggerDecision(cert.d, f"{cert.condition}: {cert.reason}")


#: The policies by name.
POLICIES: dict[str, type[TriggerPolicy]] = {
    "periodic": PeriodicPolicy,
    "paper": PaperPolicy,
    "lipschitz": LipschitzPolicy,
    "selftriggered": SelfTriggeredPolicy,
}


def make_policy(name: str) -> TriggerPolicy:
    """Return the policy called ``name`` (a key of :data:`POLICIES`)."""
    policies = POLICIES
    try:
        return policies[name]()
    except KeyError:
        raise ValueError(
            f"unknown trigger policy {name!r}; choose one of {sorted(policies)}"
        ) from None
