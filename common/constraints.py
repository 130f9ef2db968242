"""State constraints (8a)-(8c) and input box (9), in the sign convention of docs/math.md.

Owns: the constraint functions ``g_i(x) >= 0`` of the state set X, their robust
tightening by a ball of position deviation (the sets X_j of Lemma 2), the violation
measures reported by a run, and the input box. The same formulas serve numpy (checks,
tests, reports) and CasADi (the OCP): every function takes the math module ``m`` to use.

Convention (docs/math.md, section 1): G is right-handed with chi towards the target's
face, y to starboard, z down; psi is positive turning to port, so the heading in the
chi-y plane is (cos psi, -sin psi). This is the paper's (3)/(8a) mirrored in y, the one
convention in which the experiment's printed x_in = [-1.2, 0.45, 0.1, 0.401] looks at the
target. In it (8a) reads

    8a_1:  y + chi tan(psi - a/2) - y_T >= 0     (starboard edge of the view)
    8a_2: -y - chi tan(psi + a/2) - y_T >= 0     (port edge of the view)

and (8b), (8c) are as printed. Valid while |psi| + a/2 < pi/2 (``psi_1``, ``psi_2``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

__all__ = [
    "CONSTRAINT_NAMES",
    "FovConfig",
    "FovGeometry",
    "input_violation",
    "psi_limit",
    "state_constraint_values",
    "state_constraints",
    "state_violation",
    "tightening",
]

#: Names of the state constraints, in the order ``state_constraints`` returns them.
CONSTRAINT_NAMES: tuple[str, ...] = ("8a_1", "8a_2", "8b_1", "8b_2", "8c", "psi_1", "psi_2")

#: Margin kept between |psi| + a/2 and pi/2, where tan in (8a) flips sign, rad (10 deg).
PSI_MARGIN = math.radians(10.0)


def psi_limit(a: float) -> float:
    """Return the largest |psi| (rad) for which (8a) is valid: pi/2 - a/2 - 10 deg."""
    return math.pi / 2 - a / 2 - PSI_MARGIN


class _TargetLike(Protocol):
    y_T: float
    z_T: float
    R_max: float


class FovConfig(Protocol):
    """What the constraints read of a config (``common.config.Config`` is one): the angles
    of view ``a``, ``b`` (rad) and ``target`` (y_T, z_T, R_max, m). A Protocol, so that this
    module needs nothing of the config module (which checks the start against it)."""

    @property
    def a(self) -> float: ...

    @property
    def b(self) -> float: ...

    @property
    def target(self) -> _TargetLike: ...


class FovGeometry:
    """The numbers the constraints need, taken once from a Config.

    Attributes: ``a``, ``b`` (rad), ``y_T``, ``z_T``, ``R_max`` (m), ``psi_max`` (rad).
    """

    __slots__ = ("R_max", "a", "b", "psi_max", "y_T", "z_T")

    def __init__(self, a: float, b: float, y_T: float, z_T: float, R_max: float) -> None:
        self.a, self.b, self.y_T, self.z_T, self.R_max = a, b, y_T, z_T, R_max
        self.psi_max = psi_limit(a)

    @classmethod
    def from_config(cls, cfg: FovConfig) -> FovGeometry:
        """Return the geometry of ``cfg`` (camera angles, target half-sizes, R_max)."""
        return cls(cfg.a, cfg.b, cfg.target.y_T, cfg.target.z_T, cfg.target.R_max)


def state_constraints(
    x: Any, geo: FovGeometry, rho: Any = 0.0, m: Any = np, dpsi: Any = 0.0
) -> list[Any]:
    """Return the values of the state constraints g_i(x) >= 0, tightened by ``rho`` and
    ``dpsi``.

    ``x`` = [chi, y, z, psi] in G (m, m, m, rad); ``rho`` is the radius (m) of a ball of
    position deviation (chi, y, z) that the constraint must tolerate (Lemma 2), ``dpsi``
    (rad) a deviation of the heading (a measurement's yaw error, the thrust lag). Each FOV
    value is the distance (scaled by the edge's normal length) from x to the edge of the
    view, so a ball of radius ``rho`` around x satisfies the untightened constraint exactly
    when the tightened value is >= 0. With ``dpsi`` the (8a) rows are evaluated at the
    heading of the interval [psi - dpsi, psi + dpsi] where they are smallest (8a_1 at
    psi + dpsi, 8a_2 at psi - dpsi: both are monotone in psi on X while rho < |chi|, and
    |chi| >= y_T / tan(a/2) on X), and the psi limits shrink by ``dpsi``; (8b), (8c) do not
    depend on psi. ``m`` is ``numpy`` or ``casadi``. Order: :data:`CONSTRAINT_NAMES`.
    Units: m (8a, 8b), m^2 (8c), rad (psi limits).
    """
    chi, y, z, psi = x[0], x[1], x[2], x[3]
    t1 = m.tan(psi + dpsi - geo.a / 2)
    t2 = m.tan(psi - dpsi + geo.a / 2)
    tb = math.tan(geo.b / 2)
    nb = math.sqrt(1.0 + tb * tb)
    g_8a_1 = y + chi * t1 - geo.y_T - rho * m.sqrt(1.0 + t1 * t1)
    g_8a_2 = -y - chi * t2 - geo.y_T - rho * m.sqrt(1.0 + t2 * t2)
    g_8b_1 = -z - chi * tb - geo.z_T - rho * nb
    g_8b_2 = z - chi * tb - geo.z_T - rho * nb
    reach = geo.R_max - rho
    g_8c = reach * reach - chi * chi - y * y
    g_psi_1 = geo.psi_max - psi - dpsi
    g_psi_2 = geo.psi_max + psi - dpsi
    return [g_8a_1, g_8a_2, g_8b_1, g_8b_2, g_8c, g_psi_1, g_psi_2]


def tightening(
    base: npt.ArrayLike,
    lag0: npt.ArrayLike,
    *,
    dt: float,
    sway: float,
    drift: float,
    tau: float,
    box: Sequence[float],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Return (rho (N,), dpsi (N,)), the tightening of X_1..X_N (m, rad) (docs/math.md 8.2).

    ``base`` (N+1, 4): the bound of what the initial errors (measurement, estimate) do to
    the prediction j steps ahead, per axis (chi, y, z, psi); ``lag0`` (3,) the thrust lag's
    velocity error now; ``sway`` (m/step) the sway's bound, ``drift`` (m/step^2) the
    current's rate bound, ``tau`` (s) the thrust lag, ``box`` (u_bar, w_bar, r_bar). rho_j =
    ||base_j|| + j sway + j(j-1)/2 drift + the surge's heading error at u_bar + a lag
    allowance of one full-box change tau (|lag0| + box); dpsi_j = base_j,psi + tau (|lag0_r|
    + r_bar). What a plan really needs is checked after the solve
    (``services.planner.certificate.certify``); this only has to be large enough for most.
    """
    b = np.asarray(base, dtype=float)
    lag = np.abs(np.asarray(lag0, dtype=float))
    N = b.shape[0] - 1
    j = np.arange(1, N + 1, dtype=float)
    u_bar, w_bar, r_bar = (float(v) for v in box)
    dpsi = b[1:, 3] + tau * (lag[2] + r_bar)
    yaw = u_bar * dt * np.cumsum(dpsi)
    lag_pos = tau * (lag[0] + u_bar) + tau * (lag[1] + w_bar)
    rho = np.linalg.norm(b[1:, :3], axis=1) + j * sway + j * (j - 1) / 2.0 * drift + yaw + lag_pos
    return rho, dpsi


def state_constraint_values(x: Sequence[float], cfg: FovConfig) -> dict[str, float]:
    """Return {constraint name: value} of the untightened constraints at ``x`` (numpy)."""
    geo = FovGeometry.from_config(cfg)
    vals = state_constraints([float(v) for v in x], geo)
    return {n: float(v) for n, v in zip(CONSTRAINT_NAMES, vals, strict=True)}


def state_violation(x: npt.ArrayLike, geo: FovGeometry) -> float:
    """Return the largest violation of (8a)-(8c) and the psi limits at ``x`` (0 when none).

    ``x`` is one state [chi, y, z, psi] or an array of shape (n, 4); units as the
    constraint values (m for the FOV edges).
    """
    arr = np.atleast_2d(np.asarray(x, dtype=float))
    vals = np.array(state_constraints([arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]], geo))
    return float(max(0.0, -np.min(vals)))


def input_violation(V: npt.ArrayLike, bounds: Sequence[float]) -> float:
    """Return the largest excess of |V_i| over its bound (9) (0 when inside the box).

    ``V`` is [u, w, r] or an array (n, 3); ``bounds`` = (u_bar, w_bar, r_bar).
    """
    arr = np.atleast_2d(np.asarray(V, dtype=float))
    excess = np.abs(arr) - np.asarray(bounds, dtype=float)[None, :]
    return float(max(0.0, np.max(excess)))
