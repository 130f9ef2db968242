"""Can the vehicle hold station at x_d against the configured current, inside the view?

Owns: the static station-keeping analysis that the planner reports at start-up and that
the mission summary carries. Holding still against a current needs the surge along the
heading to cancel the current's horizontal component (sway is not actuated), so the
heading must point along the current; the field of view (8a) at x_d allows only a narrow
range of headings. A sideways current therefore cannot be held against: the MPC then
keeps every constraint but cannot converge, and this analysis says why.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from common.config import Config
from common.constraints import FovGeometry, state_constraints

__all__ = ["StationKeeping", "allowed_headings", "station_keeping"]


@dataclass(frozen=True)
class StationKeeping:
    """Result of the analysis. Angles in degrees, speeds in m/s.

    ``required_psi_deg``: heading that cancels the current with surge alone;
    ``allowed_psi_deg``: (lo, hi) headings at x_d that keep (8a)-(8c);
    ``required_u``, ``required_w``: surge and heave needed; ``feasible``; ``reason``.
    """

    feasible: bool
    required_psi_deg: float
    allowed_psi_deg: tuple[float, float]
    required_u: float
    required_w: float
    reason: str

    def as_dict(self) -> dict[str, Any]:
        """Return the result as a JSON-ready dict."""
        return asdict(self)


def allowed_headings(cfg: Config) -> tuple[float, float]:
    """Return the interval of psi (rad) at x_d's position that satisfies (8a)-(8c)."""
    geo = FovGeometry.from_config(cfg)
    xd = cfg.scenario.x_d
    psis = np.linspace(-geo.psi_max, geo.psi_max, 2001)
    ok = [min(state_constraints([xd[0], xd[1], xd[2], p], geo)) >= 0 for p in psis]
    good = psis[np.asarray(ok)]
    if good.size == 0:
        return (math.nan, math.nan)
    return (float(good.min()), float(good.max()))


def station_keeping(cfg: Config, current_speed: float | None = None) -> StationKeeping:
    """Return whether x_d can be held against the current of ``cfg`` (at its bound by
    default, or at ``current_speed`` m/s), and the headings and inputs that needs."""
    d = cfg.disturbance
    speed = d.current_bar if current_speed is None else current_speed
    beta, alpha = math.radians(d.current_beta_deg), math.radians(d.current_alpha_deg)
    cx = speed * math.cos(beta) * math.sin(alpha)
    cy = speed * math.sin(beta) * math.sin(alpha)
    cz = speed * math.cos(alpha)
    horizontal = math.hypot(cx, cy)
    # surge u along (cos psi, -sin psi) must cancel (cx, cy): u cos psi = -cx, u sin psi = cy
    psi = math.atan2(cy, -cx) if horizontal > 1e-12 else 0.0
    u = horizontal
    if psi > math.pi / 2:  # face the other way and back up instead
        psi, u = psi - math.pi, -u
    elif psi < -math.pi / 2:
        psi, u = psi + math.pi, -u
    lo, hi = allowed_headings(cfg)
    reasons = []
    if not (lo - 1e-9 <= psi <= hi + 1e-9):
        reasons.append(
            f"holding against the current needs psi = {math.degrees(psi):.1f} deg, "
            f"the field of view at x_d allows [{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg"
        )
    if abs(u) > cfg.limits.u_bar:
        reasons.append(f"needs surge {abs(u):.3f} m/s > u_bar {cfg.limits.u_bar}")
    if abs(cz) > cfg.limits.w_bar:
        reasons.append(f"needs heave {abs(cz):.3f} m/s > w_bar {cfg.limits.w_bar}")
    return StationKeeping(
        feasible=not reasons,
        required_psi_deg=math.degrees(psi),
        allowed_psi_deg=(math.degrees(lo), math.degrees(hi)),
        required_u=u,
        required_w=-cz,
        reason="; ".join(reasons) if reasons else "station can be held",
    )
