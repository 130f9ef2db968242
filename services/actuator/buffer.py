"""The actuator's plan buffer: which control applies at which step.

Owns the rules by which a :class:`common.messages.Plan` is taken or refused, and the
merge of a newer plan into the controls still pending. Pure: no I/O, no clock, no
threads (the service calls it from its one loop).

Rules of :meth:`PlanBuffer.accept`:

- ``dt`` must equal the mission's ``dt`` (to 1e-9 s);
- ``k_start`` must not lie before the current step ``now_k`` (a plan for past steps is
  stale: the vehicle moved on without it);
- every control must be finite and inside the input box (9) up to ``tolerance``; a
  control accepted within the tolerance is stored clamped to the box, so nothing out of
  range ever leaves the buffer;
- an accepted plan replaces what was buffered from its ``k_start`` on (controls of an
  older plan for steps before ``k_start`` stay); steps before ``now_k`` are forgotten.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.messages import Command, Plan

__all__ = ["Control", "PlanBuffer", "Rejection", "command_message"]

Control = tuple[float, float, float]
"""One control (u m/s, w m/s, r rad/s)."""


@dataclass(frozen=True, slots=True)
class Rejection:
    """Why the last refused plan was refused: ``kind`` ("dt", "past", "nonfinite",
    "box") and a human-readable ``detail``."""

    kind: str
    detail: str


def _clamp(value: float, bound: float) -> float:
    return -bound if value < -bound else bound if value > bound else value


class PlanBuffer:
    """The controls still to apply, by step, with the plan each came from.

    ``dt`` is the mission's sampling period (s), ``u_bar``, ``w_bar``, ``r_bar`` the
    input box (9) (m/s, m/s, rad/s), ``tolerance`` the amount (same units) a control may
    exceed it and still be accepted (then clamped).
    """

    def __init__(
        self, dt: float, u_bar: float, w_bar: float, r_bar: float, tolerance: float = 1e-6
    ) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0, got {dt}")
        bounds = (u_bar, w_bar, r_bar)
        if not all(math.isfinite(b) and b > 0 for b in bounds):
            raise ValueError(f"input box must be positive, got {bounds}")
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance must be >= 0, got {tolerance}")
        self.dt = dt
        self.bounds = bounds
        self.tolerance = tolerance
        self._controls: dict[int, tuple[float, float, float, int]] = {}
        self.last_rejection: Rejection | None = None
        self.accepted = 0
        self.rejected = 0

    def _refuse(self, kind: str, detail: str) -> bool:
        self.last_rejection = Rejection(kind, detail)
        self.rejected += 1
        return False

    def check(self, plan: Plan, now_k: int) -> Rejection | None:
        """Return why :meth:`accept` would refuse ``plan`` at current step ``now_k``, or
        None when it would take it (nothing changes)."""
        if not math.isclose(plan.dt, self.dt, rel_tol=0.0, abs_tol=1e-9):
            return Rejection("dt", f"plan dt {plan.dt} s, mission dt {self.dt} s")
        if plan.k_start < now_k:
            return Rejection("past", f"k_start {plan.k_start} < current step {now_k}")
        tol = self.tolerance
        ub, wb, rb = self.bounds
        for j, control in enumerate(plan.controls):
            if len(control) != 3 or not all(math.isfinite(c) for c in control):
                return Rejection("nonfinite", f"controls[{j}] = {control!r}")
            u, w, r = control
            if abs(u) > ub + tol or abs(w) > wb + tol or abs(r) > rb + tol:
                return Rejection("box", f"controls[{j}] = {control!r} outside the box (9)")
        return None

    def accept(self, plan: Plan, now_k: int) -> bool:
        """Merge ``plan`` into the buffer at current step ``now_k``; return True if taken.

        On False, :attr:`last_rejection` says why and the buffer is unchanged.
        """
        rejection = self.check(plan, now_k)
        if rejection is not None:
            return self._refuse(rejection.kind, rejection.detail)
        ub, wb, rb = self.bounds
        clamped = [
            (_clamp(u, ub), _clamp(w, wb), _clamp(r, rb), plan.plan_id) for u, w, r in plan.controls
        ]
        self._controls = {k: c for k, c in self._controls.items() if now_k <= k < plan.k_start}
        for j, entry in enumerate(clamped):
            self._controls[plan.k_start + j] = entry
        self.last_rejection = None
        self.accepted += 1
        return True

    def control_at(self, k: int) -> Control | None:
        """Return the control (u, w, r) (m/s, m/s, rad/s) of step ``k``; None = ran out."""
        entry = self._controls.get(k)
        return None if entry is None else entry[:3]

    def plan_id_at(self, k: int) -> int:
        """Return the id of the plan the control of step ``k`` comes from (-1: none)."""
        entry = self._controls.get(k)
        return -1 if entry is None else entry[3]

    def forget_before(self, k: int) -> None:
        """Drop the controls of steps before ``k`` (they can no longer be applied)."""
        if self._controls and min(self._controls) < k:
            self._controls = {s: c for s, c in self._controls.items() if s >= k}

    def clear(self) -> None:
        """Drop every buffered control (e.g. when the planner vanished)."""
        self._controls.clear()

    def last_step(self) -> int | None:
        """Return the last step with a buffered control, None when empty."""
        return max(self._controls) if self._controls else None

    def __len__(self) -> int:
        return len(self._controls)


def command_message(
    k: int,
    sent: Control,
    *,
    neutral: bool,
    plan_id: int,
    reason: str,
    mode: str,
    stamp: float,
) -> Command:
    """Return the :class:`common.messages.Command` of what was sent during step ``k``:
    ``sent`` (u m/s, w m/s, r rad/s; zero when ``neutral``), the plan it came from (-1
    none), the ``reason`` ("plan", "underrun", "no_plan", ...), the MAVLink ``mode``
    ("guided" or "manual"), built at ``stamp`` (s, the sender's clock). The one place the
    actuator and the one-process loop build it."""
    u, w, r = (0.0, 0.0, 0.0) if neutral else sent
    return Command(
        stamp=stamp,
        k=max(k, -1),
        u=u,
        w=w,
        r=r,
        mode="guided" if mode == "guided" else "manual",
        neutral=neutral,
        plan_id=plan_id,
        reason=reason,
    )
