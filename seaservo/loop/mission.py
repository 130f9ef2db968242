"""The closed loop in one process: plant, measurement, planner and the actuator's buffer.

Owns the step loop of a mission in mission time, the sequence the distributed system runs
over Zenoh: at a trigger, measure, pass the estimate through the planner's jump gate,
solve, publish the Plan (built by the planner's :class:`TriggerDecisions`) into the
actuator's :class:`PlanBuffer`; at every step, apply the buffered control (neutral when
the plan ran out) open loop, and record the Command the actuator would have sent. What is
measured is pluggable (:class:`Measurer`): the true state, or what the vision pipeline
makes of a rendered frame (``seaservo sim --vision``, :mod:`seaservo.loop.vision`).

A trigger whose measurement fails (no estimate, or one the jump gate refuses) never plans
from stale data: the vehicle holds neutral once the plan runs out and the measurement is
retried at the planner's retry step. Solves are instantaneous in mission time; messages
are stamped with the time their step would have on the host's monotonic clock, step 0
being when the mission began.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from common.clock import StepClock
from common.config import Config
from common.messages import Command, Estimate, Plan
from services.actuator.buffer import PlanBuffer, command_message
from services.planner.core import Planner
from services.planner.decisions import TriggerDecisions
from services.simplant.plant import Plant

__all__ = [
    "Measurement",
    "Measurer",
    "MissionResult",
    "StepHook",
    "TruthMeasurer",
    "estimate_of",
    "run_mission",
]

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("seaservo.loop")


@dataclass(frozen=True)
class Measurement:
    """One measurement at a trigger: ``state`` in G (m, rad) or None with ``reason``."""

    state: FloatArray | None
    reason: str = ""


class MeasurementLike(Protocol):
    """What a measurer returns: ``state`` in G (m, rad) or None, with ``reason``; a vision
    measurement also has ``estimate`` (the estimator's result)."""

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


def estimate_of(m: MeasurementLike, k: int, stamp: float, wake_id: int) -> Estimate:
    """Return the Estimate message of measurement ``m`` of step ``k`` (the frame taken at
    ``stamp``, s): vision's own message when ``m`` carries the estimator's result, else
    (the true state) an ok estimate with zero covariance."""
    from services.vision.estimator import NoEstimate, PoseEstimate, estimate_message

    result = getattr(m, "estimate", None)
    if isinstance(result, PoseEstimate | NoEstimate):
        return estimate_message(result, stamp=stamp, k=k, wake_id=wake_id, frame_stamp=stamp)
    if m.state is None:
        return Estimate(
            stamp=stamp, k=k, ok=False, wake_id=wake_id, frame_stamp=stamp, reason=m.reason or "?"
        )
    x = np.asarray(m.state, dtype=float)
    return Estimate(
        stamp=stamp,
        k=k,
        ok=True,
        wake_id=wake_id,
        frame_stamp=stamp,
        state=[float(v) for v in x],
        covariance=[0.0] * 4,
        range_m=float(np.linalg.norm(x[:3])),
    )


#: Called after every step k: (k, x_{k+1}, the Command of step k, the Plan published at k
#: or None, the measurement taken at k or None).
StepHook = Callable[[int, FloatArray, Command, Plan | None, Any], None]


@dataclass
class MissionResult:
    """The record of one mission, one row per step k (true state before the step)."""

    cfg: Config
    policy: str
    t: FloatArray
    states: FloatArray  # (steps + 1, 4): x_k true, k = 0..steps
    controls: FloatArray  # (steps, 3): V_k applied
    triggered: npt.NDArray[np.int_]  # (steps,): 1 where a plan was published at k
    plans: list[Plan] = field(default_factory=list)
    measured: list[tuple[int, FloatArray]] = field(default_factory=list)
    failed_measurements: list[tuple[int, str]] = field(default_factory=list)
    frames: int = 0
    wall_s: float = 0.0
    #: (steps, 3): the true current's velocity in G during step k (m/s), None if unknown
    currents: FloatArray | None = None
    #: the planner's observer: updates, innovations beyond the bound (an assumption failed)
    #: and beyond the filter's spread (a change of the current); empty if unknown
    observer: dict[str, int] = field(default_factory=dict)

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
    on_step: StepHook | None = None,
) -> MissionResult:
    """Run the closed loop for ``duration_s`` (default: the config's) and return its record.

    ``policy`` overrides ``cfg.trigger.policy``; ``seed`` the scenario seed (plant and
    disturbances); ``on_step`` is called after every step (telemetry). The plant is
    stepped at dt; solves are instantaneous in mission time.
    """
    policy = policy or cfg.trigger.policy
    dec = TriggerDecisions(cfg, Planner(cfg, policy=policy))
    lim = cfg.limits
    dt = cfg.scenario.dt
    buffer = PlanBuffer(dt, lim.u_bar, lim.w_bar, lim.r_bar, cfg.actuator.box_tolerance)
    # mission time on this host's monotonic clock: step 0 now (the messages' stamps)
    clock = StepClock(time.monotonic(), dt)
    plant = Plant(cfg, seed=seed)
    meas = measurer or TruthMeasurer()
    steps = round((duration_s or cfg.scenario.duration_s) / dt)
    states = np.empty((steps + 1, 4))
    controls = np.zeros((steps, 3))
    triggered = np.zeros(steps, dtype=int)
    currents = np.zeros((steps, 3))
    states[0] = plant.state
    t = np.arange(steps + 1, dtype=np.float64) * dt
    result = MissionResult(cfg, policy, t, states, controls, triggered, currents=currents)
    mode = "guided" if cfg.mavlink.command_mode == "guided_velocity" else "manual"
    next_trigger = 0
    had_plan = False
    beyond = 0  # measurements whose error exceeded their bound (the truth is known here)
    t_wall = time.perf_counter()
    for k in range(steps):
        plan: Plan | None = None
        m: MeasurementLike | None = None
        t_k = clock.time_of(k)
        if k >= next_trigger:
            pred = dec.predicted_at(k)
            m = meas.measure(plant.state, np.asarray(pred) if pred else None, k)
            verdict = None if m.state is None else dec.judge(np.asarray(m.state, float), k)
            if m.state is not None:
                result.measured.append((k, np.asarray(m.state, dtype=float)))
            if verdict is None or verdict.verdict == "remeasure":
                why = m.reason if verdict is None else f"jump: {verdict.reason}"
                result.failed_measurements.append((k, why))
                dec.failed_wakes += 1
                next_trigger = dec.retry_step(k, t_k, t_k, clock, 0.0)
            else:
                est = estimate_of(m, k, t_k, 0)  # vision's own message: its covariance
                bound = dec.error_bound(est.covariance)
                # (A1) checked against the truth: an error beyond the bound the certificate uses
                beyond += int(np.any(np.abs(np.asarray(m.state) - plant.state) > bound + 1e-12))
                solved = dec.plan(np.asarray(m.state, dtype=float), k, bound)
                plan = dec.plan_message(solved, k, t_k)
                dec.published()
                accepted = buffer.accept(plan, k)
                assert accepted, buffer.last_rejection  # the planner's own plan fits the box
                result.plans.append(plan)
                triggered[k] = 1
                had_plan = True
                next_trigger = k + solved.d
        buffer.forget_before(k)
        control = buffer.control_at(k)
        if control is None:
            cmd = command_message(
                k, (0.0, 0.0, 0.0), neutral=True, plan_id=-1, mode=mode, stamp=t_k,
                reason="underrun" if had_plan else "no_plan",
            )  # fmt: skip
        else:
            cmd = command_message(
                k, control, neutral=False, plan_id=buffer.plan_id_at(k), mode=mode, stamp=t_k,
                reason="plan",
            )  # fmt: skip
        V = np.array([cmd.u, cmd.w, cmd.r])
        controls[k] = V
        states[k + 1] = plant.step(V)
        currents[k] = plant.current_velocity()
        if on_step is not None:
            on_step(k, states[k + 1], cmd, plan, m)
    observer = dec.planner.estimator
    result.observer = {"updates": observer.updates, "violations": observer.violations,
                       "changes": getattr(observer, "changes", 0),
                       "measurements_beyond_bound": beyond}  # fmt: skip

    result.frames = meas.frames

    result.wall_s = time.perf_counter() - t_wall
    return result
