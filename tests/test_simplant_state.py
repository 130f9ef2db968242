"""The state simplant renders a frame from: where the vehicle truly is at the frame's
instant within a step, the disturbance's drift included (no bus, no process)."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.clock import StepClock
from common.config import build_config
from seaservo.procs import nested
from services.simplant.service import SimplantService


class _NoBus:
    """What SimplantService's constructor needs of a bus: somewhere to subscribe."""

    def subscribe(self, key: str, cls: type, callback: Any) -> None:
        pass


def _service(**overrides: Any) -> SimplantService:
    cfg = build_config(nested({"simplant.camera_output": "zenoh", **overrides}))
    return SimplantService(cfg, _NoBus())  # type: ignore[arg-type]


def test_a_frame_within_a_step_shows_the_current_drift_so_far() -> None:
    # no sway noise: between two steps the disturbance changes only by the current's rate
    svc = _service(**{"disturbance.sway_noise": 0.0, "disturbance.sway_coupling_s": 0.0})
    dt = svc.dt
    clock = StepClock(100.0, dt)
    for _ in range(5):  # the vehicle is not driven: it drifts with the current alone
        svc.plant.step(np.zeros(3))
    svc.k = 5
    x_k = svc.plant.state
    omega = np.asarray(svc.plant.last.omega)  # type: ignore[union-attr]
    assert np.linalg.norm(omega[:3]) > 0.5 * svc.cfg.disturbance.current_mean * dt
    t_k = clock.time_of(5)
    np.testing.assert_allclose(svc._state_now(t_k, clock), x_k, atol=1e-12)
    mid = svc._state_now(t_k + 0.4 * dt, clock)
    np.testing.assert_allclose(mid, x_k + 0.4 * omega, atol=1e-12)
    # the step's close lands where the render was heading, within the current's rate bound
    end = svc._state_now(t_k + dt, clock)
    x_next = svc.plant.step(np.zeros(3))
    rate = svc.cfg.disturbance.current_rate_bar
    assert np.linalg.norm(x_next - end) <= rate * dt * dt + 1e-12
    # ... where the state of the step's start alone would be a whole step's drift short
    assert np.linalg.norm(x_next - x_k) > 100 * rate * dt * dt


def test_before_the_first_step_the_frame_shows_the_start_state() -> None:
    svc = _service()
    clock = StepClock(100.0, svc.dt)
    np.testing.assert_allclose(svc._state_now(100.0 + 0.5 * svc.dt, clock), svc.plant.state)
