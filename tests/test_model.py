"""The kinematics (3)/(6), the constants of Lemma 1/4/Assumption 3 and Lemma 2's bound."""

from __future__ import annotations

import math

import numpy as np

from common.config import default_config
from common.model import (
    constants_from_config,
    current_step,
    deviation_bounds,
    nominal_step,
    rollout,
    tight_lipschitz_f,
)
from services.simplant.plant import Plant


def test_nominal_step_matches_a_hand_computed_step() -> None:
    x = [-1.0, 0.2, 0.1, 0.3]
    V = [0.2, -0.1, 0.25]
    dt = 0.15
    got = nominal_step(x, V, dt)
    expected = [
        -1.0 + 0.2 * math.cos(0.3) * 0.15,  # chi: surge along the heading
        0.2 - 0.2 * math.sin(0.3) * 0.15,  # y: psi > 0 turns to port (towards -y)
        0.1 - 0.1 * 0.15,  # z: heave, down positive
        0.3 + 0.25 * 0.15,  # psi: yaw rate
    ]
    assert np.allclose(got, expected, atol=1e-15)


def test_surging_from_x_in_closes_on_the_target() -> None:
    # The paper's x_in looks at the target in our convention: full surge reduces the
    # bearing error and the distance.
    cfg = default_config()
    x = np.array(cfg.scenario.x_in)
    xs = rollout(x, np.tile([0.2, 0.0, 0.0], (10, 1)), cfg.scenario.dt)
    assert xs[-1, 0] > x[0]  # towards the target face (chi increases)
    assert abs(xs[-1, 1]) < abs(x[1])  # towards the target's centre line


def test_current_step_is_eq5() -> None:
    d = current_step(0.03, math.radians(30), math.radians(60), 0.15)
    assert np.allclose(
        d,
        [
            0.03 * math.cos(math.radians(30)) * math.sin(math.radians(60)) * 0.15,
            0.03 * math.sin(math.radians(30)) * math.sin(math.radians(60)) * 0.15,
            0.03 * math.cos(math.radians(60)) * 0.15,
            0.0,
        ],
    )
    assert np.linalg.norm(d) <= 0.03 * 0.15 + 1e-15  # ||delta|| <= delta_bar = delta_c dt


def test_paper_constants_for_the_experiment() -> None:
    cfg = default_config()
    c = constants_from_config(cfg, "paper")
    assert c.L_f == 3.0  # Lemma 1: sqrt(max(8, 8 (0.2*0.15)^2) + 1)
    z_max = 2.5 * math.tan(cfg.b / 2)
    assert math.isclose(c.L_F, 2 * math.sqrt(2.5**2 + z_max**2 + (math.pi / 2) ** 2) * 4.5)
    assert math.isclose(c.L_E, 2 * 0.5 * 1.0)  # Assumption 3 with eps_0 = 0.5, P = I
    assert math.isclose(c.w_bar_total, (0.01 + 0.035) * 0.15)


def test_tight_lipschitz_is_the_largest_singular_value_of_the_jacobian() -> None:
    cfg = default_config()
    u_bar, dt = cfg.limits.u_bar, cfg.scenario.dt
    L = tight_lipschitz_f(u_bar, dt)
    assert math.isclose(L, 1.0151124936725866, rel_tol=1e-12)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(300):
        psi = rng.uniform(-1.0, 1.0)
        u = rng.uniform(-u_bar, u_bar)
        J = np.eye(4)
        J[0, 3] = -u * math.sin(psi) * dt
        J[1, 3] = -u * math.cos(psi) * dt
        worst = max(worst, float(np.linalg.svd(J, compute_uv=False)[0]))
    assert worst <= L + 1e-12
    assert worst > L - 1e-3  # the bound is attained at |u| = u_bar


def test_lemma2_bound_holds_on_the_perturbed_plant() -> None:
    cfg = default_config()
    c = constants_from_config(cfg, "tight")
    rng = np.random.default_rng(3)
    n = 19
    rho = deviation_bounds(c.w_bar_total, c.L_f, n)
    for seed in range(5):
        plant = Plant(cfg, seed=seed)
        x0 = plant.state
        V = rng.uniform(-1, 1, size=(n, 3)) * [0.2, 0.3, 0.3]
        truth = np.array([x0] + [plant.step(v) for v in V])
        pred = rollout(x0, V, cfg.scenario.dt)
        dev = np.linalg.norm(truth - pred, axis=1)
        assert np.all(dev <= rho + 1e-12), (seed, dev - rho)


def test_plant_disturbance_stays_within_its_bound_and_vanishes_at_the_origin() -> None:
    cfg = default_config(disturbance__current_mean=0.0, disturbance__current_variation=0.0)
    plant = Plant(cfg, x0=cfg.scenario.x_d)
    for _ in range(50):
        plant.step([0.0, 0.0, 0.0])
        assert plant.last is not None
        assert np.linalg.norm(plant.last.omega) <= 1e-12
    cfg2 = default_config()
    plant2 = Plant(cfg2)
    c = constants_from_config(cfg2)
    for _ in range(200):
        plant2.step([0.2, 0.3, 0.3])
        assert plant2.last is not None
        assert np.linalg.norm(plant2.last.omega) <= c.w_bar_total + 1e-12


def test_plant_saturates_inputs_and_ignores_non_finite_ones() -> None:
    cfg = default_config(
        disturbance__current_mean=0.0, disturbance__current_variation=0.0, disturbance__sway_bar=0.0
    )
    p1 = Plant(cfg)
    x1 = p1.step([5.0, 0.0, 0.0])
    p2 = Plant(cfg)
    x2 = p2.step([0.2, 0.0, 0.0])
    assert np.allclose(x1, x2)
    p3 = Plant(cfg)
    assert np.allclose(p3.step([math.nan, 0.0, 0.0]), cfg.scenario.x_in)
