"""Render-then-estimate, for the one-process closed loop (``seaservo sim --vision``).

Owns: :class:`VisionMeasurer`, which renders simplant's camera frame at the true state and
returns what vision's estimator makes of it — the planner sees only that, never the truth —
and keeps the count of frames processed and the estimate errors (estimate vs truth) for
the mission summary. It has the shape of :class:`seaservo.loop.mission.Measurer`: an
attribute ``frames`` and ``measure(x_true, x_pred, k)`` returning an object with ``state``
(array or None), ``reason`` and ``estimate`` (the estimator's result, from which
:func:`seaservo.loop.mission.estimate_of` takes vision's own Estimate message).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from common.optics import wrap_angle
from services.simplant.camera import UnderwaterCamera
from services.vision.estimator import (
    NoEstimate,
    PoseEstimate,
    PoseEstimator,
    use_one_opencv_thread,
)

if TYPE_CHECKING:
    from common.config import Config

__all__ = ["VisionMeasurement", "VisionMeasurer"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class VisionMeasurement:
    """One measurement: ``state`` [chi, y, z, psi] in G (m, rad) or None with ``reason``
    (a :class:`~services.vision.estimator.Reason` value); ``estimate`` the full result."""

    state: FloatArray | None
    reason: str
    estimate: PoseEstimate | NoEstimate


@dataclass
class VisionMeasurer:
    """Renders the frame at the true state and estimates the state from it.

    ``cfg`` gives the camera, the water, the target and the estimator; ``seed`` the
    camera's noise and marine snow. Frame k of the mission uses frame index k.
    """

    cfg: Config
    seed: int = 0
    frames: int = 0
    position_errors: list[float] = field(default_factory=list)
    yaw_errors: list[float] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        use_one_opencv_thread()  # docs/performance.md: less CPU per frame, same wall time
        self.camera = UnderwaterCamera(self.cfg, self.seed)
        self.estimator = PoseEstimator(self.cfg)

    def measure(
        self,
        x_true: Sequence[float] | FloatArray,
        x_pred: Sequence[float] | FloatArray | None,
        k: int,
    ) -> VisionMeasurement:
        """Return the estimate from the frame rendered at ``x_true`` for step ``k``.

        ``x_pred`` (the planner's prediction, or None) guides the region of interest and
        the choice between the two planar solutions. Never raises.
        """
        x = np.asarray(x_true, dtype=float)
        image = self.camera.render(x, k)
        self.frames += 1
        result = self.estimator.estimate(image, x_pred)
        if isinstance(result, NoEstimate):
            self.failures[result.reason.value] = self.failures.get(result.reason.value, 0) + 1
            return VisionMeasurement(None, result.reason.value, result)
        est = result.x
        self.position_errors.append(float(np.linalg.norm(est[:3] - x[:3])))
        self.yaw_errors.append(abs(wrap_angle(float(est[3] - x[3]))))
        return VisionMeasurement(est, "", result)

    def error_summary(self) -> dict[str, dict[str, float]]:
        """Return {"position_m": {"median", "p95"}, "yaw_rad": {"median", "p95"}} of the
        accepted estimates against the truth (NaN when there were none)."""

        def stats(values: list[float]) -> dict[str, float]:
            if not values:
                return {"median": math.nan, "p95": math.nan}
            arr = np.asarray(values)
            return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95))}

        return {"position_m": stats(self.position_errors), "yaw_rad": stats(self.yaw_errors)}
