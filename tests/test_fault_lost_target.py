"""Fault tolerance, the target lost from view (docs/failure-modes.md), on the distributed
system: simplant hides the target (``simplant.occlusions``) for 4 s and then for good.

The planner must never plan from a stale estimate: no plan comes from a frame taken while
the target was hidden; once the open-loop controls in flight run out the actuator sends
neutral (the hold); vision is retried at a bounded rate (``planner.retry_period_s`` after
each failed wake of ``planner.estimate_timeout_s``); planning resumes when the target
returns, and Health raises the alarm when it does not.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from common.config import default_config
from seaservo.demo import DistributedRun, run_distributed

#: mission-time windows (s): hidden for 4 s, longer than the longest open-loop run
#: ((mpc.N - 1) dt = 2.85 s: a plan made just before could otherwise fly through it, and
#: there would be no hold to see), visible again, then hidden for good
SHORT = (8.0, 12.0)
FOREVER = (15.0, 1e6)
DURATION = 21.0


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, DistributedRun]:
    out: Path = tmp_path_factory.mktemp("lost_target")
    rec = DistributedRun()
    table = {"simplant": {"occlusions": [list(SHORT), list(FOREVER)]}}
    summary = run_distributed(
        table, out, "selftriggered", duration_s=DURATION, startup_s=8.0, recording=False,
        record=rec,
    )  # fmt: skip
    return summary, rec


def _hidden(t: float) -> bool:
    return any(a <= t < b for a, b in (SHORT, FOREVER))


def test_no_plan_from_a_frame_without_the_target(run: tuple[dict, DistributedRun]) -> None:
    summary, rec = run
    t0 = summary["t0"]
    ok = [e for e in rec.estimates if e.ok]
    assert ok, "no estimate at all"
    assert not [e for e in ok if _hidden(e.frame_stamp - t0)]
    frame_of = {e.wake_id: e.frame_stamp - t0 for e in ok}
    waking = sorted((p.stamp, p.wake_id) for p in rec.power if p.state == "awake")
    for plan in rec.plans:  # each plan comes from an ok estimate of a visible frame
        wakes = [w for s, w in waking if s <= plan.stamp]
        assert wakes and wakes[-1] in frame_of, plan
        assert not _hidden(frame_of[wakes[-1]])
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]


def test_vehicle_held_neutral_while_the_target_is_hidden(
    run: tuple[dict, DistributedRun],
) -> None:
    _summary, rec = run
    dt = default_config().scenario.dt
    # The last plan made before each occlusion: after its open-loop part, only neutral.
    for a, b in (SHORT, (FOREVER[0], DURATION)):
        before = [p for p in rec.plans if p.k_start * dt < a + 0.5]
        assert before
        end_k = max(p.k_start + p.d_i for p in before)
        hold = [c for k, c in rec.commands.items() if end_k <= k and k * dt < b - 0.3]
        first_new = min((p.k_start for p in rec.plans if p.k_start >= end_k), default=None)
        hold = [c for c in hold if first_new is None or c.k < first_new]
        assert hold, (a, b, end_k)
        assert all(c.neutral and c.u == c.w == c.r == 0.0 for c in hold), hold[:3]
        assert {c.reason for c in hold} <= {"underrun"}


def test_vision_retried_at_a_bounded_rate(run: tuple[dict, DistributedRun]) -> None:
    summary, rec = run
    t0 = summary["t0"]
    p = default_config().planner
    wakes = sorted(m.stamp - t0 for m in rec.power if m.state == "awake")
    hidden = [t for t in wakes if FOREVER[0] + 0.5 <= t < DURATION]
    span = DURATION - FOREVER[0] - 0.5
    # at least one retry a second, at most one per retry period
    assert len(hidden) >= span, hidden
    assert len(hidden) <= span / p.retry_period_s + 1, hidden
    gaps = [b - a for a, b in itertools.pairwise(hidden)]
    assert min(gaps) >= p.retry_period_s - 0.02, gaps
    print(
        f"retries while lost: {len(hidden)} in {span:.1f} s, gaps {min(gaps):.3f}-{max(gaps):.3f} s"
    )


def test_planning_resumes_when_the_target_returns(run: tuple[dict, DistributedRun]) -> None:
    summary, rec = run
    dt = default_config().scenario.dt
    after = sorted(p.k_start * dt for p in rec.plans if SHORT[1] <= p.k_start * dt < FOREVER[0])
    assert after, "no plan after the target came back"
    print(f"first plan {after[0] - SHORT[1]:.2f} s after the target returned")
    assert after[0] - SHORT[1] <= 1.5
    assert summary["max_state_violation"] == 0.0 and summary["max_input_violation"] == 0.0


def test_health_alarm_when_the_target_is_lost_for_good(
    run: tuple[dict, DistributedRun],
) -> None:
    _summary, rec = run
    health = rec.health["planner"]
    assert any("no estimate" in a for a in health.alarms), health
    assert (
        health.counters.get("estimates_not_ok", 0) + health.counters.get("estimate_timeouts", 0)
        >= 10
    )
