"""The actuator's plan buffer: which plans it takes, which control applies at which step,
and that it runs out where the plan ends."""

from __future__ import annotations

import math

import pytest

from common.messages import Plan
from services.actuator.buffer import PlanBuffer

DT = 0.15
BOX = (0.2, 0.3, 0.3)


def plan(k_start: int, controls: list[list[float]], plan_id: int = 1, dt: float = DT) -> Plan:
    return Plan(
        stamp=0.0, k=max(k_start - 1, 0), plan_id=plan_id, k_start=k_start, dt=dt,
        controls=controls, d_i=len(controls), solve_ms=1.0, status="optimal", J=0.1,
    )  # fmt: skip


def buffer() -> PlanBuffer:
    return PlanBuffer(DT, *BOX, tolerance=1e-6)


def test_controls_apply_from_k_start_and_the_buffer_runs_out_at_the_end() -> None:
    buf = buffer()
    assert buf.accept(plan(10, [[0.1, 0.0, 0.0], [0.2, 0.1, -0.1]]), now_k=9)
    assert buf.control_at(9) is None
    assert buf.control_at(10) == (0.1, 0.0, 0.0)
    assert buf.control_at(11) == (0.2, 0.1, -0.1)
    assert buf.plan_id_at(11) == 1
    assert buf.control_at(12) is None and buf.plan_id_at(12) == -1
    assert buf.last_step() == 11


def test_plan_for_past_steps_is_rejected_and_the_buffer_is_unchanged() -> None:
    buf = buffer()
    assert buf.accept(plan(5, [[0.1, 0.0, 0.0]] * 4), now_k=5)
    assert not buf.accept(plan(4, [[-0.1, 0.0, 0.0]] * 4, plan_id=2), now_k=5)
    assert buf.last_rejection is not None and buf.last_rejection.kind == "past"
    assert buf.control_at(6) == (0.1, 0.0, 0.0)
    assert buf.rejected == 1 and buf.accepted == 1


def test_newer_plan_replaces_the_older_from_its_k_start_on() -> None:
    buf = buffer()
    assert buf.accept(plan(0, [[0.1, 0.0, 0.0]] * 10, plan_id=1), now_k=0)
    assert buf.accept(plan(4, [[-0.1, 0.0, 0.0]] * 2, plan_id=2), now_k=2)
    assert buf.control_at(1) is None  # before now_k: forgotten
    assert buf.control_at(3) == (0.1, 0.0, 0.0) and buf.plan_id_at(3) == 1
    assert buf.control_at(4) == (-0.1, 0.0, 0.0) and buf.plan_id_at(5) == 2
    assert buf.control_at(6) is None  # the old plan's tail is gone too


@pytest.mark.parametrize(
    "bad",
    [[0.2001, 0.0, 0.0], [0.0, -0.31, 0.0], [0.0, 0.0, 0.5], [math.nan, 0.0, 0.0],
     [0.0, math.inf, 0.0]],
)  # fmt: skip
def test_out_of_box_or_nonfinite_control_rejects_the_whole_plan(bad: list[float]) -> None:
    buf = buffer()
    assert buf.accept(plan(0, [[0.05, 0.0, 0.0]] * 3), now_k=0)
    p = plan(1, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], plan_id=2)
    p.controls[1] = bad  # a Plan refuses NaN when built or decoded; the buffer checks again
    assert not buf.accept(p, now_k=0)
    assert buf.last_rejection is not None
    assert buf.last_rejection.kind == ("box" if all(map(math.isfinite, bad)) else "nonfinite")
    assert buf.control_at(2) == (0.05, 0.0, 0.0)


def test_control_within_the_tolerance_is_clamped_to_the_box() -> None:
    buf = buffer()
    assert buf.accept(plan(0, [[0.2 + 5e-7, -0.3 - 5e-7, 0.3]]), now_k=0)
    assert buf.control_at(0) == (0.2, -0.3, 0.3)


def test_plan_with_another_dt_is_rejected() -> None:
    buf = buffer()
    assert not buf.accept(plan(0, [[0.0, 0.0, 0.0]], dt=0.1), now_k=0)
    assert buf.last_rejection is not None and buf.last_rejection.kind == "dt"
    assert len(buf) == 0


def test_clear_and_forget_before_drop_controls() -> None:
    buf = buffer()
    assert buf.accept(plan(0, [[0.1, 0.0, 0.0]] * 5), now_k=0)
    buf.forget_before(3)
    assert buf.control_at(2) is None and buf.control_at(3) == (0.1, 0.0, 0.0)
    buf.clear()
    assert buf.control_at(3) is None and buf.last_step() is None
