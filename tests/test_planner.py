"""The OCP, the (15) fallback and the trigger policies."""

from __future__ import annotations

import dataclasses
import math
import shutil

import msgspec
import numpy as np
import pytest

from common.config import TRIGGER_POLICIES, ConfigError, default_config
from common.constraints import state_constraints
from common.model import Constants, constants_from_config, rollout
from services.planner.certificate import Certificate
from services.planner.codegen import compiler
from services.planner.core import Planner, rollout_with
from services.planner.ocp import OcpSolution
from services.planner.trigger import (
    POLICIES,
    LipschitzPolicy,
    PaperPolicy,
    SelfTriggeredPolicy,
    TriggerContext,
    make_policy,
    paper_condition_19,
    selftriggered_bound,
    selftriggered_bounds,
)
from services.simplant.plant import Plant

CFG = default_config()


def test_plan_stays_inside_the_tightened_sets_and_the_input_box() -> None:
    planner = Planner(CFG, policy="periodic")
    res = planner.plan(np.array(CFG.scenario.x_in), 0)
    assert res.status == "optimal"
    rho = planner.ocp.rho
    for j in range(1, planner.N + 1):
        g = state_constraints(res.states[j], planner.ocp.geo, rho[j])
        assert min(g) >= -1e-6, (j, g)
    assert np.all(np.abs(res.controls) <= planner.ocp.bounds + 1e-12)
    # the predictions are the nominal rollout of the controls
    assert np.allclose(
        res.states, rollout(CFG.scenario.x_in, res.controls, CFG.scenario.dt), atol=1e-6
    )


def _failed(*_: object, **__: object) -> OcpSolution:
    return OcpSolution(np.zeros((20, 3)), np.zeros((21, 4)), math.inf, False, "forced", 0.1, 0)


def test_forced_solver_failure_yields_the_shifted_plan_of_15(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    planner = Planner(CFG, policy="selftriggered")
    first = planner.plan(np.array(CFG.scenario.x_in), 0)
    assert first.status == "optimal"
    monkeypatch.setattr(planner.ocp, "solve", _failed)
    x3 = planner.predicted_at(3)  # where the plan left the vehicle (then neutral), exactly
    assert x3 is not None
    res = planner.plan(x3, 3)
    assert res.status == "fallback"
    assert res.d == 1  # re-solve at the next step from a fresh measurement
    assert np.allclose(res.controls[:-3], first.controls[3:])  # V*(k+j | k-m), shifted
    assert np.allclose(res.controls[-3:], res.target)  # completed by h(x) = V_s
    assert np.allclose(res.states, rollout_with(x3, res.controls, res.current, CFG.scenario.dt))


@pytest.mark.parametrize("codegen", [False, True])
def test_solver_exception_never_reaches_the_loop(
    monkeypatch: pytest.MonkeyPatch, codegen: bool
) -> None:
    if codegen and shutil.which(compiler()) is None:
        pytest.skip("no C compiler: the generated solver cannot be built")
    cfg = msgspec.structs.replace(CFG, mpc=msgspec.structs.replace(CFG.mpc, codegen=codegen))
    planner = Planner(cfg, policy="periodic")
    assert planner.ocp.codegen is codegen

    def boom(*_: object, **__: object) -> None:
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(planner.ocp, "_solver", boom)
    if planner.ocp._generated is not None:  # the solver generated to C (mpc.codegen)
        monkeypatch.setattr(planner.ocp._generated, "solve", boom)
    res = planner.plan(np.array(CFG.scenario.x_in), 0)
    assert res.status == "hold"  # no previous plan: zero velocity
    assert np.allclose(res.controls, 0.0)
    assert "solver crashed" in res.solver_status


def test_repeated_failures_raise_an_alarm(monkeypatch: pytest.MonkeyPatch) -> None:
    planner = Planner(CFG, policy="periodic")
    planner.plan(np.array(CFG.scenario.x_in), 0)
    monkeypatch.setattr(planner.ocp, "solve", _failed)
    results = [planner.plan(np.array(CFG.scenario.x_in), k) for k in range(1, 7)]
    assert results[3].alarms == ()
    assert results[4].alarms and "consecutive solver failures" in results[4].alarms[0]
    # the (15) fallback until then, neutral (a zero "hold" plan of one step) from then on
    assert [r.status for r in results[:4]] == ["fallback"] * 4
    for r in results[4:]:
        assert r.status == "hold" and r.d == 1
        assert np.allclose(r.controls, 0.0)
        assert "neutral" in r.alarms[0]


def _ctx(
    errors: np.ndarray,
    controls: np.ndarray,
    consts: Constants,
    cost: float = 1.0,
    d_max: int = 4,
    level: float = 0.0,
) -> TriggerContext:
    return TriggerContext(
        errors=errors,
        controls=controls,
        cost=cost,
        Q=np.array(CFG.cost.Q),
        R=np.array(CFG.cost.R),
        P=np.array(CFG.cost.P),
        consts=consts,
        sigma=0.5,
        d_max=d_max,
        ultimate_level=level,
    )


def test_condition_19_at_hand_computed_values() -> None:
    consts = Constants(
        "paper", L_f=2.0, L_F=3.0, L_E=5.0, L_f_tight=1.0, w_bar_total=0.01, q_min=0.1
    )
    N = 5
    errors = np.zeros((N + 1, 4))
    errors[:, 0] = [1.0, 0.8, 0.6, 0.4, 0.2, 0.0]  # ||e_i|| = these
    ctx = _ctx(errors, np.zeros((N, 3)), consts)
    # d = 2: left = (5 * 2^3 + 3 * (1 + 2 + 4)) * 0.01 = 0.61; right = 0.5*0.1*(0.8+0.6)
    left, right = paper_condition_19(ctx, 2)
    assert math.isclose(left, 0.61)
    assert math.isclose(right, 0.07)
    # d = 4: left = (5 * 2 + 3 * 1) * 0.01 = 0.13; right = 0.05 * (0.8+0.6+0.4+0.2) = 0.1
    left, right = paper_condition_19(ctx, 4)
    assert math.isclose(left, 0.13)
    assert math.isclose(right, 0.1)


def test_paper_policy_triggers_at_the_first_violation_of_19() -> None:
    big = Constants("paper", 1.0, 0.0, 0.0, 1.0, 0.0, 0.1)  # left = 0: (19) always holds
    N = 6
    errors = np.ones((N + 1, 4))
    assert PaperPolicy().decide(_ctx(errors, np.zeros((N, 3)), big, d_max=5)).d == 5
    tiny = Constants("paper", 3.0, 30.0, 1.0, 1.0, 0.009, 0.1)  # the paper's: huge left side
    dec = PaperPolicy().decide(_ctx(errors * 0.01, np.zeros((N, 3)), tiny, d_max=5))
    assert dec.d == 1 and "violated at d=1" in dec.reason


def test_lipschitz_bound_really_bounds_the_next_optimal_cost() -> None:
    """The rule of issue 9 without the estimate: J*(k_i + d) <= J*(k_i) - L_Q(d) +
    increase(d) for the d it picks, on the perturbed plant (docs/math.md section 5)."""
    # A generous time budget: this checks the bound, not the speed (a loaded CI machine).
    cfg = default_config(
        trigger__ultimate_level=0.0,
        mpc__time_budget_ms=10_000.0,
        mpc__disturbance_model="none",
        mpc__terminal_cost="P",
    )

    planner = Planner(cfg, policy="lipschitz")
    checker = Planner(cfg, policy="periodic")
    plant = Plant(cfg, seed=5)
    consts = constants_from_config(cfg)
    xd = np.array(cfg.scenario.x_d)
    k, checked = 0, 0
    while k < 120:
        res = planner.plan(plant.state, k)
        assert res.status == "optimal"
        ctx = _ctx(res.states - xd, res.controls, consts, cost=res.cost, d_max=planner.d_max)
        increase, decrease = selftriggered_bound(ctx, res.d)
        for V in res.open_loop_controls:
            plant.step(V)
        k += res.d
        checker.last = res  # warm start from the same plan, as the planner would
        nxt = checker.plan(plant.state, k)
        assert nxt.cost <= res.cost - decrease + increase + 1e-6
        if res.decision.reason == "decrease certified":
            assert nxt.cost <= res.cost - (1 - 0.5) * decrease + 1e-6  # the form of (20)
            checked += 1
    assert checked >= 2


def test_lipschitz_is_periodic_when_nothing_can_be_certified() -> None:
    consts = constants_from_config(CFG, "paper")  # L_f = 3: hopeless bounds
    N = CFG.mpc.N
    errors = np.full((N + 1, 4), 0.05)
    dec = LipschitzPolicy().decide(_ctx(errors, np.zeros((N, 3)), consts, d_max=19))
    assert dec.d == 1


def test_selftriggered_applies_its_certificate_and_re_solves_without_one() -> None:
    consts = constants_from_config(CFG)
    N = CFG.mpc.N
    ctx = _ctx(np.zeros((N + 1, 4)), np.zeros((N, 3)), consts, d_max=19)
    assert SelfTriggeredPolicy().decide(ctx).d == 1
    cert = Certificate(7, "ultimate", 2.0, "stays in the ultimate set")
    ctx = dataclasses.replace(ctx, certificate=cert)
    assert SelfTriggeredPolicy().decide(ctx).d == 7


def test_the_config_and_the_planner_know_the_same_policies() -> None:
    assert set(TRIGGER_POLICIES) == set(POLICIES)
    for name in TRIGGER_POLICIES:
        assert make_policy(name).name == name


def test_unknown_policy_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown trigger policy"):
        make_policy("sometimes")


@pytest.mark.parametrize("kind", ["tight", "paper"])
@pytest.mark.parametrize("N,d_max", [(20, 19), (10, 9), (30, 19), (20, 4)])
def test_lipschitz_bounds_equal_the_per_d_bound(kind: str, N: int, d_max: int) -> None:
    """The vectorised bounds the policy uses are selftriggered_bound(ctx, d) for every d,
    and the decision is the one the per-d loop would make."""
    consts = constants_from_config(CFG, kind)
    rng = np.random.default_rng(N + d_max)
    for trial in range(20):
        errors = rng.normal(0.0, 0.2 if trial % 2 else 0.02, (N + 1, 4))
        controls = rng.uniform(-0.2, 0.2, (N, 3))
        cost = float(rng.uniform(0.01, 3.0))
        ctx = _ctx(errors, controls, consts, cost=cost, d_max=d_max, level=0.5)
        increase, decrease = selftriggered_bounds(ctx)
        best = 1
        for d in range(1, d_max + 1):
            inc, dec = selftriggered_bound(ctx, d)
            assert increase[d - 1] == pytest.approx(inc, rel=1e-12, abs=1e-15)
            assert decrease[d - 1] == pytest.approx(dec, rel=1e-12, abs=1e-15)
            if inc <= ctx.sigma * dec or cost - dec + inc <= ctx.ultimate_level:
                best = d
        assert LipschitzPolicy().decide(ctx).d == best


def test_ultimate_level_fixed_or_scaled_with_the_disturbance_bound() -> None:
    """J_ub is trigger.ultimate_level when "fixed" (default); with "disturbance" it is
    ultimate_level at the reference bound and proportional to sway_bar + current_bar."""
    from common.model import ultimate_level

    base = default_config(trigger__ultimate_scaling="disturbance")
    assert math.isclose(ultimate_level(base), base.trigger.ultimate_level)
    weak = default_config(
        disturbance__current_bar=0.0175,
        disturbance__current_mean=0.015,
        trigger__ultimate_scaling="disturbance",
    )
    expected = base.trigger.ultimate_level * (0.01 + 0.0175) / 0.045
    assert math.isclose(ultimate_level(weak), expected)
    assert math.isclose(Planner(weak).J_ub, expected)
    fixed = default_config(disturbance__current_bar=0.0175, disturbance__current_mean=0.015)
    assert fixed.trigger.ultimate_scaling == "fixed"  # the default
    assert math.isclose(ultimate_level(fixed), base.trigger.ultimate_level)
    with pytest.raises(ConfigError, match=r"trigger\.ultimate_reference_mps"):
        default_config(trigger__ultimate_reference_mps=0.0)
