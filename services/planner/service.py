"""The planner process: a thin Zenoh shell around :class:`services.planner.core.Planner`
and :class:`services.planner.decisions.TriggerDecisions` (the jump gate, the retries, the
controls in flight and the Plan message, shared with the one-process loop).

Owns the trigger loop of the distributed system in wall time:

1. sleep (on an Event, no polling) until the trigger step ``k_i`` starts (minus
   ``planner.wake_lead_s``);
2. wake vision: ``PowerCommand(awake)`` with a new ``wake_id`` on ``planner/power``;
3. wait up to ``planner.estimate_timeout_s`` for the first ``ok`` Estimate carrying that
   ``wake_id`` (estimates of other wakes are ignored and counted);
4. predict the estimate forward to the step start (with the current estimate), pass it
   through the jump gate, solve from it with its error bound (the Estimate's covariance)
   and publish the Plan: the open-loop controls
   ``V*(k_i .. k_i + d_i - 1)``, ``k_start = k_i``, ``dt``, the predicted states, ``d_i``;
5. send vision to sleep (``PowerCommand(asleep, until_k = k_i + d_i)``) and sleep until
   ``k_{i+1} = k_i + d_i``.

Without a good estimate in time no plan is published (never one from stale data): the
actuator runs out of controls and goes neutral; the wake is retried at the next step, no
sooner than ``planner.retry_period_s`` after the failed one. A plan that is ready only
after its first step has passed is trimmed to the steps still ahead. A Health message with
the counters goes out every ``services.health_period_s``. SIGINT / SIGTERM: vision is sent to
sleep, the liveliness token undeclared and the session closed; exit code 0.

While the actuator reports the vehicle not engaged (``VehicleStatus.engaged`` False: the
pilot has it, or has not armed it in our mode yet) the planner holds: no wakes, vision
asleep. When it is engaged again the planner triggers at once from a fresh estimate, with
the last plan's prediction void (the jump gate does not judge the first estimate against
it). A planner that never heard a VehicleStatus (no actuator on a MAVLink link) triggers
as it always did.

The mission clock (docs/messages.md "Mission clock"): step 0 starts at ``scenario.t0``
(monotonic s, written by the launcher), or when the planner is ready if ``t0 < 0``; then,
if an actuator is already flying the mission (its Commands come within
``planner.join_wait_s``: this planner was restarted), the planner takes the actuator's step
clock instead (its commands leave at the start of their steps; their stamps are taken to
the planner's clock through a PeerClock), so that its plans are for the mission's steps.
Once that is decided it stops hearing the actuator's Commands (one a step; nothing reads
them after it). Vision's stamps (another host's clock on a tether) are taken to the
planner's clock the same way, through a PeerClock measured from the estimates' arrivals.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

from common import keys
from common.bus import Bus, Inbox, Subscription
from common.clock import PeerClock, StepClock, now, process_cpu_ms, sleep_until
from common.config import Config
from common.messages import (
    CAMERA_UNAVAILABLE,
    Commands,
    Estimate,
    Health,
    PowerCommand,
    VehicleStatus,
)
from common.service_main import StopEvent, serve
from services.planner.core import Planner
from services.planner.decisions import TriggerDecisions

__all__ = ["PlannerService", "main", "mission_clock"]

log = logging.getLogger("seaservo.planner.service")

SERVICE = "planner"
VISION = "vision"
#: Longest single wait on the estimate inbox (s), so that a stop request is seen soon.
_WAIT_SLICE_S = 0.1
#: Consecutive failed wakes after which Health reports an alarm.
_ALARM_FAILED_WAKES = 5
#: Longest prediction of an estimate to its step start (s): a frame of the wake is at most
#: the wake lead plus a frame interval old; a stamp further back is not the frame's.
_MAX_PREDICTION_S = 1.0


def mission_clock(cfg: Config, ready_at: float) -> StepClock:
    """Return the mission's step clock: step 0 at ``cfg.scenario.t0`` (monotonic s), or at
    ``ready_at`` (monotonic s) when ``t0 < 0``; period ``cfg.scenario.dt`` (s)."""
    t0 = cfg.scenario.t0 if cfg.scenario.t0 >= 0.0 else ready_at
    return StepClock(t0, cfg.scenario.dt)


class PlannerService:
    """The planner's loop over one :class:`Bus`; :meth:`run` returns when ``stop`` is set."""

    def __init__(
        self, cfg: Config, bus: Bus, planner: Planner, clock: StepClock, stop: threading.Event
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.planner = planner
        self.clock = clock
        self.stop = stop
        self.dt = planner.ocp.dt
        self.vid = cfg.bus.vehicle_id
        self.wake_id = 0
        #: the decisions around each solve (controls in flight, jump gate, retries, the Plan
        #: message), the same object the one-process loop runs
        self.decide = TriggerDecisions(cfg, planner)
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self.estimates: Inbox[Estimate] = Inbox(
            maxsize=keys.inbox_depth("vision", "estimate", "planner")
        )
        #: vision's monotonic clock (another host's, on a tether) measured from its estimates
        self.vision_clock = PeerClock()
        bus.subscribe(keys.estimate_key(self.vid), Estimate, self._on_estimate)
        #: the actuator's last word on the engagement (None: never heard, as with no actuator)
        self.engaged: bool | None = None
        self._engaged_changed = threading.Event()
        if isinstance(stop, StopEvent):  # a stop ends the hold's wait at once
            stop.on_set(self._engaged_changed.set)
        bus.subscribe(keys.status_key(self.vid), VehicleStatus, self._on_status)
        #: the actuator's clock and its latest commands (stamp, k): its step clock to join.
        #: Heard only until :meth:`run` has decided whether to join a mission in flight:
        #: after that nothing reads them, and each of the actuator's Commands messages
        #: would cost this process a decode (docs/performance.md, "vehicle side").
        self.actuator_clock = PeerClock()
        self._commands: deque[tuple[float, int]] = deque(maxlen=32)
        self._command_sub: Subscription | None = bus.subscribe(
            keys.command_key(self.vid), Commands, self._on_commands
        )

    def _on_estimate(self, est: Estimate) -> None:
        """Measure vision's clock by the estimate's arrival, then queue it (Zenoh's thread)."""
        self.vision_clock.observe(est.stamp, now())
        self.estimates.put(est)

    def _on_commands(self, msg: Commands) -> None:
        """Note the actuator's commands (each one's stamp and step) and when the message
        came, stamped as it left (Zenoh's thread)."""
        self.actuator_clock.observe(msg.stamp, now())
        with self._lock:
            self._commands.extend((c.stamp, c.k) for c in msg.commands if c.k >= 0)

    def mission_in_flight(self, wait_s: float) -> StepClock | None:
        """Return the step clock of an actuator already flying a mission (on our clock),
        listening up to ``wait_s`` s for its commands; None when none came (the mission has
        not started). A command leaves just after its step starts: the earliest of
        ``stamp - k dt`` over the commands heard, taken to our clock (late by at most the
        smallest one-way delay), is step 0."""
        deadline = now() + wait_s
        while True:
            with self._lock:
                heard = list(self._commands)
            if len(heard) >= 3 or now() >= deadline or self.stop.is_set():
                break
            self.stop.wait(0.05)
        offset = self.actuator_clock.offset
        if not heard or offset is None:
            return None
        return StepClock(min(stamp - offset - k * self.dt for stamp, k in heard), self.dt)

    def _stop_hearing_commands(self) -> None:
        """Undeclare the Command subscription (the step clock is settled; idempotent)."""
        sub, self._command_sub = self._command_sub, None
        if sub is not None:
            sub.undeclare()

    def _on_status(self, status: VehicleStatus) -> None:
        """Note the actuator's engagement (Zenoh's thread: no blocking)."""
        if status.engaged != self.engaged:
            self.engaged = status.engaged
            self._engaged_changed.set()

    # -- counters and health ---------------------------------------------------------

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``name`` (thread-safe)."""
        with self._lock:
            self._counts[name] += n

    def counters(self) -> dict[str, int]:
        """Return the service's counters merged with the bus counters ("bus.<name>")."""
        with self._lock:
            out = {
                name: self._counts.get(name, 0)
                for name in (
                    "wakes",
                    "solves",
                    "optimal",
                    "fallbacks",
                    "holds",
                    "plans",
                    "estimate_timeouts",
                    "estimates_not_ok",
                    "estimates_ignored",
                    "estimates_rejected_jump",
                    "late_triggers",
                    "errors",
                )
            }
            out.update(self._counts)
        out["estimates_dropped"] = self.estimates.dropped
        out.update({f"bus.{name}": n for name, n in self.bus.counters().items()})
        out["cpu_ms"] = process_cpu_ms()
        return out

    def health(self, state: str | None = None) -> Health:
        """Return the Health message of now: state "starting", "ok", "degraded" (last wake
        failed or last plan not optimal) or the given ``state``; counters; alarms."""
        dec = self.decide
        last = dec.last
        alarms = list(last.alarms) if last is not None else []
        if dec.failed_wakes >= _ALARM_FAILED_WAKES:
            alarms.append(f"no estimate for {dec.failed_wakes} wakes")
        if dec.jump_rejects:
            alarms.append(f"{dec.jump_rejects} estimate(s) in a row failed the consistency check")
        if state is None:
            if last is None:
                state = "starting"
            elif dec.failed_wakes or last.status != "optimal":
                state = "degraded"
            else:
                state = "ok"
        return Health(
            stamp=now(),
            k=max(-1, self.clock.step_now()),
            service=SERVICE,
            state=state,
            counters=self.counters(),
            alarms=alarms,
        )

    def _health_loop(self) -> None:
        """Publish Health every ``services.health_period_s`` until ``stop`` (own thread)."""
        period = self.cfg.services.health_period_s
        while not self.stop.wait(period):
            try:
                self.bus.publish(keys.health_key(self.vid, SERVICE), self.health())
            except Exception as exc:  # keep reporting
                log.warning("health: %s", exc)

    # -- the trigger loop -------------------------------------------------------------

    def run(self) -> int:
        """Run triggers until ``stop`` is set; return the exit code (0)."""
        health = threading.Thread(target=self._health_loop, name="planner-health", daemon=True)
        health.start()
        lead = self.cfg.planner.wake_lead_s
        k = 0  # a step already past is caught up below (counted as a late trigger)
        if self.cfg.scenario.t0 < 0:
            joined = self.mission_in_flight(self.cfg.planner.join_wait_s)
            if joined is not None:  # restarted mid-mission: the mission's steps, not ours
                self.clock = joined
                k = joined.step_at(now() + lead) + 1
                self.count("missions_joined")
                log.info("planner: joined the mission in flight at step %d (the actuator's"
                         " step clock, its clock %+.3f s from ours)", k,
                         self.actuator_clock.offset or 0.0)  # fmt: skip
        self._stop_hearing_commands()
        log.info("planner: t0 = %.3f s (monotonic), first trigger at step %d", self.clock.t0, k)
        try:
            while not self.stop.is_set():
                if self.engaged is False:
                    if not self.hold():
                        break
                    k = max(k, self.clock.step_at(now() + lead))  # trigger at once
                if not sleep_until(self.clock.time_of(k) - lead, self.stop):
                    break
                behind = self.clock.step_at(now() + lead) - k
                if behind > 0:  # woke more than a step late: trigger the step of now
                    self.count("late_triggers")
                    log.warning("trigger of step %d is %d step(s) late", k, behind)
                    k += behind
                try:
                    k = self.trigger(k)
                except Exception:
                    self.count("errors")
                    log.exception("trigger at step %d failed; retrying next step", k)
                    k += 1
        finally:
            self.shutdown()
            health.join(timeout=2.0)
        return 0

    def hold(self) -> bool:
        """Hold the triggers while the vehicle is not engaged: vision asleep, no wakes.
        Return True once it is engaged again (the last plan and its prediction are then
        void: reset), False on stop."""
        log.info("planner: vehicle not engaged; holding (vision asleep)")
        self.count("holds_not_engaged")
        with contextlib.suppress(Exception):
            self.publish_power("asleep", self.clock.step_now(), self.wake_id)
        # a StopEvent wakes the wait (stop.on_set in __init__): no slicing, no wake-ups
        slice_s = None if isinstance(self.stop, StopEvent) else _WAIT_SLICE_S
        while not self.stop.is_set():
            self._engaged_changed.clear()
            if self.engaged is not False:
                break
            self._engaged_changed.wait(slice_s)
        if self.stop.is_set():
            return False
        log.info("planner: vehicle engaged; triggering now from a fresh estimate")
        self.decide.reset()
        self.decide.failed_wakes = 0
        return True

    def trigger(self, k: int) -> int:
        """Run the trigger of step ``k``: wake, estimate, plan, sleep; return the next
        trigger step (``k_i + d_i`` after a plan, a retry step after a failed wake)."""
        self.estimates.drain()  # answers to earlier wakes are of no use now
        self.wake_id += 1
        wake_id = self.wake_id
        t_wake = now()
        self.publish_power("awake", k, wake_id)
        self.count("wakes")
        est = self.await_estimate(wake_id, t_wake + self.cfg.planner.estimate_timeout_s)
        dec = self.decide
        if est is None:
            return self._retry(k, wake_id, t_wake)
        # The plan starts at the step of the measured frame (normally k itself); a frame
        # taken before that step starts (the wake lead, a stream's frame age) is predicted
        # forward to its start.
        # The frame's stamp is vision's clock (the vehicle's, on a tether): taken to ours,
        # and never predicted over more than _MAX_PREDICTION_S (a frame of this wake is
        # younger: the lead plus a frame interval; an older stamp is a wrong one).
        k_plan = max(k, min(est.k, self.clock.step_now()))
        t_step = self.clock.time_of(k_plan)
        t_frame = self.vision_clock.to_local(est.frame_stamp)
        t_frame = max(est.frame_stamp if t_frame is None else t_frame, t_step - _MAX_PREDICTION_S)
        x_meas = dec.advance(np.asarray(est.state, dtype=float), t_frame, t_step, self.clock)
        verdict = dec.judge(x_meas, k_plan)
        if verdict.verdict != "plan":
            self.count("estimates_rejected_jump")
        if verdict.verdict == "remeasure":
            log.warning("wake %d: estimate rejected (%s); measuring again", wake_id, verdict.reason)
            return self._retry(k_plan, wake_id, t_wake)
        if verdict.verdict == "afresh":
            log.warning(
                "wake %d: %d estimates in a row disagree with the prediction (%s); "
                "trusting this one and planning afresh",
                wake_id,
                self.cfg.planner.max_jump_rejects + 1,
                verdict.reason,
            )
        bound = dec.error_bound(est.covariance, t_frame, t_step)  # the advance just made
        result = dec.plan(x_meas, k_plan, bound)
        self.count("solves")
        names = {"optimal": "optimal", "suboptimal": "candidates_kept", "fallback": "fallbacks"}
        self.count(names.get(result.status, "holds"))
        if result.certificate is not None:
            self.count(f"certificate_{result.certificate.condition}")
        if result.update is not None:
            self.count("observer_violations", int(result.update.violated))
            self.count("observer_changes", int(result.update.changed))

        # A plan published after its first step began late is trimmed to the steps still
        # ahead (the actuator refuses a k_start in the past); none left: retry now.
        skip = max(0, self.clock.step_now() - k_plan)
        if skip:
            self.count("late_plans")
            log.warning("plan of step %d is %d step(s) late; trimmed", k_plan, skip)
        if skip >= result.d:
            dec.failed_wakes += 1
            next_k = max(k_plan + 1, self.clock.step_now() + 1)
            self.publish_power("asleep", k_plan, wake_id, until_k=next_k)
            return next_k
        try:
            t_start = self.clock.time_of(result.k_start + skip)
            plan = dec.plan_message(result, est.k, now(), skip, t_start=t_start)
        except ValueError as exc:  # a plan the peers would reject is not sent
            self.count("plans_invalid")
            log.error("step %d: plan not publishable (%s)", k_plan, exc)
            return self._retry(k_plan, wake_id, t_wake)
        self.bus.publish(keys.plan_key(self.vid), plan)
        dec.published()
        self.count("plans")
        next_k = k_plan + result.d
        self.publish_power("asleep", k_plan, wake_id, until_k=next_k)
        log.debug(
            "plan %d: k_start %d, d_i %d, %s, %.1f ms",
            plan.plan_id,
            plan.k_start,
            plan.d_i,
            plan.status,
            plan.solve_ms,
        )
        return next_k

    def _retry(self, k: int, wake_id: int, t_wake: float) -> int:
        """Count a wake of step ``k`` that gave no plan, send vision to sleep until the
        retry step and return it."""
        self.decide.failed_wakes += 1
        next_k = self.decide.retry_step(k, t_wake, now(), self.clock, self.cfg.planner.wake_lead_s)
        if not self.stop.is_set():
            self.publish_power("asleep", k, wake_id, until_k=next_k)
        return next_k

    def await_estimate(self, wake_id: int, deadline: float) -> Estimate | None:
        """Return the first ok Estimate of ``wake_id`` arriving before ``deadline``
        (monotonic s), or None (counted as a timeout, or as "not ok" if only not-ok
        answers to this wake came; at once when vision says its camera is unavailable).
        Estimates of other wakes are ignored and counted."""
        not_ok = 0
        while not self.stop.is_set():
            remaining = deadline - now()
            if remaining <= 0.0:
                break
            est = self.estimates.get(timeout=min(remaining, _WAIT_SLICE_S))
            if est is None:
                continue
            if est.wake_id != wake_id:
                self.count("estimates_ignored")
            elif not est.ok:
                not_ok += 1
                log.info("wake %d: no estimate (%s)", wake_id, est.reason)
                if est.reason == CAMERA_UNAVAILABLE:
                    break  # vision's camera is down: no other answer will come to this wake
            else:
                return est
        if not self.stop.is_set():
            self.count("estimates_not_ok" if not_ok else "estimate_timeouts")
        return None

    def publish_power(self, state: str, k: int, wake_id: int, until_k: int = -1) -> None:
        """Publish a PowerCommand for vision: ``state`` "awake" / "asleep" at step ``k``."""
        msg = PowerCommand(
            stamp=now(),
            k=max(-1, k),
            target=VISION,
            state="awake" if state == "awake" else "asleep",
            wake_id=wake_id,
            until_k=until_k,
            predicted=self.decide.predicted_at(k) if state == "awake" else [],
        )
        self.bus.publish(keys.power_key(self.vid), msg)

    def shutdown(self) -> None:
        """Send vision to sleep (until told otherwise) and a last Health; never raises."""
        with contextlib.suppress(Exception):
            self.publish_power("asleep", self.clock.step_now(), self.wake_id)
        with contextlib.suppress(Exception):
            self.bus.publish(keys.health_key(self.vid, SERVICE), self.health("stopped"))


def main(argv: list[str] | None = None) -> int:
    """Run the planner service; return the exit code (0 clean stop, 1 bus, 2 config)."""

    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--policy", default=None, help="override trigger.policy")

    def make(cfg: Config, bus: Bus, stop: StopEvent, args: argparse.Namespace) -> Callable[[], int]:
        t_start = time.monotonic()
        planner = Planner(cfg, policy=args.policy)  # the solver is built before "ready"
        log.info("planner: %s policy, N = %d, ready in %.2f s", planner.policy.name, planner.N,
                 time.monotonic() - t_start)  # fmt: skip
        return PlannerService(cfg, bus, planner, mission_clock(cfg, time.monotonic()), stop).run

    return serve(SERVICE, __doc__, make, argv, add_arguments=add_arguments, log_level="INFO")
