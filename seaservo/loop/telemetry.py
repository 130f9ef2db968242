"""The one-process loop's telemetry: the messages of each step into :class:`Telemetry`.

Owns :class:`SimTelemetry`, the :data:`~seaservo.loop.mission.StepHook` that logs a
:func:`~seaservo.loop.mission.run_mission` run with the topside recorder's entity map, so a
sim recording has the same entities as a demo recording. It builds no message of its own
beyond what the distributed system's services would send: the Plan comes from the
planner's decisions, the Command from the actuator's buffer, the Estimate from vision's
estimator (:func:`~seaservo.loop.mission.estimate_of`); the vision power commands around a
trigger and the truth are what the planner and simplant would publish. Differences, by
construction: no camera image (the loop renders frames only inside the vision measurer;
their detected corners are logged), and the vision power awake only at the trigger step.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.messages import Command, Plan, PowerCommand, Truth
from seaservo.loop.mission import estimate_of
from services.recorder.telemetry import Telemetry

__all__ = ["SimTelemetry"]

FloatArray = npt.NDArray[np.float64]


class SimTelemetry:
    """Logs a :func:`~seaservo.loop.mission.run_mission` run step by step: pass
    :meth:`on_step` as ``run_mission(..., on_step=...)`` and call :meth:`close` at the end.
    ``telemetry.logged`` counts the messages per type. The messages of step k are stamped
    with its Command's stamp (the step's time in the loop's mission clock)."""

    def __init__(self, cfg: Config, telemetry: Telemetry) -> None:
        self.cfg = cfg
        self.telemetry = telemetry
        self.dt = cfg.scenario.dt
        self.wake_id = 0
        self.telemetry.log(Truth(stamp=time.monotonic(), k=0, state=list(cfg.scenario.x_in)))

    def on_step(
        self, k: int, x_next: FloatArray, cmd: Command, plan: Plan | None, measurement: Any
    ) -> None:
        """Log step ``k``: the trigger (power, estimate, plan) if any, the command, the truth."""
        tel, stamp = self.telemetry, cmd.stamp
        if measurement is not None:
            self.wake_id += 1
            tel.log(
                PowerCommand(stamp=stamp, k=k, target="vision", state="awake", wake_id=self.wake_id)
            )
            result = getattr(measurement, "estimate", None)
            tel.log(
                estimate_of(measurement, k, stamp, self.wake_id),
                corners_px=getattr(result, "corners_px", None),
            )
            until = k + (plan.d_i if plan is not None else 1)
            tel.log(
                PowerCommand(
                    stamp=stamp, k=k, target="vision", state="asleep", wake_id=0, until_k=until
                )
            )
        if plan is not None:
            tel.log(plan)
        tel.log(cmd)
        tel.log(Truth(stamp=stamp + self.dt, k=k + 1, state=[float(v) for v in x_next]))

    def close(self) -> None:
        """Flush and close the recording."""
        self.telemetry.close()
