"""The one mapping between the paper's inputs and MAVLink's body frames and sticks.

Owns: how a control V = [u, w, r] of the paper (common/model.py) becomes a MAVLink
body-frame velocity set-point or a MANUAL_CONTROL stick set, and back; how the paper's
heading psi in the target frame G relates to MAVLink's NED yaw. Pure functions, no I/O.

Conventions (docs/vehicle.md has the same table):

- Paper, frame G: chi towards the target, y to starboard, z down (right-handed); psi
  positive turning to PORT (counter-clockwise seen from above). u: surge (m/s) along the
  heading; w: heave (m/s) positive DOWN; r = d psi / dt (rad/s) positive to PORT.
- MAVLink body FRD / BODY_NED: x forward, y right (starboard), z down; yaw and yaw rate
  positive CLOCKWISE seen from above (to starboard). NED yaw: 0 = north, positive east.
- Hence: vx = u, vy = 0 (sway is not actuated), vz = w, yaw_rate = -r.
- G is NED turned about the vertical by ``heading_of_chi`` (the NED yaw of G's chi axis):
  yaw_ned = heading_of_chi - psi, and psi = heading_of_chi - yaw_ned (wrapped).
- MANUAL_CONTROL (ArduSub): x forward thrust, y lateral (right), r yaw (right), each in
  -1000..1000; z vertical thrust in 0..1000, 500 neutral, above 500 = UP. With calibrated
  gains (stick units per m/s or rad/s): x = g_u u, y = 0, z = 500 - g_w w, r = -g_r r.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "MANUAL_XYR_MAX",
    "MANUAL_Z_MAX",
    "MANUAL_Z_NEUTRAL",
    "BodyVelocity",
    "ManualControl",
    "ManualGains",
    "body_to_paper",
    "clamp",
    "manual_control_to_paper",
    "paper_to_body",
    "paper_to_manual_control",
    "psi_from_yaw_ned",
    "wrap_pi",
    "yaw_ned_from_psi",
]

MANUAL_XYR_MAX = 1000
"""Largest magnitude of MANUAL_CONTROL x, y and r."""
MANUAL_Z_MAX = 1000
"""Largest MANUAL_CONTROL z (the smallest is 0)."""
MANUAL_Z_NEUTRAL = 500
"""MANUAL_CONTROL z that asks for no vertical thrust."""


@dataclass(frozen=True, slots=True)
class BodyVelocity:
    """A MAVLink body-frame velocity set-point: vx forward, vy right, vz down (m/s, FRD /
    BODY_NED) and yaw_rate (rad/s, positive clockwise seen from above)."""

    vx: float
    vy: float
    vz: float
    yaw_rate: float


@dataclass(frozen=True, slots=True)
class ManualControl:
    """MANUAL_CONTROL axes as ArduSub reads them: x, y, r in -1000..1000; z in 0..1000
    with 500 neutral (above 500 = up)."""

    x: int
    y: int
    z: int
    r: int


@dataclass(frozen=True, slots=True)
class ManualGains:
    """Calibrated MANUAL_CONTROL gains: stick units per m/s of surge (``u``), per m/s of
    heave (``w``, counted from the neutral 500) and per rad/s of yaw rate (``r``)."""

    u: float
    w: float
    r: float


def clamp(value: float, lo: float, hi: float) -> float:
    """Return ``value`` limited to [lo, hi]; NaN becomes the midpoint of [lo, hi]."""
    if value != value:  # NaN
        return 0.5 * (lo + hi)
    return lo if value < lo else hi if value > hi else value


def wrap_pi(angle: float) -> float:
    """Return ``angle`` (rad) wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def paper_to_body(u: float, w: float, r: float) -> BodyVelocity:
    """Return the MAVLink body-frame set-point (FRD, m/s and rad/s clockwise) for the
    paper's control (u surge m/s, w heave m/s down, r yaw rate rad/s to port)."""
    return BodyVelocity(vx=u, vy=0.0, vz=w, yaw_rate=-r)


def body_to_paper(vx: float, vz: float, yaw_rate: float) -> tuple[float, float, float]:
    """Return the paper's (u, w, r) for a body-frame velocity: vx forward (m/s), vz down
    (m/s), yaw_rate (rad/s, clockwise). Sway (vy) has no counterpart in the paper."""
    return (vx, vz, -yaw_rate)


def yaw_ned_from_psi(psi: float, heading_of_chi: float = 0.0) -> float:
    """Return the NED yaw (rad, clockwise from north, in [-pi, pi)) of a vehicle at
    heading ``psi`` in G, when G's chi axis points at NED yaw ``heading_of_chi``."""
    return wrap_pi(heading_of_chi - psi)


def psi_from_yaw_ned(yaw_ned: float, heading_of_chi: float = 0.0) -> float:
    """Return the heading psi in G (rad, positive to port, in [-pi, pi)) of a vehicle
    whose NED yaw is ``yaw_ned``; inverse of :func:`yaw_ned_from_psi`."""
    return wrap_pi(heading_of_chi - yaw_ned)


def _stick(value: float, lo: int, hi: int) -> int:
    """Return ``value`` rounded to an int in [lo, hi]; non-finite values give the centre."""
    if not math.isfinite(value):
        return (lo + hi) // 2
    return int(clamp(round(value), lo, hi))


def paper_to_manual_control(u: float, w: float, r: float, gains: ManualGains) -> ManualControl:
    """Return the MANUAL_CONTROL sticks for the paper's (u, w, r) with ``gains``.

    x = g_u u (forward), y = 0 (no sway), z = 500 - g_w w (w is positive down, z above
    500 is up), r = -g_r r (MAVLink yaw is clockwise). Every axis is rounded and clamped
    to its range, so the result is always a valid MANUAL_CONTROL; a non-finite input
    gives that axis' neutral.
    """
    return ManualControl(
        x=_stick(gains.u * u, -MANUAL_XYR_MAX, MANUAL_XYR_MAX),
        y=0,
        z=_stick(MANUAL_Z_NEUTRAL - gains.w * w, 0, MANUAL_Z_MAX),
        r=_stick(-gains.r * r, -MANUAL_XYR_MAX, MANUAL_XYR_MAX),
    )


def manual_control_to_paper(
    x: float, z: float, r: float, gains: ManualGains
) -> tuple[float, float, float]:
    """Return the paper's (u m/s, w m/s down, r rad/s to port) that MANUAL_CONTROL sticks
    (x, z, r) ask for under ``gains``; inverse of :func:`paper_to_manual_control` up to
    rounding. Sticks outside their ranges are clamped first."""
    xc = clamp(x, -MANUAL_XYR_MAX, MANUAL_XYR_MAX)
    zc = clamp(z, 0, MANUAL_Z_MAX)
    rc = clamp(r, -MANUAL_XYR_MAX, MANUAL_XYR_MAX)
    return (xc / gains.u, (MANUAL_Z_NEUTRAL - zc) / gains.w, -rc / gains.r)
