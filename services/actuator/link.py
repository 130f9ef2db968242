"""The actuator's vehicle link: the protocol the service drives, and the link that logs.

Owns :class:`VehicleLink` (what the service needs of a vehicle: start / arm, one velocity
or neutral command per step, housekeeping, stop / disarm), :class:`LinkStatus`, the
severities of what the pilot is told, and :class:`LoggingLink` (records what it would
send: tests and dry runs). The MAVLink implementation, and :func:`open_link` which picks
the link named by ``[actuator] link``, are in ``services.actuator.mavlink_link``.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from common.config import Limits

__all__ = [
    "SEVERITY_INFO",
    "SEVERITY_NOTICE",
    "SEVERITY_WARNING",
    "LinkStatus",
    "LoggingLink",
    "SentCommand",
    "VehicleLink",
]

log = logging.getLogger("seaservo.actuator.link")

#: MAV_SEVERITY of what the actuator tells the pilot (VehicleLink.notify)
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6


class VehicleLink(Protocol):
    """What the actuator service needs of the vehicle.

    ``start`` brings the link up (handshake: the vehicle heard, its telemetry set up, and
    engaged if it can be: with ``mavlink.engage = "auto"`` by arming it, with "pilot" only
    when the pilot armed it in our mode); ``send_velocity`` commands (u m/s surge, w m/s
    heave down, r rad/s yaw rate) and returns what actually left (after the link's own
    clamping); ``send_neutral`` commands zero; ``poll`` does the link's housekeeping
    (heartbeat, telemetry) without blocking; ``close`` releases the link (disarming what it
    armed, best effort); ``reconnect`` re-does the handshake after the vehicle was lost and
    heard again, or handed over (raises if it fails); ``interrupt`` makes a ``start`` or
    ``reconnect`` in progress (and any later one) raise at once: a stop request does not
    wait for a silent vehicle (safe from a signal handler); ``notify`` tells the pilot's
    GCS a change of state (STATUSTEXT, rate-limited); ``send_named_values`` sends figures
    for the pilot's GCS (NAMED_VALUE_FLOAT); ``counters`` returns the link's own counts
    (what it dropped or ignored of the traffic it received), for the actuator's Health.
    """

    mode: str  # "guided" or "manual": how commands go out (Command.mode)

    def start(self) -> None: ...

    def reconnect(self) -> None: ...

    def interrupt(self) -> None: ...

    def send_velocity(self, u: float, w: float, r: float) -> tuple[float, float, float]: ...

    def send_neutral(self) -> None: ...

    def poll(self) -> None: ...

    def close(self) -> None: ...

    def status(self) -> LinkStatus | None: ...

    def notify(self, text: str, severity: int) -> None: ...

    def send_named_values(self, values: Mapping[str, float]) -> None: ...

    def counters(self) -> dict[str, int]: ...


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """What a link knows of the vehicle: ``armed``, ``mode`` (autopilot mode name),
    ``attitude`` [roll, pitch, yaw] (rad, NED body; None before telemetry), ``depth`` (m,
    positive down; None before telemetry), ``battery_v`` (V, -1 unknown), ``link_ok``
    (the vehicle's heartbeat is fresh), ``heartbeat_age_s`` (s), ``taken_over`` why the
    vehicle is not under our control with its heartbeat fresh ("" while it is ours: see
    :attr:`services.actuator.mavlink_link.MavlinkLink.taken_over`), ``engaged`` whether
    commands reach the vehicle now."""

    armed: bool
    mode: str
    attitude: tuple[float, float, float] | None
    depth: float | None
    battery_v: float
    link_ok: bool
    heartbeat_age_s: float
    taken_over: str
    engaged: bool = False


@dataclass(frozen=True, slots=True)
class SentCommand:
    """One command a :class:`LoggingLink` would have sent: monotonic time ``t`` (s),
    ``u``, ``w``, ``r`` (m/s, m/s, rad/s), ``neutral``."""

    t: float
    u: float
    w: float
    r: float
    neutral: bool


def _clamp(value: float, bound: float) -> float:
    return -bound if value < -bound else bound if value > bound else value


class LoggingLink:
    """A link that sends nothing: it records each command (the last ``maxlen``) and logs it
    at DEBUG. It clamps to the input box like the MAVLink link, and sends neutral for a
    non-finite control, so it reports exactly what a vehicle would have been told."""

    mode = "guided"

    def __init__(self, limits: Limits, maxlen: int = 10_000) -> None:
        self.limits = limits
        self.sent: deque[SentCommand] = deque(maxlen=maxlen)
        self.texts: deque[str] = deque(maxlen=100)
        self.armed = False
        self.closed = False

    def start(self) -> None:
        """Pretend to arm."""
        self.armed = True
        log.info("logging link: armed (nothing is sent)")

    def send_velocity(self, u: float, w: float, r: float) -> tuple[float, float, float]:
        """Record (u, w, r) clamped to the box; return what was recorded (m/s, m/s, rad/s)."""
        lim = self.limits
        if not all(math.isfinite(v) for v in (u, w, r)):
            u = w = r = 0.0
        sent = (_clamp(u, lim.u_bar), _clamp(w, lim.w_bar), _clamp(r, lim.r_bar))
        neutral = sent == (0.0, 0.0, 0.0)
        self.sent.append(SentCommand(time.monotonic(), *sent, neutral))
        log.debug("logging link: u=%.4f w=%.4f r=%.4f", *sent)
        return sent

    def send_neutral(self) -> None:
        """Record a neutral (zero) command."""
        self.send_velocity(0.0, 0.0, 0.0)

    def reconnect(self) -> None:
        """Nothing to re-do: a LoggingLink never loses its vehicle."""

    def interrupt(self) -> None:
        """Nothing to interrupt: a LoggingLink starts at once."""

    def poll(self) -> None:
        """Nothing to do."""

    def close(self) -> None:
        """Pretend to disarm; idempotent."""
        self.armed = False
        self.closed = True

    def status(self) -> LinkStatus | None:
        """A LoggingLink has no vehicle: no status."""
        return None

    def notify(self, text: str, severity: int) -> None:
        """Record and log ``text`` (what the pilot would be told)."""
        self.texts.append(text)
        log.info("logging link: to the pilot (severity %d): %s", severity, text)

    def send_named_values(self, values: Mapping[str, float]) -> None:
        """Nothing to send them to."""

    def counters(self) -> dict[str, int]:
        """Return no counts: nothing is received."""
        return {}
