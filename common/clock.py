"""Mission time: the monotonic clock, the control step index k, and sleeping until a step.

Owns the one definition of k shared by every process: with the mission's step-0 time
``t0`` (monotonic s) and the sampling period ``dt`` (s), step k spans
``[t0 + k dt, t0 + (k + 1) dt)`` and ``k = floor((t - t0) / dt)``. ``time.monotonic`` is
one system-wide clock on Linux, so processes on one host agree on it; across hosts only
``k`` is comparable, and a stamp of another host is turned into one of ours only through
a :class:`PeerClock` (the offset of that host's monotonic clock, measured from the
messages it sends; docs/deploy.md "Mission clock across hosts").

Nothing here does I/O; sleeping waits on a :class:`threading.Event` (no busy wait), so a
sleeping service wakes at once when asked to stop.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["PeerClock", "StepClock", "now", "process_cpu_ms", "sleep_until"]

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


class PeerClock:
    """The offset of another host's monotonic clock from ours, measured from its messages.

    A message stamped ``remote`` (the sender's monotonic s) that arrived at ``local`` (ours)
    says ``remote - local = theta - delay``, with ``theta`` the true offset (the sender's
    clock minus ours) and ``delay >= 0`` its transport. The largest such sample of the
    last ``window_s`` seconds (at most ``max_samples`` of them) is :attr:`offset`, a lower
    bound of ``theta`` short of it by the smallest transport delay among them (the NTP
    clock filter's idea, one way): ~1 ms on a healthy tether, the relay's 20 ms on the
    test's delayed one. So :meth:`to_local` turns a sender's time into ours at most that
    much late, never early. The window follows the drift of two crystals (tens of ppm);
    a sample more than ``reset_after_s`` below the offset means the sender's clock went
    back (a reboot) or the message waited that long: the filter starts again from it (the
    next sample of the true clock, larger, takes over at once). A sample more than
    ``reset_after_s`` above the offset (a clock that jumped ahead, or one wrong stamp) is
    taken only once ``confirm`` samples in a row say so: a single message cannot move the
    offset far ahead.

    Thread-safe: :meth:`observe` runs in the bus's callback threads, the rest anywhere.
    """

    def __init__(
        self,
        window_s: float = 20.0,
        max_samples: int = 256,
        reset_after_s: float = 10.0,
        confirm: int = 3,
    ) -> None:
        if not (window_s > 0 and max_samples >= 1 and reset_after_s > 0 and confirm >= 1):
            raise ValueError(f"PeerClock({window_s}, {max_samples}, {reset_after_s}, {confirm})")
        self.window_s = window_s
        self.reset_after_s = reset_after_s
        self.confirm = confirm
        self._samples: deque[tuple[float, float]] = deque(maxlen=max_samples)
        self._ahead: list[tuple[float, float]] = []  # samples far above, not yet confirmed
        self._offset: float | None = None
        self._lock = threading.Lock()
        self.resets = 0
        self.held = 0  # samples far above the offset not (yet) taken

    def observe(self, remote: float, local: float) -> None:
        """Take the sample of a message stamped ``remote`` (sender's s) that arrived at
        ``local`` (our monotonic s); non-finite values are ignored."""
        if not (math.isfinite(remote) and math.isfinite(local)):
            return
        sample = remote - local
        with self._lock:
            if self._offset is not None and sample > self._offset + self.reset_after_s:
                self._ahead.append((local, sample))
                if len(self._ahead) < self.confirm:
                    self.held += 1
                    return
                self._samples.clear()  # confirmed: the sender's clock is now this far ahead
                self._samples.extend(self._ahead)
                self._ahead.clear()
                self.resets += 1
            else:
                self._ahead.clear()
                if self._offset is not None and sample < self._offset - self.reset_after_s:
                    self._samples.clear()
                    self.resets += 1
                self._samples.append((local, sample))
            while self._samples[0][0] < local - self.window_s:
                self._samples.popleft()
            self._offset = max(s for _, s in self._samples)

    @property
    def offset(self) -> float | None:
        """Return the measured offset (the sender's clock minus ours, s; a lower bound of
        the true one by the smallest transport delay), None before the first sample."""
        with self._lock:
            return self._offset

    def to_local(self, remote: float) -> float | None:
        """Return the sender's time ``remote`` (s) on our monotonic clock (late by at most
        the smallest transport delay of the window), None before the first sample."""
        offset = self.offset
        return None if offset is None else remote - offset

    def to_remote(self, local: float) -> float | None:
        """Return our time ``local`` (s) on the sender's clock (early by at most the
        smallest transport delay), None before the first sample."""
        offset = self.offset
        return None if offset is None else local + offset

    def reset(self) -> None:
        """Forget every sample (the sender is gone: its next session may be another host's
        clock)."""
        with self._lock:
            self._samples.clear()
            self._ahead.clear()
            self._offset = None
