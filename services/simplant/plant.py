"""The simulated vehicle: the perturbed plant (6) = nominal kinematics (3) + sway (2) + current (5).

Owns: the true state, the disturbance processes and their random generator (one seed per
plant, so a run is reproducible). Pure: no I/O, no clock; ``step`` advances one period dt.

Disturbances (docs/math.md section 2):
- sway v (m/s) along the body's starboard axis: a Munk-like coupling of surge and yaw rate
  plus a slowly varying term, clipped to ``sway_bar`` and faded out near x_d, so that it is
  a bounded perturbation that vanishes at the origin of the error (paper, after (2));
- current delta_c (m/s): an Ornstein-Uhlenbeck variation around ``current_mean``, followed
  no faster than ``current_rate_bar`` (m/s^2: the "slowly varying" current of the paper,
  formalised as a rate bound, docs/math.md section 7) and clipped to [0, ``current_bar``],
  with the fixed direction (beta, alpha) of (5); ``current_steps`` add deliberate steps of
  the speed at given mission times (they break the rate bound on purpose: fault injection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from common.config import Config
from common.model import current_step, nominal_step, sway_step

__all__ = ["DisturbanceSample", "Plant"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class DisturbanceSample:
    """The disturbance applied during one step: sway ``v`` and current speed ``delta_c``
    (m/s), and ``omega`` = g + delta of (6), the displacement in G (m) over that step."""

    v: float
    delta_c: float
    omega: tuple[float, float, float, float]


class Plant:
    """The perturbed plant (6), stepped at dt with saturated inputs."""

    def __init__(self, cfg: Config, seed: int | None = None, x0: npt.ArrayLike | None = None):
        self._cfg = cfg
        self._dist = cfg.disturbance
        self._dt = cfg.scenario.dt
        self._bounds = np.array([cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar])
        self._xd = np.asarray(cfg.scenario.x_d, dtype=float)
        self._rng = np.random.default_rng(cfg.scenario.seed if seed is None else seed)
        self._x = np.asarray(cfg.scenario.x_in if x0 is None else x0, dtype=float).copy()
        self._delta_c = min(self._dist.current_mean, self._dist.current_bar)
        self._ou = self._delta_c  # the OU variation that the current follows, rate limited
        #: the mean of the current's slow variation, m/s (disturbance.current_mean, moved by
        #: disturbance.current_steps and set by simplant.current_changes)
        self.current_mean = self._dist.current_mean
        self._steps_done = 0  # steps of the plant taken (mission time = steps * dt)
        self._sway_slow = 0.0
        self._beta = math.radians(self._dist.current_beta_deg)
        self._alpha = math.radians(self._dist.current_alpha_deg)
        self.last: DisturbanceSample | None = None

    @property
    def state(self) -> FloatArray:
        """The true state [chi, y, z, psi] in G (m, m, m, rad); a copy."""
        return self._x.copy()

    def _advance_current(self) -> float:
        """Advance the current speed by one step and return it, m/s, in [0, bar].

        The OU variation moves around the mean; the speed follows it by at most
        ``current_rate_bar * dt`` per step (the rate bound the certificate assumes), except
        at a step of ``current_steps``, which moves the mean and the speed at once.
        """
        d = self._dist
        t = self._steps_done * self._dt
        for t_step, change in d.current_steps:
            if t - 0.5 * self._dt < t_step <= t + 0.5 * self._dt:
                self.current_mean += change
                self._ou += change
                self._delta_c += change
        if d.current_variation > 0:
            a = math.exp(-self._dt / d.current_tau_s)
            noise = d.current_variation * math.sqrt(1 - a * a) * self._rng.standard_normal()
            self._ou = self.current_mean + a * (self._ou - self.current_mean) + noise
        else:
            self._ou = self.current_mean
        limit = d.current_rate_bar * self._dt
        self._delta_c += float(np.clip(self._ou - self._delta_c, -limit, limit))
        self._delta_c = float(np.clip(self._delta_c, 0.0, d.current_bar))
        return self._delta_c

    def current_velocity(self, speed: float | None = None) -> FloatArray:
        """Return the current's velocity in G (m/s, 3 entries) at ``speed`` (m/s; default
        the speed of the last step), eq. (5) divided by dt."""
        v = (self.last.delta_c if self.last else self._delta_c) if speed is None else speed
        return current_step(v, self._beta, self._alpha, 1.0)[:3]

    def _sway(self, V: FloatArray) -> float:
        """Return the sway velocity v (m/s) for this step: bounded by sway_bar, vanishing
        at the origin of the error."""
        d = self._dist
        a = math.exp(-self._dt / 5.0)  # the slow sway term has a 5 s correlation time
        self._sway_slow = a * self._sway_slow + d.sway_noise * math.sqrt(1 - a * a) * float(
            self._rng.standard_normal()
        )
        raw = d.sway_coupling_s * V[0] * V[2] + self._sway_slow
        fade = min(1.0, float(np.linalg.norm(self._x - self._xd)) / d.sway_scale_m)
        return float(np.clip(raw, -d.sway_bar, d.sway_bar) * fade)

    def step(self, V: npt.ArrayLike) -> FloatArray:
        """Apply the input V = [u, w, r] (saturated to the box (9)) for one period and
        return the new true state, eq. (6): x+ = f(x, V) + g(x, v) + delta."""
        Vc = np.clip(np.asarray(V, dtype=float), -self._bounds, self._bounds)
        if not np.all(np.isfinite(Vc)):
            Vc = np.zeros(3)
        v = self._sway(Vc)
        delta_c = self._advance_current()
        g = sway_step(self._x, v, self._dt)
        delta = current_step(delta_c, self._beta, self._alpha, self._dt)
        omega = g + delta
        self._x = np.asarray(nominal_step(self._x, Vc, self._dt), dtype=np.float64) + omega
        self._steps_done += 1
        self.last = DisturbanceSample(v, delta_c, (omega[0], omega[1], omega[2], omega[3]))
        return self._x.copy()
