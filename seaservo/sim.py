"""The closed loop in one process: plant, measurement, planner and open-loop buffer.

Owns: the step loop of a mission (the same sequence the distributed system runs over
Zenoh: at a trigger, measure, solve, buffer d_i controls; between triggers, apply the
buffer open loop with no measurement and no solve), and the per-step record of it.
What is measured is pluggable (:class:`Measurer`): the true state, or what the vision
pipeline makes of a rendered frame (``seaservo sim --vision``).

A trigger whose measurement fails (no estimate) never plans from stale data: the vehicle
gets zero velocity for that step and the measurement is retried at the next step.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from common.config import Config
from services.planner.core import Planner, PlanResult
from services.simplant.plant import Plant

__all__ = ["Measurement", "Measurer", "MissionResult", "TruthMeasurer", "run_mission"]

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("seaservo.sim")


@dataclass(frozen=True)
class Measurement:
    """One measurement at a trigger: ``state`` in G (m, rad) or None with ``reason``."""

    state: FloatArray | None
    reason: str = ""


class MeasurementLike(Protocol):
    """What a measurer returns: ``state`` in G (m, rad) or None, with ``reason``."""

    @property
    def state(self) -> FloatArray | None:
        """The measured state, or None when there is no measurement."""
        ...

    @property
    def reason(self) -> str:
        """Why there is no measurement ("" when there is one)."""
        ...


class Measurer(Protocol):
    """Turns the true state (and the planner's prediction) into a measurement."""

    frames: int

    def measure(self, x_true: FloatArray, x_pred: FloatArray | None, k: int) -> MeasurementLike:
        """Return the measurement of step ``k``; ``x_pred`` is the planner's prediction."""
        ...


class TruthMeasurer:
    """A perfect sensor: the measurement is the true state (the paper's analysis)."""

    def __init__(self) -> None:
        self.frames = 0

    def measure(self, x_true: FloatArray, x_pred: FloatArray | None, k: int) -> Measurement:
        """Return the true state."""
        return Measurement(np.asarray(x_true, dtype=float).copy())


@dataclass
class MissionResult:
    """The record of one mission, one row per step k (true state before the step)."""

    cfg: Config
    policy: str
    t: FloatArray
    states: FloatArray  # (steps + 1, 4): x_k true, k = 0..steps
    controls: FloatArray  # (steps, 3): V_k applied
    triggered: npt.NDArray[np.int_]  # (steps,): 1 where a solve happened at k
    plans: list[PlanResult] = field(default_factory=list)
    measured: list[tuple[int, FloatArray]] = field(default_factory=list)
    failed_measurements: list[tuple[int, str]] = field(default_factory=list)
    frames: int = 0
    wall_s: float = 0.0

    @property
    def steps(self) -> int:
        """Number of control steps simulated."""
        return int(self.controls.shape[0])


def run_mission(
    cfg: Config,
    policy: str | None = None,
    *,
    measurer: Measurer | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    on_step: Callable[[int, FloatArray, FloatArray, PlanResult | None], None] | None = None,
) -> MissionResult:
    """Run the closed loop for ``duration_s`` (default: the config's) and return its record.

    ``policy`` overrides ``cfg.trigger.policy``; ``seed`` the scenario seed (plant and
    disturbances); ``on_step(k, x_k, V_k, plan_or_None)`` is called after every step
    (telemetry). The plant is stepped at dt; solves are instantaneous in mission time.
    """
    policy = policy or cfg.trigger.policy
    planner = Planner(cfg, policy=policy)
    plant = Plant(cfg, seed=seed)
    meas = measurer or TruthMeasurer()
    dt = cfg.scenario.dt
    steps = round((duration_s or cfg.scenario.duration_s) / dt)
    states = np.empty((steps + 1, 4))
    controls = np.zeros((steps, 3))
    triggered = np.zeros(steps, dtype=int)
    states[0] = plant.state
    t = np.arange(steps + 1, dtype=np.float64) * dt
    result = MissionResult(cfg, policy, t, states, controls, triggered)
    plan: PlanResult | None = None
    next_trigger = 0
    t0 = time.perf_counter()
    for k in range(steps):
        new_plan: PlanResult | None = None
        if k >= next_trigger:
            x_pred = None
            if plan is not None and 0 <= k - plan.k_start < plan.states.shape[0]:
                x_pred = plan.states[k - plan.k_start]
            m = meas.measure(plant.state, x_pred, k)
            if m.state is None:
                result.failed_measurements.append((k, m.reason))
                plan, next_trigger = None, k + 1  # hold and retry next step
            else:
                result.measured.append((k, m.state))
                new_plan = plan = planner.plan(m.state, k)
                result.plans.append(plan)
                triggered[k] = 1
                next_trigger = k + plan.d
        V = plan.controls[k - plan.k_start] if plan is not None else np.zeros(3)
        controls[k] = V
        states[k + 1] = plant.step(V)
        if on_step is not None:
            on_step(k, states[k + 1], V, new_plan)
    result.frames = meas.frames
    result.wall_s = time.perf_counter() - t0
    return result
