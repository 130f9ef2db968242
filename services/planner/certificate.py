"""The certificate of a trigger: exact deviation bounds, the next candidate and the rule.

Owns the pure computations of docs/math.md section 8 (no solver, no I/O):

- :func:`deviation`: per step of an open-loop sequence, the bound of |x_true - x_hat| per
  axis (chi, y, z) and of the heading: additive (the plant and the model share psi and the
  disturbance has no psi part, so f(x, V) - f(x', V) = x - x' in position when the headings
  agree), from the observer's errors (filtered state and current estimate, propagated
  j steps: :meth:`~services.planner.disturbance.CurrentEstimator.prediction_bound`), the
  current's drift under its rate bound, the sway (bounded, vanishing at x_d), what a heading
  error does to the surge's direction, and the thrust lag (first order, ``limits.thrust_tau_s``);
- :func:`tightening`: the tightened sets X_j the OCP is solved with (a ball of the same
  bound with the worst-case sway and allowances for the lag and the surge's heading error);
- :func:`certify`: for every d, whether the true states of the open-loop interval and one
  step beyond stay in X (safe; the step beyond is the (15) candidate's first, which the
  next trigger may apply whatever its solve does: feasible), and the bound
  ``J(k_i + d) <= J - L_Q(d) + I(d)`` on the cost of the plan applied at the next trigger,
  with the observer's update and the estimate's jump there; the decision d_i and the
  condition that certified it.

Units: m, rad, m/s, rad/s, cost units; arrays per step j of the interval.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.constraints import FovGeometry, state_constraints
from common.constraints import tightening as constraint_tightening
from common.model import nominal_step

__all__ = [
    "BoundSettings",
    "Certificate",
    "Deviation",
    "Observer",
    "certify",
    "deviation",
    "lag_after",
    "safe_steps",
    "steady_target",
    "target_change",
    "tightening",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: The conditions a trigger can be certified by, and "none".
Condition = Literal["decrease", "ultimate", "partial", "none"]
CONDITIONS: tuple[Condition, ...] = ("decrease", "ultimate", "partial", "none")


def terminal_weight(cfg: Config) -> FloatArray:
    """Return the terminal cost's weight P_f (4, 4) of ``mpc.terminal_cost``.

    "P": diag(cost.P), the paper's. "lqr": the infinite-horizon cost-to-go of the model
    linearised at x_d moving with the surge ``mpc.terminal_surge_mps`` along x_d's heading
    (the y-heading coupling of a station against a current: dy = -u cos(psi_d) dpsi dt),
    the solution of the discrete Riccati equation with the stage weights Q, R. With it a
    finite horizon plans a y correction that it does not undo at its end (docs/math.md 7.3).
    """
    if cfg.mpc.terminal_cost == "P":
        return np.diag(np.asarray(cfg.cost.P, dtype=float))
    dt = cfg.scenario.dt
    psi = float(cfg.scenario.x_d[3])
    u = cfg.mpc.terminal_surge_mps
    A = np.eye(4)
    A[0, 3] = -u * math.sin(psi) * dt
    A[1, 3] = -u * math.cos(psi) * dt
    B = np.zeros((4, 3))
    B[0, 0], B[1, 0], B[2, 1], B[3, 2] = math.cos(psi) * dt, -math.sin(psi) * dt, dt, dt
    Qm, Rm = (
        np.diag(np.asarray(cfg.cost.Q, dtype=float)),
        np.diag(np.asarray(cfg.cost.R, dtype=float)),
    )
    P = np.diag(np.asarray(cfg.cost.P, dtype=float))
    for _ in range(
        100_000
    ):  # value iteration of the Riccati equation (converges: (A, B) stabilisable)
        K = np.linalg.solve(Rm + B.T @ P @ B, B.T @ P @ A)
        nxt = Qm + A.T @ P @ (A - B @ K)
        nxt = 0.5 * (nxt + nxt.T)
        if np.max(np.abs(nxt - P)) <= 1e-10 * max(1.0, float(np.max(np.abs(nxt)))):
            return nxt
        P = nxt
    return P


@dataclass(frozen=True)
class BoundSettings:
    """The numbers of the bounds, taken once from a Config (SI units).

    ``sway`` (m/step): v_bar dt; ``sway_scale`` (m): below this error the sway bound fades
    linearly to 0 at x_d; ``drift`` (m/step^2): current_rate_bar dt^2; ``tau`` (s): the
    thrust lag; ``box``: (u_bar, w_bar, r_bar); ``Q``, ``R``, ``P``: cost diagonals (``P``
    the terminal set's); ``P_f`` (4, 4): the terminal cost's weight (:func:`terminal_weight`).
    """

    dt: float
    sway: float
    sway_scale: float
    drift: float
    tau: float
    x_d: FloatArray
    box: FloatArray
    Q: FloatArray
    R: FloatArray
    P: FloatArray
    P_f: FloatArray
    geo: FovGeometry
    sigma: float
    J_ub: float
    c0: float = 0.0
    max_jump: float = math.inf
    max_turn_rate: float = math.inf
    psi_range: tuple[float, float] = (-math.pi / 2, math.pi / 2)
    #: the smaller promises tried, in this order, when none certifies at the gains' own
    #: (``trigger.promise_scales``; docs/math.md 8.4)
    promise_scales: tuple[float, ...] = ()

    @functools.cached_property
    def abs_P_f(self) -> FloatArray:
        """|P_f| elementwise (the certificate's terminal increase), computed once."""
        return np.abs(self.P_f)

    @classmethod
    def from_config(cls, cfg: Config, J_ub: float) -> BoundSettings:
        """Return the settings of ``cfg`` with the ultimate level ``J_ub``; the target's
        headings are those the view allows at x_d (``feasibility``), 5 deg inside."""
        from services.planner.feasibility import allowed_headings

        dt, d = cfg.scenario.dt, cfg.disturbance
        lo, hi = allowed_headings(cfg)
        margin = math.radians(5.0)
        xd3 = float(cfg.scenario.x_d[3])
        lo, hi = (lo + margin, hi - margin) if hi - lo > 2 * margin else (xd3, xd3)
        return cls(
            dt=dt,
            sway=d.sway_bar * dt,
            sway_scale=d.sway_scale_m,
            drift=d.current_rate_bar * dt * dt,
            tau=cfg.limits.thrust_tau_s,
            x_d=np.asarray(cfg.scenario.x_d, dtype=float),
            box=np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar]),
            Q=np.asarray(cfg.cost.Q, dtype=float),
            R=np.asarray(cfg.cost.R, dtype=float),
            P=np.asarray(cfg.cost.P, dtype=float),
            P_f=terminal_weight(cfg),
            geo=FovGeometry.from_config(cfg),
            sigma=cfg.trigger.sigma,
            J_ub=J_ub,
            c0=cfg.estimator.heading_min_current * dt,
            max_jump=cfg.estimator.max_jump * dt,
            max_turn_rate=math.radians(cfg.estimator.max_turn_rate_deg_s) * dt,
            psi_range=(lo, hi),
            promise_scales=tuple(cfg.trigger.promise_scales),
        )

    def target(self, c: FloatArray, psi_prev: float, steps: int) -> tuple[float, FloatArray]:
        """Return :func:`steady_target` (psi_s, V_s) of the per-step current ``c``, the
        heading target moved from ``psi_prev`` by at most ``max_turn_rate`` per step over
        the ``steps`` steps since it was set."""
        turn = self.max_turn_rate * max(0, steps)
        psi_d = float(self.x_d[3])
        return steady_target(c, psi_d, self.psi_range, self.c0, self.dt, self.box, psi_prev, turn)


def steady_target(
    c: FloatArray,
    psi_d: float,
    psi_range: tuple[float, float],
    c0: float,
    dt: float,
    box: FloatArray,
    psi_prev: float | None = None,
    max_turn: float = math.inf,
) -> tuple[float, FloatArray]:
    """Return (psi_s, V_s): the steady state that holds x_d's position against the
    per-step current ``c`` (3,) m: the heading psi_s (rad) whose surge cancels the
    current's horizontal part, and V_s = [u_s, w_s, 0] (m/s) in the box (9).

    psi_s - psi_d = atan(c_perp / c_along) for a current well above ``c0`` (m/step) along
    the heading psi_d, smoothly 0 for a current below it (atan of c_along c_perp /
    (c_along^2 + c0^2)): a weak, poorly known current does not turn the vehicle;
    clipped to ``psi_range`` (the headings the view allows at x_d), and moved from
    ``psi_prev`` (when given) by at most ``max_turn`` (rad): the target heading follows the
    estimate slowly, so that its change between triggers is bounded. u_s is then the
    current's component along psi_s, w_s the heave that cancels its vertical part.
    """
    h_d = np.array([math.cos(psi_d), -math.sin(psi_d)])
    s_d = np.array([math.sin(psi_d), math.cos(psi_d)])
    along = -float(h_d @ c[:2])  # the current against the heading psi_d (> 0: it pushes back)
    perp = float(s_d @ c[:2])  # to starboard of it
    turn = math.atan2(perp * along, along * along + c0 * c0) if along * along > 0 else 0.0
    psi = min(max(psi_d + turn, psi_range[0]), psi_range[1])  # np.clip, on floats (lean)
    if psi_prev is not None:
        psi = min(max(psi, psi_prev - max_turn), psi_prev + max_turn)
    psi = float(psi)
    h = np.array([math.cos(psi), -math.sin(psi)])
    u = -float(h @ c[:2]) / dt
    w = -float(c[2]) / dt
    return psi, np.clip(np.array([u, w, 0.0]), -box, box)


def target_change(
    c: FloatArray,
    jump: FloatArray,
    psi_d: float,
    c0: float,
    dt: float,
    max_turn: npt.ArrayLike = math.inf,
    gap: float = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return bounds (each (D,)) of the change of :func:`steady_target` at the next trigger
    when the current moves by at most ``jump`` (D, 3) per axis from ``c`` (m/step): of
    psi_s (rad), u_s and w_s (m/s). The heading moves by at most ``max_turn`` (per d), and
    by at most ``gap`` (rad: how far the heading target is from the target of ``c`` without
    the turn-rate limit, which it catches up on) plus, by the mean value theorem with
    |atan'| <= 1 on the box, L_perp j_perp + L_along j_along (the clipping to the allowed
    headings is 1-Lipschitz); |d (u_s dt)| <= j_along + j_perp + (|along| + |perp|)
    |d psi|."""
    h_d = np.array([math.cos(psi_d), -math.sin(psi_d)])
    s_d = np.array([math.sin(psi_d), math.cos(psi_d)])
    along, perp = -float(h_d @ c[:2]), float(s_d @ c[:2])
    j_along = np.abs(h_d[0]) * jump[:, 0] + np.abs(h_d[1]) * jump[:, 1]
    j_perp = np.abs(s_d[0]) * jump[:, 0] + np.abs(s_d[1]) * jump[:, 1]
    a_min = np.maximum(0.0, abs(along) - j_along)
    a_max = abs(along) + j_along
    p_max = abs(perp) + j_perp
    c02 = c0 * c0
    # |d/d perp| of p a / (a^2 + c0^2) <= a / (a^2 + c0^2), which is at most 1 / (2 c0)
    # and at most a_max / (a_min^2 + c0^2) on the box
    L_perp = np.minimum(
        1.0 / (2.0 * c0) if c0 > 0 else np.inf, a_max / (a_min * a_min + c02 + 1e-300)
    )
    # |d/d a| of p a / (a^2 + c0^2) = p |c0^2 - a^2| / (a^2 + c0^2)^2 <= p / (a_min^2 + c0^2)
    L_along = p_max / (a_min * a_min + c02 + 1e-300)
    dpsi = np.minimum(np.minimum(gap + L_perp * j_perp + L_along * j_along, math.pi), max_turn)
    du = (j_along + j_perp + (a_max + p_max) * dpsi) / dt
    return dpsi, du, jump[:, 2] / dt


def lag_after(
    controls: FloatArray, V_prev: FloatArray, lag0: FloatArray, tau: float, dt: float
) -> FloatArray:
    """Return the thrust lag's velocity error V - v (len(controls) + 1, 3), signed, just
    before each step's command (entry 0: ``lag0``), first order with ``tau`` (s): the
    command steps by V_l - V_(l-1) at each step start and the error decays as
    exp(-t / tau); m/s, m/s, rad/s."""
    decay = math.exp(-dt / tau) if tau > 0 else 0.0
    e = [float(v) for v in np.asarray(lag0, dtype=float)[:3]]
    prev = [float(v) for v in np.asarray(V_prev, dtype=float)[:3]]
    rows = [e]
    for V in np.asarray(controls, dtype=float).tolist():  # Python floats (lean), same sums
        e = [(e[0] + V[0] - prev[0]) * decay, (e[1] + V[1] - prev[1]) * decay,
             (e[2] + V[2] - prev[2]) * decay]  # fmt: skip
        rows.append(e)
        prev = V
    return np.array(rows).reshape(-1, 3)


@dataclass(frozen=True)
class Deviation:
    """Bounds along an open-loop sequence, per step j = 0..M: ``pos`` (M+1, 3) of
    |x_true - x_hat| in chi, y, z (m), ``psi`` (M+1,) of the heading (rad), ``other``
    (M+1, 4) the part from the sway, the heading error and the lag (m, m, m, rad): what
    the observer sees besides its own errors and the drift; ``radius`` (M+1,) the bound of
    the position deviation's norm (m), with the directed terms (sway along the starboard
    axis, the drift of the current's velocity vector, the surge's heading error and lag
    along the heading) added as norms rather than per axis."""

    pos: FloatArray
    psi: FloatArray
    other: FloatArray
    radius: FloatArray
    #: (M+1, 3) the thrust lag's velocity error before each step (:func:`lag_after`)
    lag: FloatArray = field(default_factory=lambda: np.zeros((1, 3)))


def deviation(
    states: FloatArray,
    controls: FloatArray,
    base: FloatArray,
    V_prev: FloatArray,
    lag0: FloatArray,
    s: BoundSettings,
) -> Deviation:
    """Return the deviation bounds of the true states from ``states`` (M+1, 4) under the
    open-loop ``controls`` (M, 3) (docs/math.md section 8.1).

    ``base`` (M+1, 4): the bound of what the initial errors (the filtered state's, the
    current estimate's) do to the prediction j steps ahead; ``V_prev`` the control applied
    in the step before, ``lag0`` the lag's velocity error then (signed, 3,). On top, per
    step l: the drift of the current, ``l drift``; the sway, at most
    ``s.sway min(1, (||x_hat_l - x_d|| + ||dev_l||) / s.sway_scale)`` along the starboard
    axis (chi and y); the surge's heading error ``|u_l| dt dpsi_l``. The lag's deficit up to
    step j is tau (lag0 + V_(j-1) - V_prev - e_j) exactly for a constant heading (e_j the
    lag before step j, :func:`lag_after`); in the chi-y plane the heading's turn over the
    interval adds tau (|lag0| + sum |V_l - V_(l-1)|) max |psi - psi_0|.
    """
    M = controls.shape[0]
    dt, tau, fade, sway_bar, drift_bar = s.dt, s.tau, s.sway_scale, s.sway, s.drift
    decay = math.exp(-dt / tau) if tau > 0 else 0.0
    # one pass on Python floats (lean: a few dozen numpy calls on (M + 1, 3) arrays cost
    # more than the arithmetic); the same operations in the same order as the array form
    U = np.asarray(controls, dtype=float).tolist()
    X = np.asarray(states, dtype=float)[: M + 1].tolist()
    B = np.asarray(base, dtype=float)[: M + 1].tolist()
    l0 = np.asarray(lag0, dtype=float)[:3].tolist()
    vp = np.asarray(V_prev, dtype=float)[:3].tolist()
    xd = s.x_d.tolist()

    def norm3(v: list[float]) -> float:
        return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])

    def err_of(x: list[float]) -> float:
        a, b, c, d = x[0] - xd[0], x[1] - xd[1], x[2] - xd[2], x[3] - xd[3]
        return math.sqrt(a * a + b * b + c * c + d * d)

    e = l0  # the lag before the step (lag_after)
    prev = vp
    # one row per step: pos (3), other (4), psi, radius, lag (3); one array at the end
    psi_j, rad_j = B[0][3] + 0.0, norm3(B[0])
    rows = [[B[0][0], B[0][1], B[0][2], 0.0, 0.0, 0.0, 0.0, psi_j, rad_j, *l0]]
    psi0, turn_max, cum, lag_abs = X[0][3], 0.0, 0.0, abs(l0[0])
    sway = yaw = 0.0
    for j in range(M):
        V = U[j]
        e = [(e[0] + V[0] - prev[0]) * decay, (e[1] + V[1] - prev[1]) * decay,
             (e[2] + V[2] - prev[2]) * decay]  # fmt: skip
        # the deficit tau |S - e| with S = lag0 + V_j - V_prev
        d0 = tau * abs(l0[0] + V[0] - vp[0] - e[0])
        d1 = tau * abs(l0[1] + V[1] - vp[1] - e[1])
        d2 = tau * abs(l0[2] + V[2] - vp[2] - e[2])
        cum += abs(V[0] - prev[0])
        prev = V
        psi_n = B[j + 1][3] + d2
        turn_max = max(turn_max, abs(X[j + 1][3] - psi0))
        lag_xy = d0 + tau * (lag_abs + cum) * (turn_max + psi_n)
        # the sway's scale depends on the radius before
        scale = 1.0 if fade <= 0 else min(1.0, (err_of(X[j]) + rad_j + psi_j) / fade)
        sway += sway_bar * scale
        yaw += abs(V[0]) * dt * psi_j
        xy = sway + yaw + lag_xy
        n = j + 1
        drift = n * (n - 1) / 2.0 * drift_bar
        b = B[j + 1]
        psi_j, rad_j = psi_n, norm3(b) + drift + xy + d1
        rows.append([b[0] + drift + xy, b[1] + drift + xy, b[2] + drift + d1,
                     xy, xy, d1, d2, psi_j, rad_j, *e])  # fmt: skip
    out = np.array(rows)
    return Deviation(out[:, 0:3], out[:, 7], out[:, 3:7], out[:, 8], out[:, 9:12])


def safe_steps(
    states: FloatArray,
    controls: FloatArray,
    base: FloatArray,
    V_prev: FloatArray,
    lag0: FloatArray,
    s: BoundSettings,
) -> int:
    """Return how many steps (0..len(controls)) of the open-loop ``controls`` from
    ``states[0]`` keep the true state in X under :func:`deviation`'s bound."""
    dev = deviation(states, controls, base, V_prev, lag0, s)
    rad = dev.radius[1:]
    g = np.array(state_constraints(states[1:].T, s.geo, rad, np, dev.psi[1:]))
    ok = np.logical_and.accumulate(np.min(g, axis=0) >= 0.0)
    return int(np.sum(ok))


def tightening(
    base: FloatArray, lag0: FloatArray, s: BoundSettings
) -> tuple[FloatArray, FloatArray]:
    """Return (rho (N,), dpsi (N,)) of the OCP's tightened sets X_j, j = 1..N (m, rad), for
    the initial errors' bound ``base`` (N+1, 4): :func:`common.constraints.tightening` with
    the bounds of ``s``."""
    return constraint_tightening(base, lag0, dt=s.dt, sway=s.sway, drift=s.drift, tau=s.tau,
                                 box=tuple(s.box))  # fmt: skip


@dataclass(frozen=True)
class Certificate:
    """The certificate of one trigger for the open-loop length ``d``, and per candidate
    d = 1..D the figures it came from.

    ``condition``: "decrease" (J(k_i + d) <= J - (1 - sigma) L_Q(d)), "ultimate"
    (J(k_i + d) <= J_ub), "partial" (sigma missed, a smaller decrease certified:
    J(k_i + d) <= J - (1 - fraction) L_Q(d) with fraction = I(d) / L_Q(d) in (sigma, 1)),
    or "none" (not certified; ``reason`` says why); J(k_i + d) is the cost of the plan
    applied at the next trigger. ``fraction``: I(d) / L_Q(d). Arrays (D,): ``increase``
    I(d), ``decrease`` L_Q(d), ``safe`` (the true states of steps 1..d in X), ``feasible``
    (the candidate at k_i + d can be applied: its first step safe, its inputs in (9));
    ``best``: the rule's d: the largest certified by "decrease" or "ultimate", else the
    one with the largest certified decrease L_Q(d) - I(d) > 0, 0 when none is.
    ``shift`` (D, 4) and ``jump`` (D, 4): the bounds of the observer's move at the next
    trigger the bound assumed (the update keeps them: its promise), ``scales`` times what
    the gains would do.
    """

    d: int
    condition: Condition
    fraction: float
    reason: str
    J: float = 0.0
    sigma: float = 0.5
    J_ub: float = 0.0
    increase: FloatArray = field(default_factory=lambda: np.zeros(0))
    decrease: FloatArray = field(default_factory=lambda: np.zeros(0))
    safe: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    feasible: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    best: int = 0
    shift: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    jump: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    #: (D,) the promise's size per d: the fraction of the next update's own gains that
    #: ``shift`` and ``jump`` allow (1: the gains themselves; less: the update is held to it)
    scales: FloatArray = field(default_factory=lambda: np.ones(0))

    @property
    def scale(self) -> float:
        """The promise's size of :attr:`d` (1.0 without a bound)."""
        return float(self.scales[self.d - 1]) if 1 <= self.d <= self.scales.size else 1.0

    def promise(self) -> tuple[FloatArray, FloatArray] | None:
        """Return (shift (4,), jump (4,)) the bound of :attr:`d` assumed, or None."""
        if not 1 <= self.d <= self.shift.shape[0]:
            return None
        return self.shift[self.d - 1], self.jump[self.d - 1]

    @property
    def certified(self) -> bool:
        """Whether a condition certified the trigger."""
        return self.condition != "none"

    def at(self, d: int) -> Certificate:
        """Return the certificate of the same trigger for open-loop length ``d`` (>= 1)."""
        if self.increase.size == 0 or not 1 <= d <= self.increase.size:
            return Certificate(d, "none", math.nan, f"no bound for d = {d}", self.J)
        i = d - 1
        inc, dec = float(self.increase[i]), float(self.decrease[i])
        frac = inc / dec if dec > 0 else math.inf
        ok = bool(self.safe[i] and self.feasible[i]) and math.isfinite(self.J)
        cond: Condition
        if ok and inc <= self.sigma * dec:
            cond, why = "decrease", "decrease certified"
        elif ok and self.J - dec + inc <= self.J_ub:
            cond, why = "ultimate", "stays in the ultimate set"
        elif ok and frac < 1.0:
            cond, why = "partial", f"sigma missed: I({d}) = {frac:.3f} L_Q({d})"
        elif not self.safe[i]:
            cond, why = "none", f"the deviation bound leaves X within {d} step(s)"
        elif not self.feasible[i]:
            cond, why = "none", f"the candidate at k_i + {d} is not certified feasible"
        else:
            cond, why = "none", f"no decrease certified: I({d}) = {frac:.3f} L_Q({d})"
        return Certificate(
            d,
            cond,
            frac,
            why,
            self.J,
            self.sigma,
            self.J_ub,
            self.increase,
            self.decrease,
            self.safe,
            self.feasible,
            self.best,
            self.shift,
            self.jump,
            self.scales,
        )

    def chosen(self) -> Certificate:
        """Return the certificate of the rule's choice :attr:`best` (d = 1 when none)."""
        return self.at(self.best or 1)


class Observer(Protocol):
    """What the certificate needs of the observer (:mod:`services.planner.disturbance`)."""

    def prediction_bound(self, j: npt.ArrayLike) -> FloatArray:
        """The bound (len(j), 4) of what the initial errors do j steps ahead."""
        ...

    def gains(
        self, steps: npt.ArrayLike, eta_now: npt.ArrayLike, w_det: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """The gains (K_p, K_c), each (..., 4), of an update ``steps`` steps from now."""
        ...


def _extended(
    states: FloatArray, controls: FloatArray, c: FloatArray, V_s: FloatArray, extra: int, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Return the plan continued by ``extra`` steps of h = V_s under the model with ``c``."""
    N = controls.shape[0]
    xs = np.empty((N + extra + 1, 4))
    xs[: N + 1] = states
    us = np.empty((N + extra, 3))
    us[:N], us[N:] = controls, V_s
    c0, c1, c2 = (float(v) for v in c[:3])
    x = xs[N].tolist()
    V = [float(v) for v in V_s[:3]]
    rows = []
    if V[2] == 0.0 and extra > 0:  # h holds the heading: the model's steps are constant
        psi = x[3] + V[2] * dt
        a0, a1, a2 = V[0] * math.cos(psi) * dt, V[0] * math.sin(psi) * dt, V[1] * dt
        chi, y, z = x[0], x[1], x[2]
        for _ in range(extra):  # (3) on Python floats (lean): the same arithmetic
            chi, y, z = chi + a0 + c0, y - a1 + c1, z + a2 + c2
            rows.append([chi, y, z, psi])
    for _ in range(extra - len(rows)):  # on Python floats (lean): the same arithmetic
        nxt = nominal_step(x, V, dt, math)
        x = [nxt[0] + c0, nxt[1] + c1, nxt[2] + c2, nxt[3]]
        rows.append(x)
    if rows:
        xs[N + 1 :] = rows
    return xs, us


@functools.lru_cache(maxsize=16)
def _grid(
    N: int, D: int, Q: bytes
) -> tuple[npt.NDArray[np.int_], npt.NDArray[np.int_], npt.NDArray[np.int_],
           npt.NDArray[np.int_], FloatArray]:  # fmt: skip
    """Return the index arrays of :func:`certify` for the horizon ``N`` and D candidates
    (computed once, read only): d = 1..D, the candidate's stages m = 0..N, their absolute
    indices d + m (D, N + 1), the tail steps (h = V_s) before each, and the stage weights
    W (N + 1, 4): diag Q (``Q`` as bytes) at stages 0..N-1, 0 at N (the terminal's P_f)."""
    d = np.arange(1, D + 1)
    m = np.arange(N + 1)
    idx = d[:, None] + m[None, :]
    tail = np.maximum(0, idx - N)
    W = np.zeros((N + 1, 4))
    W[:N] = np.frombuffer(Q, dtype=np.float64)
    for a in (d, m, idx, tail, W):
        a.flags.writeable = False
    return d, m, idx, tail, W


def certify(
    states: FloatArray,
    controls: FloatArray,
    J: float,
    c: FloatArray,
    psi_s: float,
    V_s: FloatArray,
    eta: FloatArray,
    observer: Observer,
    V_prev: FloatArray,
    lag0: FloatArray,
    d_max: int,
    s: BoundSettings,
    base: FloatArray | None = None,
    shift_decay_s: tuple[float, float, float] | None = None,
) -> Certificate:
    """Return the certificate of the plan (``states`` (N+1, 4), ``controls`` (N, 3), cost
    ``J`` with the current ``c`` (3,) m/step and the target heading ``psi_s`` and input
    ``V_s``), planned from the observer's state after a measurement with error bound
    ``eta`` (4,) (docs/math.md section 8).

    For each d = 1..d_max: safe(d) (the true states of steps 1..d in X), feasible(d) (the
    candidate's first step too, and its inputs in (9)), L_Q(d) and I(d), with the next
    measurement as good as this one; the chosen d is the largest with safe and feasible and
    (I(d) <= sigma L_Q(d) or J - L_Q(d) + I(d) <= J_ub); else the safe and feasible d with
    the largest certified decrease L_Q(d) - I(d) > 0 ("partial"); else d = 1, "none".
    I(d) includes the heading target's catch-up on the target of ``c`` (the gap, 8.3).
    When no d is certified with the next update's move at its gains' own size, the
    smaller promises ``s.promise_scales`` are tried in turn (the held promise, 8.4): the
    rule's d is then chosen at the largest that certifies some d, and the arrays of the
    rule's d and of d = 1 are those of the largest promise that certifies them
    (``Certificate.scales``).
    ``base``: the observer's :meth:`~Observer.prediction_bound` at j = 0, 1, ... when the
    caller has it already (at least D + 2 rows; computed here otherwise).
    ``shift_decay_s``: for analysis only (``bench/bench_certificate.py``), the bound a
    candidate with feedback would have: its start's shift decaying along the horizon with
    these time constants (s) in chi, y, z instead of persisting (inf: persisting); no
    such candidate is built, and the planner never passes it.
    """
    N = controls.shape[0]
    D = max(1, min(d_max, N - 1))
    dt = s.dt
    xs, us = _extended(states, controls, c, V_s, D, dt)
    geo = s.geo
    # safe(j): the true states of steps 1..j in X, j = 1..D + 1 (one step beyond d: the
    # candidate's first step, which the next trigger may apply whatever its solve does)
    if base is None or base.shape[0] < D + 2:
        base = observer.prediction_bound(np.arange(D + 2))
    dev = deviation(states[: D + 2], controls[: D + 1], base, V_prev, lag0, s)
    rad = dev.radius[1:]
    g = np.array(state_constraints(states[1 : D + 2].T, geo, rad, np, dev.psi[1:]))
    safe_all = np.logical_and.accumulate(np.min(g, axis=0) >= 0.0)  # (D + 1,)
    safe = safe_all[:D]
    d, m, idx, tail, W = _grid(N, D, s.Q.tobytes())
    # the next trigger: its innovation, the observer's update (the next measurement as good
    # as this one), the shift of the candidate's start and the current's jump
    nu = eta[:3][None, :] + dev.pos[1 : D + 1]  # (D, 3)
    nu_psi = eta[3] + dev.psi[1 : D + 1]  # (D,)
    Kp, Kc = observer.gains(d, eta, dev.other[1 : D + 1])  # (D, 4) each
    full_shift = Kp[:, :3] * nu  # the candidate's start moves by K_p nu
    full_jump = np.minimum(Kc[:, :3] * nu, s.max_jump)  # |c_next - c| per step
    full_shift_psi = Kp[:, 3] * nu_psi
    # the heading target's catch-up: psi_s is moved towards the target of the estimate by at
    # most max_turn_rate per step, so at the next trigger it may move by the gap left even
    # when the estimate does not (target_change)
    psi_free, _ = steady_target(c, float(s.x_d[3]), s.psi_range, s.c0, dt, s.box)
    gap = abs(psi_free - psi_s)
    x_s = np.array([*s.x_d[:3], psi_s])  # the target state
    # the candidate at k_i + d, stage m = 0..N at absolute index d + m
    u_abs = np.zeros(N + D + 1)  # sum_{l<i} |u_l| dt
    np.cumsum(np.abs(us[:, 0]) * dt, out=u_abs[1:])
    ex = xs - x_s  # nominal errors of the continued plan's stages
    e = ex[idx]  # those of the candidate's stages
    e_N = e[:, N, :]  # (D, 4), signed
    abs_e, abs_PfeN = np.abs(e), np.abs(e_N @ s.P_f)
    # the inputs in the horizon (stages d .. N-1) against the target's change (du_s, dw_s,
    # none in r): sum over the stages as suffix sums of |V_i - V_s|
    Ve = np.abs(us[:N, :2] - V_s[:2])  # (N, 2)
    suffix = np.cumsum(Ve[::-1], axis=0)[::-1][d]  # (D, 2): sum_{i >= d} |V_i - V_s|
    count = N - d
    # the nominal continuation: the tail's stage costs and terminal cost, minus E(e_N)
    Fq = np.sum(s.Q * ex * ex, axis=1)
    Ex = np.einsum("ja,ab,jb->j", ex, s.P_f, ex)
    F = Fq[:N] + np.sum(s.R * (controls - V_s) ** 2, axis=1)
    decrease = np.cumsum(F)[:D]
    tail_cost = np.cumsum(Fq[N : N + D]) + Ex[N + 1 : N + D + 1] - Ex[N]
    max_turn = s.max_turn_rate * d

    def bound_at(scale: float) -> tuple[FloatArray, BoolArray, FloatArray, FloatArray,
                                        FloatArray]:  # fmt: skip
        """Return (I(d), feasible(d), shift, shift_psi, jump) with the next update's move
        promised at ``scale`` times the gains' (docs/math.md 8.3)."""
        shift, shift_psi, jump = scale * full_shift, scale * full_shift_psi, scale * full_jump
        dpsi_s, du_s, dw_s = target_change(c, jump, float(s.x_d[3]), s.c0, dt, max_turn, gap)
        # the deviation of the candidate's stages (D, N + 1, 4): chi, y, z and the heading's
        # shift with the target's change
        dev_c = np.empty((D, N + 1, 4))
        shift_m = shift[:, None, :]  # the start's shift, the same at every stage (open loop)
        if shift_decay_s is not None:  # analysis only: decaying as a feedback's would
            tau_a = np.asarray(shift_decay_s, dtype=float)
            shift_m = shift_m * np.exp(-(m[:, None] * dt) / tau_a[None, :])[None]
        dev_c[..., :3] = shift_m + m[None, :, None] * jump[:, None, :]
        dev_c[..., :2] += (shift_psi[:, None] * (u_abs[idx] - u_abs[d][:, None]))[..., None]
        dev_c[..., :2] += (tail * (du_s[:, None] * dt))[..., None]
        dev_c[..., 2] += tail * (dw_s[:, None] * dt)
        dev_c[..., 3] = (shift_psi + dpsi_s)[:, None]
        inc_x = np.sum(W * (2 * abs_e * dev_c + dev_c * dev_c), axis=2)
        inc_u = s.R[0] * (2 * du_s * suffix[:, 0] + count * du_s * du_s)
        inc_u += s.R[1] * (2 * dw_s * suffix[:, 1] + count * dw_s * dw_s)
        # terminal: (e + dev)' P_f (e + dev) - e' P_f e <= 2 sum |P_f e| dev + dev' |P_f| dev
        dev_N = dev_c[:, N, :]  # (D, 4)
        inc_term = 2 * np.sum(abs_PfeN * dev_N, axis=1)
        inc_term += np.einsum("ja,ab,jb->j", dev_N, s.abs_P_f, dev_N)
        increase = tail_cost + np.sum(inc_x, axis=1) + inc_u + inc_term
        # feasible(d): the candidate at k_i + d can be applied: its first step keeps the
        # truth in X (safe(d + 1)) and its inputs, the tail's V_s of the next estimate too,
        # are in (9)
        box_ok = (np.abs(V_s[0]) + du_s <= s.box[0] + 1e-12) & (
            np.abs(V_s[1]) + dw_s <= s.box[1] + 1e-12
        )
        return increase, safe_all[1 : D + 1] & box_ok, shift, shift_psi, jump

    def certified_of(increase: FloatArray, feasible: BoolArray) -> tuple[BoolArray, BoolArray]:
        """Return per d (whether "decrease" or "ultimate" certifies it, whether any
        condition does: those or "partial")."""
        ok = safe & feasible
        strong = ok & ((increase <= s.sigma * decrease) | (J - decrease + increase <= s.J_ub))
        return strong, strong | (ok & (increase < decrease))

    def choice(increase: FloatArray, strong: BoolArray, any_: BoolArray) -> int:
        """Return the rule's d: the largest certified by "decrease" or "ultimate", else
        the one with the largest certified decrease L_Q(d) - I(d) > 0, else 0."""
        if strong.any():
            return int(np.flatnonzero(strong)[-1]) + 1
        if any_.any():
            return int(np.argmax(np.where(any_, decrease - increase, -np.inf))) + 1
        return 0

    # the promise at the gains' own size first; when no d is certified by any condition,
    # smaller promises (the next update held to a fraction of its gains, which any gain
    # allows, docs/math.md 7.4) make the candidate's shift smaller (8.4): the rule takes the
    # largest promise that certifies some d, and each d keeps the largest that certifies
    # it (what a policy that chooses another d is promised) until the rule's d and d = 1
    # (periodic's) have theirs (lean: the search stops there)
    increase, feasible, shift, shift_psi, jump = bound_at(1.0)
    scales = np.ones(D)
    strong, any_ = certified_of(increase, feasible)
    best = choice(increase, strong, any_) if math.isfinite(J) else 0
    if not (best and any_[0]) and math.isfinite(J) and s.promise_scales:
        taken = any_.copy()  # (bound_at's arrays are fresh: updated in place below)
        for scale in s.promise_scales:
            inc_s, feas_s, sh_s, shp_s, jp_s = bound_at(scale)
            strong_s, any_s = certified_of(inc_s, feas_s)
            if not best:
                best = choice(inc_s, strong_s, any_s)
            new = any_s & ~taken
            increase[new], feasible[new], scales[new] = inc_s[new], feas_s[new], scale
            shift[new], shift_psi[new], jump[new] = sh_s[new], shp_s[new], jp_s[new]
            taken |= new
            if best and taken[0]:
                break
    promise_shift = np.concatenate([shift, shift_psi[:, None]], axis=1)
    promise_jump = np.concatenate([jump, np.zeros((D, 1))], axis=1)
    full = Certificate(best or 1, "none", 0.0, "", J, s.sigma, s.J_ub, increase, decrease, safe,
                       feasible, best, promise_shift, promise_jump, scales)  # fmt: skip
    return full.chosen()
