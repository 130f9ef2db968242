"""The current estimator: it learns the current, and its bounds hold whatever the errors."""

from __future__ import annotations

import numpy as np

from common.config import default_config
from services.planner.disturbance import CurrentEstimator

CFG = default_config()
DT = CFG.scenario.dt


def _run(
    estimator: CurrentEstimator,
    current: np.ndarray,
    eta: np.ndarray,
    rng: np.random.Generator,
    updates: int,
    extremes: bool,
    rate: float = 0.0,
) -> list[tuple[np.ndarray, ...]]:
    """Drive the estimator with a vehicle that only drifts with ``current`` (m/s, 3,
    changing by ``rate`` m/s per step along its direction) measured with errors within
    ``eta``; return per update (truth, filtered state, c_hat, the current, the residual
    bound, the state bound, the prediction bounds for j = 1, 5, 19)."""
    truth = np.array([-0.6, 0.0, 0.0, 0.0])
    c = current * DT
    x = estimator.anchor(truth + rng.uniform(-1, 1, 4) * eta, eta)
    out = []
    for _ in range(updates):
        n = int(rng.integers(1, 20))
        c_plan = np.concatenate([estimator.c, [0.0]])
        predicted = x + n * c_plan
        for _step in range(n):
            truth = truth + np.concatenate([c, [0.0]])
            c = c + rate * DT * DT * current / max(np.linalg.norm(current), 1e-12)
        sign = rng.choice([-1.0, 1.0], 4) if extremes else rng.uniform(-1, 1, 4)
        err = sign * eta

        x, upd = estimator.update(truth + err, predicted, n, eta, np.zeros(4))
        assert not upd.violated, upd
        bounds = (estimator.residual_bound(), estimator.state_bound())
        pred = estimator.prediction_bound([1, 5, 19])
        out.append((truth.copy(), x.copy(), estimator.c.copy(), c.copy(), *bounds, pred))
    return out


def test_the_estimate_learns_a_steady_current_from_noisy_measurements() -> None:
    rng = np.random.default_rng(1)
    est = CurrentEstimator(CFG)
    current = np.array([-0.03, 0.004, 0.005])
    eta = np.array([0.002, 0.006, 0.0005, 0.01])
    c_hat = _run(est, current, eta, rng, 80, extremes=False)[-1][2] / DT

    assert np.linalg.norm(c_hat - current) < 0.002  # m/s, from 0 at the start


def test_the_bounds_hold_against_worst_case_measurement_errors_and_drift() -> None:
    """|c_hat - c| <= residual_bound and |x_hat - x| <= state_bound at every update, with
    every measurement error at +-eta and the current drifting at its rate bound."""
    rng = np.random.default_rng(2)
    est = CurrentEstimator(CFG)
    eta = np.array([0.003, 0.008, 0.001, 0.012])
    rate = CFG.disturbance.current_rate_bar
    current = np.array([-0.025, 0.0, 0.004])
    for truth, x, c_hat, c, eps, eta_x, _ in _run(est, current, eta, rng, 120, True, rate):
        assert np.all(np.abs(c_hat - c) <= eps + 1e-12)
        assert np.all(np.abs(x - truth) <= eta_x + 1e-12)


def test_the_prediction_bound_covers_the_prediction_of_the_next_steps() -> None:
    rng = np.random.default_rng(3)
    est = CurrentEstimator(CFG)
    eta = np.array([0.002, 0.006, 0.0005, 0.01])
    current = np.array([-0.03, 0.0, 0.005])
    for truth, x, c_hat, c, _, _, bound in _run(est, current, eta, rng, 40, True):
        for i, j in enumerate((1, 5, 19)):
            pred = x[:3] + j * c_hat
            true = truth[:3] + j * c
            assert np.all(np.abs(pred - true) <= bound[i, :3] + 1e-12)


def test_a_current_step_breaks_the_innovation_bound_and_the_estimate_catches_up() -> None:
    est = CurrentEstimator(CFG)
    eta = np.zeros(4)
    truth = np.array([-0.6, 0.0, 0.0, 0.0])
    x = est.anchor(truth, eta)
    c = np.array([-0.03, 0.0, 0.0]) * DT
    violated = []
    for i in range(60):
        if i == 30:
            c = np.array([-0.01, 0.0, 0.0]) * DT  # a step of 0.02 m/s, far beyond the rate bound
        predicted = x + np.concatenate([est.c * 5, [0.0]])
        truth = truth + 5 * np.concatenate([c, [0.0]])
        x, upd = est.update(truth, predicted, 5, eta, np.zeros(4))
        violated.append(upd.violated)
    assert violated[30] and not any(violated[:30])
    assert abs(est.c[0] / DT + 0.01) < 0.001
    assert np.all(np.abs(est.c - c) <= est.residual_bound() + 1e-12)
