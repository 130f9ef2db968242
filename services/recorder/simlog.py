"""The one-process loop's telemetry: ``seaservo sim`` messages into :class:`Telemetry`.

Owns :class:`SimTelemetry`, the adapter between :func:`seaservo.sim.run_mission` (its
``on_step`` hook and its measurer) and the same message-to-entity map the topside
recorder uses. At each step it builds the messages the distributed system would have
published (Truth, PowerCommand, Estimate, Plan, Command) and logs them, so a sim
recording has the same entities as a demo recording. Differences, by construction: no
camera image (the one-process loop renders frames only inside the vision measurer, and
only with ``--vision``; their detected corners are logged), a Command per step with
``mode`` "guided" and reason "plan" or "hold" (no MAVLink in the loop), and the vision
power awake only at the trigger step.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.messages import Command, Estimate, Plan, PowerCommand, Truth
from services.planner.core import PlanResult
from services.recorder.telemetry import Telemetry

__all__ = ["SimTelemetry"]

FloatArray = npt.NDArray[np.float64]


class _RecordingMeasurer:
    """Wraps a measurer; keeps the last measurement so that it can be logged."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.last: tuple[int, Any] | None = None

    @property
    def frames(self) -> int:
        """Frames the wrapped measurer rendered."""
        return int(self.inner.frames)

    @frames.setter
    def frames(self, value: int) -> None:
        self.inner.frames = value

    def measure(self, x_true: FloatArray, x_pred: FloatArray | None, k: int) -> Any:
        """Return the wrapped measurer's measurement of step ``k`` (and remember it)."""
        m = self.inner.measure(x_true, x_pred, k)
        self.last = (k, m)
        return m


class SimTelemetry:
    """Logs a :func:`~seaservo.sim.run_mission` run step by step.

    Use ``measurer`` (wraps the given one, or the true-state measurer when None) and
    ``on_step`` as the arguments of the same names of ``run_mission``; call
    :meth:`close` at the end. ``telemetry.logged`` counts the messages per type.
    """

    def __init__(self, cfg: Config, telemetry: Telemetry, measurer: Any = None) -> None:
        from seaservo.sim import TruthMeasurer

        self.cfg = cfg
        self.telemetry = telemetry
        self.measurer = _RecordingMeasurer(measurer or TruthMeasurer())
        self.dt = cfg.scenario.dt
        self.plan_id = 0
        self.wake_id = 0
        self._plan: Plan | None = None
        self.telemetry.log(Truth(stamp=time.monotonic(), k=0, state=list(cfg.scenario.x_in)))

    def on_step(self, k: int, x_next: FloatArray, V: FloatArray, plan: PlanResult | None) -> None:
        """Log step ``k``: the trigger (power, estimate, plan) if any, the command, the truth."""
        tel, stamp = self.telemetry, time.monotonic()
        last = self.measurer.last
        if last is not None and last[0] == k:
            self.measurer.last = None
            self.wake_id += 1
            tel.log(
                PowerCommand(stamp=stamp, k=k, target="vision", state="awake", wake_id=self.wake_id)
            )
            est = getattr(last[1], "estimate", None)
            tel.log(self._estimate(k, last[1], stamp), corners_px=getattr(est, "corners_px", None))
            until = k + (plan.d if plan is not None else 1)
            tel.log(
                PowerCommand(
                    stamp=stamp, k=k, target="vision", state="asleep", wake_id=0, until_k=until
                )
            )
        if plan is not None:
            self.plan_id += 1
            d = plan.d
            self._plan = Plan(
                stamp=stamp,
                k=k,
                plan_id=self.plan_id,
                k_start=plan.k_start,
                dt=self.dt,
                controls=plan.open_loop_controls.tolist(),
                states=plan.states[: d + 1].tolist(),
                d_i=d,
                solve_ms=max(0.0, plan.solve_ms),
                status=plan.status,  # type: ignore[arg-type]
                J=max(0.0, plan.cost),
            )
            tel.log(self._plan)
        u, w, r = (float(v) for v in V)
        held = self._plan is None or k >= self._plan.k_start + self._plan.d_i
        tel.log(
            Command(
                stamp=stamp,
                k=k,
                u=u,
                w=w,
                r=r,
                mode="guided",
                neutral=held and (u, w, r) == (0.0, 0.0, 0.0),
                plan_id=-1 if held else self._plan.plan_id,  # type: ignore[union-attr]
                reason="hold" if held else "plan",
            )
        )
        tel.log(Truth(stamp=stamp, k=k + 1, state=[float(v) for v in x_next]))

    def _estimate(self, k: int, m: Any, stamp: float) -> Estimate:
        """Return the Estimate message of the measurement ``m`` of step ``k``."""
        if m.state is None:
            return Estimate(stamp=stamp, k=k, ok=False, frame_stamp=stamp, reason=m.reason or "?")
        est = getattr(m, "estimate", None)
        msg = Estimate(
            stamp=stamp,
            k=k,
            ok=True,
            wake_id=self.wake_id,
            frame_stamp=stamp,
            state=[float(v) for v in m.state],
            covariance=[0.0] * 4,
            reproj_px=float(getattr(est, "reproj_px", 0.0)),
            n_corners=int(getattr(est, "n_corners", 0)),
            range_m=float(np.linalg.norm(np.asarray(m.state[:2], dtype=float))),
        )
        return msg

    def close(self) -> None:
        """Flush and close the recording."""
        self.telemetry.close()
