"""Rendered frames as a frame source: simplant's camera along a list of states.

Owns :class:`SimulatedSource`, a :class:`services.vision.sources.FrameSource` whose frames
are rendered by the simulated camera (``services.simplant.camera``) at given true states,
so that a recorded tank run, a camera and the simulation all reach the estimator as the
same :class:`~services.vision.sources.CapturedFrame`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from services.simplant.camera import UnderwaterCamera
from services.vision.sources import CapturedFrame, SourceBase

__all__ = ["SimulatedSource"]


class SimulatedSource(SourceBase):
    """Frames rendered by the simulated camera along ``states`` (one frame per state).

    Frame k is ``camera.render(states[k], first_index + k)`` at time k * dt (s).
    """

    def __init__(
        self,
        camera: UnderwaterCamera,
        states: Iterable[Sequence[float]],
        dt: float,
        first_index: int = 0,
    ) -> None:
        self.camera = camera
        self._states = iter(states)
        self.dt = float(dt)
        self._k = 0
        self._first = int(first_index)

    def read(self) -> CapturedFrame | None:
        """Return the next rendered frame with its true state, or None after the last."""
        x = next(self._states, None)
        if x is None:
            return None
        truth = (float(x[0]), float(x[1]), float(x[2]), float(x[3]))
        k = self._k
        self._k += 1
        image = self.camera.render(truth, self._first + k)
        return CapturedFrame(index=k, t_s=k * self.dt, image=image, truth=truth)
