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
    k, checked, prev = 0, 0, None
    while k < 200:
        res = planner.plan(_noisy(vehicle.state, rng), k, ETA)
        assert res.update is None or not res.update.violated
        if prev is not None:
            cert = prev.certificate
            assert cert is not None
            i = prev.d - 1
            if cert.feasible[i]:
                assert res.cost <= cert.J - cert.decrease[i] + cert.increase[i] + 1e-6
                checked += 1
        for V in res.open_loop_controls:
            vehicle.step(V)
        k += res.d
        prev = res
    assert checked >= 10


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


def test_a_solve_costlier_than_the_candidate_gives_way_to_the_candidate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = default_config()
    planner = Planner(cfg, policy="periodic")
    plant = Plant(cfg, seed=1)
    first = planner.plan(plant.state, 0)
    plant.step(first.controls[0])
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
