"""The planner's decisions around each solve, shared by the service and the one-process loop.

Owns :class:`TriggerDecisions`, the pure part of a trigger (no Zenoh, no clock read: times
and the mission clock are passed in):

- the controls in flight (the open-loop part of the last plan) and the prediction of the
  state at a step (:meth:`~TriggerDecisions.control_at`, :meth:`~TriggerDecisions.predicted_at`);
- :meth:`~TriggerDecisions.advance`: a state measured from a frame taken at one time,
  predicted by the model (3) with the current estimate to the start of the plan's first
  step with the controls in flight (the wake lead, a camera stream's frame age);
- :meth:`~TriggerDecisions.error_bound`: the bound of that state's error per axis, from
  the covariance of vision's Estimate (``trigger.n_sigma`` standard deviations) and what
  the advance may add, for the certificate (docs/math.md section 8);
- the jump gate, :meth:`~TriggerDecisions.judge`: an estimate farther from the last plan's
  prediction than Lemma 2's rho_j + ``planner.jump_gate_m`` (position) or
  ``planner.jump_gate_rad`` (heading) is measured again, up to ``planner.max_jump_rejects``
  times in a row; then it is trusted and the planner starts afresh;
- :meth:`~TriggerDecisions.retry_step`: after a wake that gave no usable estimate, the next
  one comes after the failed step and no sooner than ``planner.retry_period_s``;
- the Plan message of a solve, built once here for every consumer
  (:meth:`~TriggerDecisions.plan_message`): the open-loop controls clamped to the box (9),
  their predicted states, ``k_start``, ``dt``, ``d_i``, trimmed when it is late, the
  condition that certified it and the current estimate.

``services.planner.service`` (the process, wall time) and ``seaservo.loop.mission`` (one
process, mission time) run the same object.
"""

from __future__ import annotations

import logging
import math
from typing import Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from common.clock import StepClock
from common.config import Config
from common.messages import Plan
from common.model import constants_from_config, deviation_bounds, nominal_step
from services.planner.core import Planner, PlanResult

__all__ = ["Judgement", "TriggerDecisions", "measurement_bound"]

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("seaservo.planner.decisions")


def measurement_bound(covariance: npt.ArrayLike, n_sigma: float) -> FloatArray:
    """Return the error bound (4,) of a measured state [chi, y, z, psi] (m, m, m, rad):
    ``n_sigma`` standard deviations per axis of ``covariance`` (the 4 variances or the 4x4
    matrix of an Estimate; empty: an exact measurement, the bound is 0)."""
    cov = np.asarray(covariance, dtype=float).ravel()
    if cov.size == 0:
        return np.zeros(4)
    var = cov if cov.size == 4 else cov.reshape(4, 4).diagonal()
    return n_sigma * np.sqrt(np.maximum(var, 0.0))


class Judgement(NamedTuple):
    """The jump gate's word on an estimate: ``verdict`` "plan" (consistent, or no
    prediction to judge it by), "remeasure" (rejected: measure again) or "afresh" (rejected
    too often in a row: trusted, the planner was reset); ``reason`` when rejected."""

    verdict: Literal["plan", "remeasure", "afresh"]
    reason: str = ""


class TriggerDecisions:
    """The decisions of the planner's triggers over one :class:`Planner` (see the module
    docstring). ``last`` is the last plan made, ``plan_id`` the id the next published plan
    gets, ``jump_rejects`` the estimates rejected in a row, ``failed_wakes`` the wakes in a
    row that gave no plan."""

    def __init__(self, cfg: Config, planner: Planner) -> None:
        self.cfg = cfg
        self.planner = planner
        self.dt = planner.ocp.dt
        self.box = np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar])
        consts = constants_from_config(cfg)
        self._w_bar, self._L_f = consts.w_bar_total, consts.L_f_tight
        self.last: PlanResult | None = None
        self.plan_id = 0
        self.jump_rejects = 0
        self.failed_wakes = 0

    # -- the last plan -----------------------------------------------------------------

    def control_at(self, j: int) -> FloatArray:
        """Return the control applied during step ``j``: the open-loop part of the last
        plan, or zero (neutral) outside it; [u, w, r] in m/s, m/s, rad/s."""
        last = self.last
        if last is not None and last.k_start <= j < last.k_start + last.d:
            return np.asarray(last.controls[j - last.k_start], dtype=float)
        return np.zeros(3)

    def predicted_at(self, k: int) -> list[float]:
        """Return the last plan's prediction of the state at step ``k`` (G, m, rad), or []
        when the last plan does not reach that far (vision then searches the whole frame)."""
        last = self.last
        if last is not None and 0 <= k - last.k_start < last.states.shape[0]:
            return [float(v) for v in last.states[k - last.k_start]]
        return []

    def advance(self, x: FloatArray, t_from: float, t_to: float, clock: StepClock) -> FloatArray:
        """Return the state at ``t_to`` from ``x`` measured at ``t_from`` (s on ``clock``)
        under the controls in flight, by the model (3) plus the current estimate (its
        displacement per step, pro rata); ``x`` itself when ``t_to <= t_from``."""
        last = self.last
        c = np.zeros(4) if last is None else np.concatenate([last.current, [0.0]])
        t = t_from
        while t < t_to - 1e-9:
            j = clock.step_at(t)
            t_next = min(t_to, clock.time_of(j + 1))
            h = t_next - t
            x = np.asarray(nominal_step(x, self.control_at(j), h), dtype=float) + c * h / self.dt
            t = t_next
        return x

    def error_bound(self, covariance: npt.ArrayLike, t_from: float = 0.0,
                    t_to: float = 0.0) -> FloatArray:  # fmt: skip
        """Return the error bound (4,) of a state measured with ``covariance`` (an
        Estimate's) at ``t_from`` and advanced to ``t_to`` (s): ``trigger.n_sigma``
        standard deviations, plus over the advance the current's residual bound and the
        sway bound in position, and the heading the controls in flight make of a heading
        error (m, m, m, rad)."""
        eta = measurement_bound(covariance, self.cfg.trigger.n_sigma)
        frac = max(0.0, t_to - t_from) / self.dt
        if frac > 0:
            last = self.last
            eps = (
                np.full(3, self.cfg.disturbance.current_bar * self.dt)
                if last is None
                else last.current_bound
            )
            sway = self.cfg.disturbance.sway_bar * self.dt
            u = self.cfg.limits.u_bar * self.dt
            eta[:3] += frac * (eps + np.array([sway, sway, 0.0]))
            eta[:2] += frac * u * eta[3]
        return eta

    # -- the jump gate -----------------------------------------------------------------

    def implausible(self, x_meas: FloatArray, k: int) -> str | None:
        """Return why the measured state ``x_meas`` (G, m and rad) at step ``k`` is not
        consistent with the last plan's prediction, or None when it is (or there is none).

        The prediction is the last plan's state at ``k`` (its last open-loop state once the
        plan has run out: the actuator then holds neutral). The position may deviate by
        Lemma 2's rho_j (sway and current over the j steps since the measurement the plan
        came from) plus ``planner.jump_gate_m`` (vision noise, thrust lag), the heading by
        ``planner.jump_gate_rad``.
        """
        last = self.last
        if last is None or k < last.k_start:
            return None
        j = k - last.k_start
        x_pred = last.states[min(j, last.d, last.states.shape[0] - 1)]
        p = self.cfg.planner
        rho = float(deviation_bounds(self._w_bar, self._L_f, min(j, 200))[-1])
        dpos = float(np.linalg.norm(x_meas[:3] - x_pred[:3]))
        dpsi = abs(math.remainder(float(x_meas[3] - x_pred[3]), 2.0 * math.pi))
        if dpos > rho + p.jump_gate_m:
            return f"position {dpos:.3f} m from the prediction, gate {rho + p.jump_gate_m:.3f} m"
        if dpsi > p.jump_gate_rad:
            return f"heading {dpsi:.3f} rad from the prediction, gate {p.jump_gate_rad:.3f} rad"
        return None

    def judge(self, x_meas: FloatArray, k: int) -> Judgement:
        """Return the jump gate's verdict on ``x_meas`` at step ``k`` and keep count: a
        consistent estimate clears the count; a rejected one is measured again up to
        ``planner.max_jump_rejects`` times in a row, then trusted with the planner reset
        (the prediction is then the suspect)."""
        why = self.implausible(x_meas, k)
        if why is None:
            self.jump_rejects = 0
            return Judgement("plan")
        self.jump_rejects += 1
        if self.jump_rejects <= self.cfg.planner.max_jump_rejects:
            return Judgement("remeasure", why)
        self.reset()
        return Judgement("afresh", why)

    # -- plans ---------------------------------------------------------------------------

    def plan(self, x_meas: FloatArray, k: int, error_bound: FloatArray | None = None) -> PlanResult:
        """Solve from ``x_meas`` at step ``k`` whose error is bounded by ``error_bound``
        (:meth:`error_bound`; None: exact) (``Planner.plan``) and keep it as the last plan;
        return it."""
        result = self.planner.plan(x_meas, k, error_bound)
        self.last = result
        return result

    def plan_message(
        self,
        result: PlanResult,
        k_measured: int,
        stamp: float,
        skip: int = 0,
        *,
        t_start: float = -1.0,
    ) -> Plan:
        """Return the Plan message of ``result``: its d_i open-loop controls (clamped to the
        input box (9), m/s and rad/s), their d_i + 1 predicted states, ``k_start``, ``dt``
        (s), the id :attr:`plan_id`; with ``skip`` > 0 (0 <= skip < d_i) the first ``skip``
        steps are left out (a plan ready after its first step began). ``stamp`` (s) is the
        sender's clock, ``k_measured`` the step of the measurement, ``t_start`` the start of
        the plan's first step on the sender's clock (-1: not stated, the one-process loop).

        Raises ValueError when the plan fails the message checks (e.g. a non-finite value).
        """
        d = result.d
        controls = np.clip(result.open_loop_controls[skip:], -self.box, self.box)
        cert = result.certificate
        fraction = -1.0
        if cert is not None and math.isfinite(cert.fraction):
            fraction = float(min(max(cert.fraction, -1e6), 1e6))
        return Plan(
            stamp=stamp,
            k=max(-1, k_measured),
            plan_id=self.plan_id,
            k_start=result.k_start + skip,
            dt=self.dt,
            controls=controls.tolist(),
            states=result.states[skip : d + 1].tolist(),
            d_i=d - skip,
            solve_ms=max(0.0, result.solve_ms),
            status=result.status,  # type: ignore[arg-type]  # optimal/suboptimal/fallback/hold
            J=max(0.0, result.cost),
            t_start=t_start,
            certificate=cert.condition if cert is not None else "",
            certificate_fraction=fraction,
            certificate_promise=cert.scale if cert is not None else 1.0,
            current=[float(v) for v in result.current / self.dt],
        )

    def published(self) -> None:
        """Note that the plan message of :attr:`plan_id` went out: the next gets a new id,
        and the wakes that failed before it are forgotten."""
        self.plan_id += 1
        self.failed_wakes = 0

    def retry_step(
        self, k: int, t_wake: float, t_now: float, clock: StepClock, lead_s: float
    ) -> int:
        """Return the step of the next wake after the failed wake of step ``k`` sent at
        ``t_wake`` (s on ``clock``; ``t_now`` now): after ``k`` and after now, no sooner
        than ``planner.retry_period_s`` after ``t_wake``, waking ``lead_s`` before it."""
        t_min = max(t_wake + self.cfg.planner.retry_period_s, t_now)
        k_min = math.ceil((t_min + lead_s - clock.t0) / clock.dt - 1e-9)
        return max(k + 1, k_min)

    def reset(self) -> None:
        """Forget the last plan (its prediction is void: a vehicle engaged again, an
        estimate trusted after too many rejections) and restart the planner's warm start."""
        self.planner.reset()
        self.last = None
        self.jump_rejects = 0
