"""Mission time: the monotonic clock, the control step index k, and sleeping until a step.

Owns the one definition of k shared by every process: with the mission's step-0 time
``t0`` (monotonic s) and the sampling period ``dt`` (s), step k spans
``[t0 + k dt, t0 + (k + 1) dt)`` and ``k = floor((t - t0) / dt)``. ``time.monotonic`` is
one system-wide clock on Linux, so processes on one host agree on it; across hosts only
``k`` is comparable.

Nothing here does I/O; sleeping waits on a :class:`threading.Event` (no busy wait), so a
sleeping service wakes at once when asked to stop.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["StepClock", "now", "process_cpu_ms", "sleep_until"]

#: Tolerance (in steps) of the floor in :meth:`StepClock.step_at`, so that
#: ``step_at(time_of(k)) == k`` despite rounding.
_EPS_STEPS = 1e-9


def now() -> float:
    """Return the monotonic clock, s (the ``stamp`` of every message)."""
    return time.monotonic()


def process_cpu_ms() -> int:
    """Return the CPU time this process has used (user + system, all threads), ms: the
    ``cpu_ms`` counter of every service's Health (the recorder plots its rate)."""
    return round(1e3 * time.process_time())


def sleep_until(
    t: float, stop: threading.Event | None = None, clock: Callable[[], float] = time.monotonic
) -> bool:
    """Sleep until ``clock() >= t`` (monotonic s) without busy-waiting.

    Returns True when the time was reached, False at once when ``stop`` is set (before
    or during the wait).
    """
    waiter = stop if stop is not None else threading.Event()
    while True:
        if stop is not None and stop.is_set():
            return False
        remaining = t - clock()
        if remaining <= 0.0:
            return True
        # Event.wait may return a little early; the loop re-checks the clock.
        if waiter.wait(remaining) and stop is not None:
            return False


@dataclass(frozen=True)
class StepClock:
    """The step index of one mission: step-0 time ``t0`` (monotonic s), period ``dt`` (s)."""

    t0: float
    dt: float
    clock: Callable[[], float] = field(default=time.monotonic, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"StepClock needs finite t0 and dt > 0, got {self.t0}, {self.dt}")

    @classmethod
    def starting_now(cls, dt: float, delay: float = 0.0) -> StepClock:
        """Return a clock whose step 0 starts ``delay`` s from now."""
        return cls(time.monotonic() + delay, dt)

    def step_at(self, t: float) -> int:
        """Return the step k containing monotonic time ``t`` (negative before ``t0``)."""
        return math.floor((t - self.t0) / self.dt + _EPS_STEPS)

    def step_now(self) -> int:
        """Return the current step k."""
        return self.step_at(self.clock())

    def time_of(self, k: int) -> float:
        """Return the monotonic time (s) at which step ``k`` starts."""
        return self.t0 + k * self.dt

    def until(self, k: int) -> float:
        """Return the seconds from now to the start of step ``k`` (negative if past)."""
        return self.time_of(k) - self.clock()

    def sleep_until_step(self, k: int, stop: threading.Event | None = None) -> bool:
        """Sleep until step ``k`` starts; return False if ``stop`` was set first."""
        return sleep_until(self.time_of(k), stop, self.clock)
