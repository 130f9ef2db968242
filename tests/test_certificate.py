"""The certificate of a trigger: its deviation bound and its cost bound hold on the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import Config, default_config
from services.planner.certificate import CONDITIONS, BoundSettings, deviation
from services.planner.core import Planner, PlanResult
from services.planner.ocp import OcpSolution
from services.simplant.plant import Plant

#: Measurement error bounds of the tests (m, m, m, rad): vision's 3 sigma near the target.
ETA = np.array([0.002, 0.006, 0.0005, 0.01])


class LaggedVehicle:
    """The perturbed plant (6) driven through a first-order thrust response of time
    constant ``limits.thrust_tau_s``: each step applies the exact mean of the lagged
    velocity, as simplant's vehicle does (with its substeps)."""

    def __init__(self, cfg: Config, seed: int) -> None:
        self.plant = Plant(cfg, seed=seed)
        self.tau = cfg.limits.thrust_tau_s
        self.dt = cfg.scenario.dt
        self.v = np.zeros(3)

    @property
    def state(self) -> np.ndarray:
        return self.plant.state

    def step(self, V: np.ndarray) -> np.ndarray:
        a = math.exp(-self.dt / self.tau)
        mean = V + (self.v - V) * self.tau / self.dt * (1 - a)
        self.v = V + (self.v - V) * a
        return self.plant.step(mean)


def _noisy(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return x + rng.uniform(-1.0, 1.0, 4) * ETA


def test_the_deviation_bound_contains_the_lagged_perturbed_plant() -> None:
    """Per axis, as a norm and in heading, the true states of an open-loop plan stay
    within the bound of deviation() from a noisy measurement with the current unknown."""
    cfg = default_config()
    s = BoundSettings.from_config(cfg, 0.5)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        vehicle = LaggedVehicle(cfg, seed)
        planner = Planner(cfg, policy="periodic")
        res = planner.plan(_noisy(vehicle.state, rng), 0, ETA)
        dev = deviation(res.states, res.controls, res.base[: res.states.shape[0]],
                        res.previous_control, res.lag, s)  # fmt: skip
        truth = [vehicle.state]
        for V in res.controls:
            truth.append(vehicle.step(V))
        err = np.abs(np.array(truth) - res.states)
        assert np.all(err[:, :3] <= dev.pos + 1e-9), (seed, err[:, :3] - dev.pos)
        assert np.all(np.linalg.norm(err[:, :3], axis=1) <= dev.radius + 1e-9)
        assert np.all(err[:, 3] <= dev.psi + 1e-9)


@pytest.mark.parametrize("policy", ["selftriggered", "periodic"])
def test_the_cost_bound_holds_for_the_plan_applied_at_the_next_trigger(policy: str) -> None:
    """J(k_i + d_i) <= J(k_i) - L_Q(d_i) + I(d_i) for the plan applied at the next trigger
    (solve or (15) candidate), on the lagged perturbed plant measured with errors within
    their bounds, at every trigger whose candidate the certificate found applicable."""
    cfg = default_config(mpc__time_budget_ms=10_000.0)  # the bound, not the speed, here
    rng = np.random.default_rng(7)
    vehicle = LaggedVehicle(cfg, 7)
    planner = Planner(cfg, policy=policy)
    k, checked, held, prev = 0, 0, 0, None
    while k < 200:
        res = planner.plan(_noisy(vehicle.state, rng), k, ETA)
        assert res.update is None or not res.update.violated
        if prev is not None:
            cert = prev.certificate
            assert cert is not None
            i = prev.d - 1
            # a hold plan (neutral after repeated solver failures) carries no bound
            if cert.increase.size and cert.feasible[i]:
                assert res.cost <= cert.J - cert.decrease[i] + cert.increase[i] + 1e-6
                checked += 1
                held += cert.scale < 1.0  # the bound with the next update held (8.4)
        for V in res.open_loop_controls:
            vehicle.step(V)
        k += res.d
        prev = res
    assert checked >= 10
    assert held >= 1


def test_every_plan_carries_the_condition_that_certified_it() -> None:
    cfg = default_config()
    planner = Planner(cfg)
    plant = Plant(cfg, seed=2)
    k = 0
    while k < 120:
        res = planner.plan(plant.state, k)
        assert res.certificate is not None and res.certificate.condition in CONDITIONS
        assert res.certificate.d == res.d
        for V in res.open_loop_controls:
            plant.step(V)
        k += res.d
    # with an exact measurement the approach is certified from the second trigger on
    assert planner.last is not None and planner.last.certificate.certified  # type: ignore[union-attr]


def _after_one_step() -> tuple[Planner, Plant, PlanResult]:
    """Return a periodic planner after its first plan, the plant one step on, that plan."""
    cfg = default_config()
    planner = Planner(cfg, policy="periodic")
    plant = Plant(cfg, seed=1)
    first = planner.plan(plant.state, 0)
    plant.step(first.controls[0])
    return planner, plant, first


def test_a_solve_costlier_than_the_candidate_gives_way_to_the_candidate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    planner, plant, first = _after_one_step()
    real = planner.ocp.solve

    def costlier(*args: object, **kwargs: object) -> OcpSolution:
        sol = real(*args, **kwargs)  # type: ignore[arg-type]
        return OcpSolution(sol.controls, sol.states, sol.cost + 1.0, sol.ok, sol.status,
                           sol.solve_ms, sol.iterations)  # fmt: skip

    monkeypatch.setattr(planner.ocp, "solve", costlier)
    res: PlanResult = planner.plan(plant.state, 1)
    assert res.status == "suboptimal"
    assert np.allclose(res.controls[:-1], first.controls[1:])  # the shifted plan (15)
    assert res.cost == pytest.approx(planner.ocp.cost_of(res.states, res.controls,
                                                         _params_of(planner, res)))  # fmt: skip


def _params_of(planner: Planner, res: PlanResult) -> object:
    from services.planner.ocp import OcpParams

    rho, dpsi = planner.ocp.default_params.rho, planner.ocp.default_params.dpsi
    return OcpParams(res.current, rho, dpsi, res.target_heading, res.target)


@pytest.mark.parametrize("policy", ["selftriggered", "periodic"])
def test_every_trigger_of_a_noisy_approach_is_certified_by_a_promise_the_observer_keeps(
    policy: str,
) -> None:
    """With vision-sized measurement errors and the current unknown, the first triggers
    are certified only with the next update held below its own gains (docs/math.md 8.4);
    every trigger is certified then, and every update keeps the promise it was given: the
    filtered state moves from the prediction and the current estimate by no more. Without
    the smaller promises (``trigger.promise_scales = []``) the approach is not certified."""
    for scales, expect_all in (([0.5, 0.25, 0.125, 0.0625, 0.0], True), ([], False)):
        cfg = default_config(mpc__time_budget_ms=10_000.0, trigger__promise_scales=scales)
        rng = np.random.default_rng(3)
        vehicle = LaggedVehicle(cfg, 3)
        planner = Planner(cfg, policy=policy)
        k, held, conditions, prev = 0, 0, [], None
        while k < 120:
            res = planner.plan(_noisy(vehicle.state, rng), k, ETA)
            cert = res.certificate
            assert cert is not None
            conditions.append(cert.condition)
            held += cert.scale < 1.0
            if prev is not None and res.update is not None and not res.update.violated:
                promise = prev.certificate.promise()
                assert promise is not None
                shift, jump = promise
                nu = res.update.innovation
                assert np.all(np.abs(res.update.gain_p * nu) <= shift + 1e-12)
                assert np.all(np.abs(res.update.gain_c * nu)[:3] <= jump[:3] + 1e-12)
            for V in res.open_loop_controls:
                vehicle.step(V)
            k += res.d
            prev = res
        if expect_all:
            assert "none" not in conditions, conditions
            assert held >= 1
        else:
            assert "none" in conditions
            assert held == 0


def test_the_heading_target_s_catch_up_is_in_its_change_bound() -> None:
    """The heading target follows the estimate's at most max_turn_rate per step: with the
    estimate unchanged it still moves at the next trigger, by up to the gap left, and
    target_change bounds that (without the gap it would say 0)."""
    from services.planner.certificate import steady_target, target_change

    cfg = default_config()
    s = BoundSettings.from_config(cfg, 2.0)
    psi_d = float(s.x_d[3])
    c = np.array([-0.03, 0.02, 0.0]) * s.dt  # a side current: the target heading turns
    psi_free, _ = steady_target(c, psi_d, s.psi_range, s.c0, s.dt, s.box)
    psi_s, _ = s.target(c, psi_d, 1)  # one step of turn from x_d's heading
    assert 0 < abs(psi_s - psi_d) < abs(psi_free - psi_d)  # rate-limited
    for d in (1, 3, 10):
        nxt, _ = s.target(c, psi_s, d)  # the next trigger, the estimate unchanged
        dpsi, _, _ = target_change(c, np.zeros((1, 3)), psi_d, s.c0, s.dt,
                                   s.max_turn_rate * d, abs(psi_free - psi_s))  # fmt: skip
        assert abs(nxt - psi_s) > 0
        assert abs(nxt - psi_s) <= dpsi[0] + 1e-12
        none, _, _ = target_change(c, np.zeros((1, 3)), psi_d, s.c0, s.dt, s.max_turn_rate * d)
        assert none[0] == 0.0


def test_a_solve_infeasible_at_the_candidate_s_terminal_level_is_retried_relaxed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """When the OCP has no plan within the candidate's terminal level (the tightened sets
    grew), the planner solves again with a first solve's level instead of falling back."""
    from services.planner import core

    planner, plant, _ = _after_one_step()
    real = planner.ocp.solve
    levels: list[float] = []

    def infeasible_at_the_level(x0: object, alpha_f: float, *args: object) -> OcpSolution:
        levels.append(alpha_f)
        sol = real(x0, alpha_f, *args)  # type: ignore[arg-type]
        if alpha_f < core._ALPHA_FIRST:
            return OcpSolution(sol.controls, sol.states, sol.cost, False, "infeasible",
                               sol.solve_ms, sol.iterations)  # fmt: skip
        return sol

    monkeypatch.setattr(planner.ocp, "solve", infeasible_at_the_level)
    res = planner.plan(plant.state, 1)
    assert levels[0] < core._ALPHA_FIRST and levels[1] == core._ALPHA_FIRST
    assert res.status in ("optimal", "suboptimal")  # not a fallback
    assert "terminal level relaxed" in res.solver_status
    assert planner.failures == 0
