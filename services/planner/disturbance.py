"""The current estimate: offset-free MPC's disturbance, from the innovation at each trigger.

Owns :class:`CurrentEstimator`, a pure observer (no I/O, no clock) that the planner runs at
every trigger (docs/math.md section 7):

- the model: the current displaces the vehicle by ``c`` (m per step, in G's chi, y, z) at
  every step, slowly varying: ``|c_{k+1} - c_k| <= current_rate_bar dt^2`` per axis (the
  paper's "slowly varying", formalised as a rate bound on the current's velocity);
- the innovation: at a trigger, the measured state minus the last plan's prediction of it
  (the plan is rolled out from the observer's state with the estimate, so the innovation
  is the estimate's residual over the ``n`` steps since, plus sway, plus the measurement's
  error, plus what the heading error and the thrust lag did);
- the update, per axis a two-state Kalman filter (position and current; the heading with
  position only: no current turns the vehicle): ``p += K_p nu``, ``c += K_c nu`` with gains
  from a random walk of ``estimator.random_walk`` against the variances vision reports, the
  current's change capped at ``estimator.max_jump`` per trigger; the planner solves from the
  filtered state, so a noisy measurement moves the plan by ``K_p nu``, not by ``nu``;
- the bound, deterministic whatever the gains: the errors (estimate minus truth) of the
  position and the current are linear in every past measurement error, sway, drift and lag
  term; each term is kept as its coefficient vector with its bound, and the bound of any
  combination (the position in j steps: e_p + j e_c) is the sum of |coefficient| x bound
  (the worst case over the terms, exact for a linear filter:
  :meth:`CurrentEstimator.prediction_bound`);
- the assumption check: an innovation outside its bound means an assumption failed (a
  current step, a measurement beyond its n_sigma bound): the observer is re-anchored at the
  measurement, the current's bound reset to the prior ``|c| <= current_bar``, the gains to
  the prior's.

Units: per step (m/step) inside; :meth:`CurrentEstimate.velocity` gives m/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from common.config import Config

__all__ = ["CurrentEstimate", "CurrentEstimator", "EstimateUpdate"]

FloatArray = npt.NDArray[np.float64]

#: Terms whose coefficients are all below this no longer count in the bound.
_TINY = 1e-10
#: At most this many terms are remembered.
_MAX_TERMS = 600


@dataclass(frozen=True)
class CurrentEstimate:
    """The estimate after a trigger: ``c`` (3,) the current's displacement per step in G
    (chi, y, z; m), ``bound`` (3,) the bound of ``|c_hat - c|`` per axis (m per step),
    ``gain`` (3,) the current's gains of the last update (per step), ``dt`` (s)."""

    c: FloatArray
    bound: FloatArray
    gain: FloatArray
    dt: float

    @property
    def velocity(self) -> FloatArray:
        """The current's velocity in G (m/s)."""
        return self.c / self.dt

    @property
    def velocity_bound(self) -> FloatArray:
        """The bound of the velocity's error per axis (m/s)."""
        return self.bound / self.dt


@dataclass(frozen=True)
class EstimateUpdate:
    """What one update saw: ``innovation`` (4,) (m, m, m, rad), its bound
    ``innovation_bound`` (4,), ``steps`` n since the plan's start, ``gain_p`` (4,) and
    ``gain_c`` (4,) the gains used, ``violated``: an axis beyond its bound (an assumption
    failed), ``changed``: an axis beyond the filter's spread (a change of the current the
    bound may still cover); either re-anchors the observer."""

    innovation: FloatArray
    innovation_bound: FloatArray
    steps: int
    gain_p: FloatArray
    gain_c: FloatArray
    violated: bool
    changed: bool = False


class CurrentEstimator:
    """The observer of the module docstring, for one config. Axes: chi, y, z, psi."""

    def __init__(self, cfg: Config) -> None:
        d, est = cfg.disturbance, cfg.estimator
        self.dt = cfg.scenario.dt
        #: the prior bound of |c| per axis (m/step): the current's bound (5)
        self.prior = d.current_bar * self.dt
        #: the rate bound, per step, of the per-step displacement (m/step^2)
        self.drift = d.current_rate_bar * self.dt * self.dt
        #: the random walk of the gains' model, variance per step ((m/step)^2)
        self.q = (est.random_walk * self.dt) ** 2 * self.dt

        #: the largest change of the current estimate at one update (m/step)
        self.max_jump = est.max_jump * self.dt
        #: 1 for the axes with a current (chi, y, z), 0 for the heading
        self._has_c = np.array([1.0, 1.0, 1.0, 0.0])
        self.x = np.zeros(4)  # the filtered state [chi, y, z, psi]
        self.c4 = np.zeros(4)  # the current per step, psi entry 0
        self.P = np.zeros((4, 2, 2))
        self.P[:, 1, 1] = self._has_c * self.prior**2
        # terms: coefficient vectors (T, 4, 2) of the errors [e_p, e_c] and bounds (T, 4)
        self._V = np.zeros((0, 4, 2))
        self._B = np.zeros((0, 4))
        self._add(np.array([0.0, 1.0]), self._has_c * self.prior)  # |c| <= prior
        self.anchored = False
        self.gain = np.zeros(3)
        self.updates = 0
        self.violations = 0
        self.changes = 0

    # -- terms ---------------------------------------------------------------------------

    def _add(self, vec: npt.ArrayLike, bound: npt.ArrayLike) -> None:
        """Add a term: coefficient vector (2,) or (4, 2) of [e_p, e_c], its bound (4,)."""
        v = np.broadcast_to(np.asarray(vec, dtype=float), (4, 2))[None]
        self._V = np.concatenate([self._V, v])
        self._B = np.concatenate([self._B, np.asarray(bound, dtype=float).reshape(1, 4)])

    def _trim(self) -> None:
        T = self._V.shape[0]
        keep = np.abs(self._V).reshape(T, 8).max(axis=1) * self._B.max(axis=1) > _TINY
        if T <= _MAX_TERMS and keep.all():  # nothing to drop (lean: no copies)
            return
        self._V, self._B = self._V[keep][-_MAX_TERMS:], self._B[keep][-_MAX_TERMS:]

    # -- state ---------------------------------------------------------------------------

    @property
    def c(self) -> FloatArray:
        """The current's displacement per step (3,) m."""
        return self.c4[:3].copy()

    def estimate(self) -> CurrentEstimate:
        """Return the current estimate now (copies)."""
        return CurrentEstimate(self.c, self.residual_bound(), self.gain.copy(), self.dt)

    def residual_bound(self) -> FloatArray:
        """Return the bound (3,) of |c_hat - c| per axis (m/step)."""
        return (np.abs(self._V[:, :3, 1]) * self._B[:, :3]).sum(axis=0)

    def state_bound(self) -> FloatArray:
        """Return the bound (4,) of the filtered state's error (m, m, m, rad)."""
        return (np.abs(self._V[:, :, 0]) * self._B).sum(axis=0)

    def prediction_bound(self, j: npt.ArrayLike) -> FloatArray:
        """Return the bound (len(j), 4) of |e_p + j e_c| per axis: what the errors of the
        filtered state and of the current estimate do to a prediction j steps ahead (the
        future disturbances not included)."""
        jj = np.asarray(j, dtype=float).reshape(-1, 1, 1)
        comb = np.abs(self._V[None, :, :, 0] + jj * self._V[None, :, :, 1])  # (J, T, 4)
        return np.einsum("jta,ta->ja", comb, self._B)

    # -- the update ------------------------------------------------------------------------

    def gains(
        self, steps: npt.ArrayLike, eta_now: npt.ArrayLike, w_det: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return (K_p, K_c), each (..., 4), of an update after ``steps`` steps (an int or
        an array) with a measurement of error bound ``eta_now`` (4,) and the deterministic
        bound ``w_det`` (..., 4) of what else entered the innovation; no state changes.
        The gains are those of a Kalman filter whose noises have the bounds themselves as
        standard deviations (a slow, robust filter: the bound holds for any gain)."""

        Ppp, Ppc = self._predicted(steps, w_det)
        R = np.asarray(eta_now, dtype=float) ** 2 + 1e-18
        S = Ppp + R
        return Ppp / S, self._has_c * Ppc / S

    def spread(self, steps: int, eta_now: npt.ArrayLike, w_det: npt.ArrayLike) -> FloatArray:
        """Return the filter's standard deviation (4,) of the innovation after ``steps``
        steps (its model's: the bounds as standard deviations)."""
        Ppp, _ = self._predicted(max(1, int(steps)), w_det)
        return np.sqrt(Ppp + np.asarray(eta_now, dtype=float) ** 2)

    def _predicted(
        self, steps: npt.ArrayLike, w_det: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return (P_pp, P_pc), each (..., 4), of the filter's covariance predicted over
        ``steps`` steps (F = [[1, n], [0, 1]]) with the process noise: the deterministic
        bound ``w_det`` spread over the steps, and the random walk of the current."""
        n = np.maximum(1, np.asarray(steps, dtype=float))[..., None]  # (..., 1)
        P = self.P
        qp = (np.asarray(w_det, dtype=float) / n) ** 2
        qc = self.q * self._has_c
        Ppp = P[:, 0, 0] + 2 * n * P[:, 0, 1] + n * n * P[:, 1, 1] + n * qp + n**3 * qc / 3
        Ppc = P[:, 0, 1] + n * P[:, 1, 1] + n * n * qc / 2
        return Ppp, Ppc

    def anchor(self, y: npt.ArrayLike, eta: npt.ArrayLike) -> FloatArray:
        """Re-anchor the filtered state at the measurement ``y`` (4,) with error bound
        ``eta`` (4,) (the first plan, or the last plan forgotten); the current estimate and
        its bound stay. Returns the state to plan from (``y``)."""
        ya = np.asarray(y, dtype=float)
        self.x = ya.copy()
        self._V[:, :, 0] = 0.0  # the filtered position no longer depends on the old terms
        self._add(np.array([1.0, 0.0]), np.asarray(eta, dtype=float))
        self.P[:, 0, 0] = np.asarray(eta, dtype=float) ** 2
        self.P[:, 0, 1] = self.P[:, 1, 0] = 0.0
        self.anchored = True
        self._trim()
        return self.x.copy()

    def innovation_bound(self, steps: int, eta_now: FloatArray, w_det: FloatArray) -> FloatArray:
        """Return the bound (4,) of the innovation after ``steps`` steps: the measurement's
        error, the filtered state's and the current's errors propagated, the drift since,
        and ``w_det`` (sway, heading error, thrust lag over the interval)."""
        n = max(1, int(steps))
        pred = self.prediction_bound([n])[0]
        drift = self._has_c * n * (n - 1) / 2.0 * self.drift
        return np.asarray(eta_now, dtype=float) + pred + drift + np.asarray(w_det, dtype=float)

    def update(
        self,
        y: npt.ArrayLike,
        predicted: npt.ArrayLike,
        steps: int,
        eta_now: npt.ArrayLike,
        w_det: npt.ArrayLike,
        shift_max: npt.ArrayLike | None = None,
        jump_max: npt.ArrayLike | None = None,
    ) -> tuple[FloatArray, EstimateUpdate]:
        """Update with the measurement ``y`` (4,) of a state predicted as ``predicted``
        (4,) ``steps`` steps after the last plan's start; ``eta_now`` (4,) its error bound,
        ``w_det`` (4,) the bound of the sway, heading-error and thrust-lag effects in the
        innovation. ``shift_max`` (4,) and ``jump_max`` (4,) are what the last certificate
        promised: the filtered state moves from the prediction by at most ``shift_max``,
        the current by at most ``jump_max`` (and ``estimator.max_jump``); the gains are
        lowered to keep the promise (any gain keeps the bound). Returns (the filtered state
        to plan from, what the update saw).

        An innovation beyond its bound re-anchors the observer at ``y`` and resets the
        current's bound to the prior ``|c_hat - c| <= |c_hat| + current_bar`` (docs/math.md
        section 7).
        """
        ya = np.asarray(y, dtype=float)
        pa = np.asarray(predicted, dtype=float)
        eta = np.asarray(eta_now, dtype=float)
        w = np.asarray(w_det, dtype=float)
        n = max(1, int(steps))
        nu = ya - pa
        bound = self.innovation_bound(n, eta, w)
        finite = bool(np.all(np.isfinite(nu)))
        violated = (not finite) or bool(np.any(np.abs(nu) > bound + 1e-12))
        # a change the bound may still cover but the filter's own model does not: the
        # innovation beyond the filter's spread (whose noises are the bounds themselves)
        # a change the bound may still cover but the filter's own model hardly does: beyond
        # its spread the filter is made fast again; beyond twice its spread the current is
        # taken to have stepped, as when the bound fails (the observer is re-anchored)
        Ppp, Ppc = self._predicted(n, w)  # the filter's prediction (lean: once, as spread)
        spread = np.sqrt(Ppp + eta**2)[:3]
        changed = finite and bool(np.any(np.abs(nu[:3]) > spread))
        stepped = finite and bool(np.any(np.abs(nu[:3]) > 2.0 * spread))
        if changed and not (violated or stepped):  # keep the bound, make the filter fast
            self.changes += 1
            self.P[:, 1, 1] = np.maximum(self.P[:, 1, 1], self._has_c * self.prior**2)
            Ppp, Ppc = self._predicted(n, w)
        if violated or stepped:
            self.violations += int(violated)
            self.changes += int(not violated)

            self.updates += 1
            # the current changed (or a measurement was beyond its bound): restart from the
            # mean drift of the interval, within the current's bound, and the prior's bound
            if finite:
                self.c4 = np.clip(self.c4 + nu / n, -self.prior, self.prior) * self._has_c
            self._V = np.zeros((0, 4, 2))
            self._B = np.zeros((0, 4))
            self._add(np.array([0.0, 1.0]), self._has_c * (np.abs(self.c4) + self.prior))
            self.P[:, 1, 1] = self._has_c * self.prior**2
            self.anchor(ya, eta)
            zeros = np.zeros(4)
            return self.x.copy(), EstimateUpdate(nu, bound, n, zeros, zeros, violated, changed)
        S = Ppp + (eta**2 + 1e-18)  # the gains (:meth:`gains`) of this prediction
        Kp, Kc = (Ppp / S).reshape(4), (self._has_c * Ppc / S).reshape(4)
        # the current's jump and the state's shift are capped (the same as smaller gains,
        # for which the bound holds too): by max_jump and by the last certificate's promise
        cap_c = (
            np.full(4, self.max_jump) if jump_max is None else np.minimum(jump_max, self.max_jump)
        )
        cap_p = np.full(4, np.inf) if shift_max is None else np.asarray(shift_max, dtype=float)
        mag = np.where(nu == 0, 1.0, np.abs(nu))
        Kc = np.minimum(Kc, cap_c / mag)
        Kp = np.minimum(Kp, cap_p / mag)
        # the errors e = estimate - truth: e+ = M e - [1 - K_p, -K_c] s - [0, 1] t + K eta
        # (M = [[1 - K_p, (1 - K_p) n], [-K_c, 1 - K_c n]] per axis, applied to every term)
        V0, V1 = self._V[:, :, 0], self._V[:, :, 1]
        V_new = np.empty_like(self._V)
        V_new[:, :, 0] = (1 - Kp) * V0 + (1 - Kp) * n * V1
        V_new[:, :, 1] = -Kc * V0 + (1 - Kc * n) * V1
        self._V = V_new
        # three terms at once (:meth:`_add`): s = the drift over the interval + w (its
        # vector [-(1 - K_p), K_c]), t = the current's change ([0, -1]), the measurement's
        # error ([K_p, K_c])
        terms = np.empty((3, 4, 2))
        terms[0, :, 0], terms[0, :, 1] = -(1 - Kp), Kc
        terms[1, :, 0], terms[1, :, 1] = 0.0, -self._has_c
        terms[2, :, 0], terms[2, :, 1] = Kp, Kc
        bounds = np.empty((3, 4))
        bounds[0] = self._has_c * n * (n - 1) / 2.0 * self.drift + w
        bounds[1] = self._has_c * n * self.drift
        bounds[2] = eta
        self._V = np.concatenate([self._V, terms])
        self._B = np.concatenate([self._B, bounds])
        # the estimate and its covariance (Joseph form: valid for the gains actually used)
        self.x = pa + Kp * nu
        self.c4 = self.c4 + Kc * nu
        # per axis, written out on the (4,) arrays (lean): P- = F P F' + Q_n with
        # F = [[1, n], [0, 1]]; P = (I - K H) P- (I - K H)' + K R K' with H = [1, 0]
        qp = (w / n) ** 2
        qc = self.q * self._has_c
        R = eta**2 + 1e-18
        P00, P01, P10, P11 = self.P[:, 0, 0], self.P[:, 0, 1], self.P[:, 1, 0], self.P[:, 1, 1]
        q01 = n * n * qc / 2
        A00 = (P00 + n * P10) + (P01 + n * P11) * n + (n * qp + n**3 * qc / 3)
        A01 = (P01 + n * P11) + q01
        A10 = (P10 + n * P11) + q01
        A11 = P11 + n * qc
        a = 1.0 - Kp  # I - K H = [[a, 0], [-Kc, 1]]
        M00, M01 = a * A00, a * A01
        M10, M11 = -Kc * A00 + A10, -Kc * A01 + A11
        P_new = np.empty((4, 2, 2))
        P_new[:, 0, 0] = M00 * a + Kp * Kp * R
        P_new[:, 0, 1] = M00 * -Kc + M01 + Kp * Kc * R
        P_new[:, 1, 0] = M10 * a + Kc * Kp * R
        P_new[:, 1, 1] = M10 * -Kc + M11 + Kc * Kc * R
        self.P = P_new
        self.gain = Kc[:3].copy()
        self.updates += 1
        self._trim()
        return self.x.copy(), EstimateUpdate(nu, bound, n, Kp, Kc, False)


class RawMeasurement:
    """The observer's interface without an estimate (``mpc.disturbance_model = "none"``):
    the planner solves from the raw measurement, the current is 0 with the bound
    ``current_bar`` per step, the gains are K_p = 1, K_c = 0."""

    def __init__(self, cfg: Config) -> None:
        self.dt = cfg.scenario.dt
        self.prior = cfg.disturbance.current_bar * self.dt
        self.drift = 0.0  # the whole current bound is the residual: no drift on top
        self.c = np.zeros(3)
        self.gain = np.zeros(3)
        self._eta = np.zeros(4)
        self.updates = 0
        self.violations = 0

    def estimate(self) -> CurrentEstimate:
        """Return the zero estimate with the current's bound."""
        return CurrentEstimate(np.zeros(3), self.residual_bound(), np.zeros(3), self.dt)

    def residual_bound(self) -> FloatArray:
        """Return the current's bound per axis (m/step)."""
        return np.full(3, self.prior)

    def state_bound(self) -> FloatArray:
        """Return the last measurement's error bound (4,)."""
        return self._eta.copy()

    def prediction_bound(self, j: npt.ArrayLike) -> FloatArray:
        """Return the bound (len(j), 4): the measurement's error plus j current bounds."""
        jj = np.asarray(j, dtype=float).reshape(-1, 1)
        return self._eta[None, :] + jj * np.array([self.prior, self.prior, self.prior, 0.0])

    def gains(
        self, steps: npt.ArrayLike, eta_now: npt.ArrayLike, w_det: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return (K_p, K_c): 1 and 0 (the next plan starts at the next measurement)."""
        shape = np.broadcast_shapes((*np.shape(np.asarray(steps))[:1], 4), (4,))
        return np.ones(shape), np.zeros(shape)

    def anchor(self, y: npt.ArrayLike, eta: npt.ArrayLike) -> FloatArray:
        """Return ``y``; remember its error bound."""
        self._eta = np.asarray(eta, dtype=float).copy()
        return np.asarray(y, dtype=float).copy()

    def innovation_bound(self, steps: int, eta_now: FloatArray, w_det: FloatArray) -> FloatArray:
        """Return the innovation's bound after ``steps`` steps."""
        return np.asarray(eta_now) + self.prediction_bound([steps])[0] + np.asarray(w_det)

    def update(
        self,
        y: npt.ArrayLike,
        predicted: npt.ArrayLike,
        steps: int,
        eta_now: npt.ArrayLike,
        w_det: npt.ArrayLike,
        shift_max: npt.ArrayLike | None = None,
        jump_max: npt.ArrayLike | None = None,
    ) -> tuple[FloatArray, EstimateUpdate]:
        """Return the raw measurement to plan from, and the innovation it showed (the
        promise of a certificate is kept: it assumed K_p = 1, K_c = 0)."""
        ya = np.asarray(y, dtype=float)
        nu = ya - np.asarray(predicted, dtype=float)
        bound = self.innovation_bound(steps, np.asarray(eta_now), np.asarray(w_det))
        self.updates += 1
        violated = bool(np.any(np.abs(nu) > bound + 1e-12))
        self.violations += int(violated)
        x = self.anchor(ya, eta_now)
        return x, EstimateUpdate(nu, bound, int(steps), np.ones(4), np.zeros(4), violated)
