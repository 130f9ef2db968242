"""The vehicle's kinematic model (2)/(3)/(6) and the constants of the paper's analysis.

Owns: the nominal discrete-time kinematics f(x, V) of (3), the sway term g(x, v) of (2),
the current term delta of (5), the Lipschitz constants of Lemma 1, Lemma 4 and
Assumption 3 (the paper's and tight ones from the model), and the deviation bound of
Lemma 2. Pure functions; ``m`` selects numpy or casadi where a formula is shared.

Convention (docs/math.md section 1): state x = [chi, y, z, psi] in the target frame G
(chi towards the target, y to starboard, z down; m) with psi (rad) positive to port;
input V = [u, w, r]: surge (m/s, along the heading), heave (m/s, positive down) and
yaw rate (rad/s, d psi/dt). Heading in the chi-y plane: (cos psi, -sin psi); body
starboard axis: (sin psi, cos psi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from common.config import Config

__all__ = [
    "Constants",
    "constants_from_config",
    "current_step",
    "deviation_bounds",
    "nominal_step",
    "rollout",
    "sway_step",
    "tight_lipschitz_f",
    "ultimate_level",
]

FloatArray = npt.NDArray[np.float64]


def nominal_step(x: Any, V: Any, dt: float, m: Any = np) -> list[Any]:
    """Return x_{k+1} = f(x_k, V_k) of the nominal model (3), in G (m, rad).

    ``x`` = [chi, y, z, psi], ``V`` = [u, w, r]; ``m`` is numpy or casadi.
    """
    chi, y, z, psi = x[0], x[1], x[2], x[3]
    u, w, r = V[0], V[1], V[2]
    return [
        chi + u * m.cos(psi) * dt,
        y - u * m.sin(psi) * dt,
        z + w * dt,
        psi + r * dt,
    ]


def sway_step(x: npt.ArrayLike, v: float, dt: float) -> FloatArray:
    """Return g(x_k, v_k) of (2): the displacement (m) in G caused by sway ``v`` (m/s).

    Sway is along the body's starboard axis (sin psi, cos psi); no z or psi component.
    """
    psi = float(np.asarray(x, dtype=np.float64)[3])
    return np.array([v * math.sin(psi) * dt, v * math.cos(psi) * dt, 0.0, 0.0])


def current_step(delta_c: float, beta: float, alpha: float, dt: float) -> FloatArray:
    """Return delta_k of (5): the displacement (m) in G caused by a current of speed
    ``delta_c`` (m/s) with direction ``beta`` in the chi-y plane and ``alpha`` from the z
    axis (rad)."""
    return np.array(
        [
            delta_c * math.cos(beta) * math.sin(alpha) * dt,
            delta_c * math.sin(beta) * math.sin(alpha) * dt,
            delta_c * math.cos(alpha) * dt,
            0.0,
        ]
    )


def rollout(x0: npt.ArrayLike, controls: npt.ArrayLike, dt: float) -> FloatArray:
    """Return the nominal predictions x_hat(k+j|k), j = 0..n, under ``controls`` (n, 3).

    Shape (n + 1, 4); row 0 is ``x0``. Units as the state.
    """
    V = np.asarray(controls, dtype=float).reshape(-1, 3)
    out = np.empty((V.shape[0] + 1, 4))
    out[0] = np.asarray(x0, dtype=float)
    for j in range(V.shape[0]):
        out[j + 1] = nominal_step(out[j], V[j], dt)
    return out


def tight_lipschitz_f(u_bar: float, dt: float) -> float:
    """Return the Lipschitz constant of (3) in x over X x V_set, dimensionless.

    The Jacobian is I + c e_psi-column with c = |u| dt, whose largest singular value is
    c/2 + sqrt(1 + c^2/4); it is largest at |u| = u_bar (docs/math.md section 3).
    """
    c = u_bar * dt
    return c / 2 + math.sqrt(1 + c * c / 4)


def deviation_bounds(w_bar_total: float, L_f: float, n: int) -> FloatArray:
    """Return rho_j = sum_{i<j} L_f^i w_bar, j = 0..n, the bound of Lemma 2 (11), m.

    rho_0 = 0; rho_j bounds ||x_{k+j} - x_hat(k+j|k)|| for a measured x_k.
    """
    powers = L_f ** np.arange(n, dtype=float)
    return np.concatenate([[0.0], np.cumsum(powers) * w_bar_total])


@dataclass(frozen=True)
class Constants:
    """The constants of the paper's analysis for one config and one constant set.

    ``L_f`` (Lemma 1, dimensionless), ``L_F`` (Lemma 4, cost units per m), ``L_E``
    (Assumption 3), ``w_bar_total`` (bound of ||omega_k||, m per step, eq. 4-6),
    ``L_f_tight`` (from the model: what the tightening X_j always uses), ``kind``.
    """

    kind: str
    L_f: float
    L_F: float
    L_E: float
    L_f_tight: float
    w_bar_total: float
    q_min: float


def constants_from_config(cfg: Config, kind: str | None = None) -> Constants:
    """Return the constants for ``cfg`` and the set ``kind`` ("tight" or "paper").

    paper: L_f of Lemma 1, L_F of (13), L_E = 2 eps_0 sigma_max(P) (Assumption 3).
    tight: L_f = sigma_max of the Jacobian of (3); L_F = 2 sigma_max(Q) max_X ||x - x_d||,
    the Lipschitz constant of e'Qe over X (the paper's (13) uses ||x|| with x_d = 0);
    L_E as the paper's, eps_0 from the config.
    """
    kind = kind or cfg.mpc.constants
    dt = cfg.scenario.dt
    u_bar = cfg.limits.u_bar
    sq = max(cfg.cost.Q)
    sp = max(cfg.cost.P)
    R_max = cfg.target.R_max
    z_max = R_max * math.tan(cfg.b / 2)
    w_bar_total = (cfg.disturbance.sway_bar + cfg.disturbance.current_bar) * dt
    q_min = min(*cfg.cost.Q, *cfg.cost.R)
    L_f_tight = tight_lipschitz_f(u_bar, dt)
    L_E = 2 * cfg.mpc.eps_0 * sp
    if kind == "paper":
        L_f = math.sqrt(max(8.0, 8.0 * (u_bar * dt) ** 2) + 1.0)
        L_F = 2 * math.sqrt(R_max**2 + z_max**2 + (math.pi / 2) ** 2) * sq
    elif kind == "tight":
        from common.constraints import psi_limit

        xd = cfg.scenario.x_d
        psi_max = psi_limit(cfg.a)
        # Farthest point of the bounding box of X from x_d.
        d_chi = max(abs(-R_max - xd[0]), abs(0.0 - xd[0]))
        d_y = R_max + abs(xd[1])
        d_z = z_max + abs(xd[2])
        d_psi = psi_max + abs(xd[3])
        L_f = L_f_tight
        L_F = 2 * sq * math.sqrt(d_chi**2 + d_y**2 + d_z**2 + d_psi**2)
    else:
        raise ValueError(f"unknown constant set {kind!r}")
    return Constants(kind, L_f, L_F, L_E, L_f_tight, w_bar_total, q_min)


def ultimate_level(cfg: Config) -> float:
    """Return the ultimate level J_ub of the self-triggered rule (cost units).

    ``trigger.ultimate_scaling = "fixed"`` (default): J_ub = ``ultimate_level`` whatever
    the bounds. ``"disturbance"``: J_ub = ``ultimate_level`` x
    (sway_bar + current_bar) / ``ultimate_reference_mps``, i.e. proportional to the
    disturbance bound w_bar that the worst-case increase I(d) of docs/math.md section 5
    is proportional to (to first order), so that near x_d the rule certifies the same
    open-loop runs at every disturbance size while the set it lets the vehicle drift in
    shrinks with the disturbance, as periodic MPC's error does (docs/math.md section 5
    for its price in calm water).
    """
    t = cfg.trigger
    if t.ultimate_scaling == "fixed":
        return t.ultimate_level
    w = cfg.disturbance.sway_bar + cfg.disturbance.current_bar
    return t.ultimate_level * w / t.ultimate_reference_mps
