"""The actuator service: buffers the latest plan and streams each control to the vehicle at
its step time; fails safe.

Owns the actuator's one loop (:class:`ActuatorService`): plans and the planner's
liveliness arrive from Zenoh's thread through one :class:`common.bus.Inbox`; the loop
sleeps on it until the next step starts (no spinning), then sends that step's buffered
control, or neutral (zero velocity) when the buffer ran out or the planner vanished, and
publishes a :class:`common.messages.Command` for every command it sent. The planner's
loss wakes the loop at once: neutral leaves within milliseconds, and every following step
is neutral until a new plan comes from a planner that is alive again. A vehicle lost
(no HEARTBEAT for ``mavlink.vehicle_timeout_s``) means neutral and an alarm; when its
heartbeat returns the handshake is done again (mode, arm) and the buffer emptied: only a
plan received after that moves the vehicle. A vehicle taken from us with its heartbeat
fresh (disarmed by a pilot, its failsafe or a reboot; switched to another mode) means
neutral, an alarm and nothing more sent: the actuator never re-arms it by itself; once
the pilot hands it back (armed in our mode again) the handshake is done again and, as
after a loss, only a fresh plan moves it. On stop (SIGINT / SIGTERM): neutral, then the
link disarms (not a vehicle taken from us) and closes.

Timing (docs/messages.md "Actuator timing"): step k starts at ``t0 + k dt`` on the host's
monotonic clock, ``t0`` from ``[scenario] t0``, or, when that is < 0, from the first
accepted plan (its ``k_start`` starts when it arrives).
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from typing import Final

from common import keys
from common.bus import Bus, BusError, Inbox, PeerChange
from common.clock import StepClock, now
from common.config import Config
from common.messages import Command, Health, Plan, VehicleStatus
from services.actuator.buffer import PlanBuffer
from services.actuator.link import VehicleLink

__all__ = ["ActuatorService"]

log = logging.getLogger("seaservo.actuator")

#: Longest sleep between two looks at the link (heartbeat, telemetry), s.
POLL_PERIOD_S: Final = 0.1
#: Period of the VehicleStatus message, s.
STATUS_PERIOD_S: Final = 0.5
#: Exit code when the vehicle link failed to start (2 and 1 are a refused config and an
#: unusable bus, common.service_main).
EXIT_LINK_FAILED: Final = 3
#: After a failed re-handshake, the next try comes no sooner than this, s.
RECONNECT_PERIOD_S: Final = 1.0


class _Stop:
    """Sentinel that wakes the loop to stop."""


_STOP: Final = _Stop()


class ActuatorService:
    """The actuator's loop over one bus and one vehicle link.

    ``cfg`` the loaded config (``scenario.dt``, ``limits``, ``actuator``), ``bus`` an open
    session of service "actuator", ``link`` a not yet started :class:`VehicleLink`.
    Call :meth:`run` in one thread; :meth:`request_stop` from any thread or a signal
    handler.
    """

    def __init__(self, cfg: Config, bus: Bus, link: VehicleLink) -> None:
        self.cfg = cfg
        self.bus = bus
        self.link = link
        lim = cfg.limits
        self.buffer = PlanBuffer(
            cfg.scenario.dt, lim.u_bar, lim.w_bar, lim.r_bar, cfg.actuator.box_tolerance
        )
        self.inbox: Inbox[Plan | PeerChange | _Stop] = Inbox(maxsize=64)
        self.stop_event = threading.Event()
        self.clock: StepClock | None = (
            StepClock(cfg.scenario.t0, cfg.scenario.dt) if cfg.scenario.t0 >= 0 else None
        )
        self.counters: Counter[str] = Counter()
        self._command_key = keys.command_key(cfg.bus.vehicle_id)
        self._k_next = 0  # the next step whose command is due
        self._sent_k = -1  # the last step a command was sent for
        self._planner_lost = False
        self._had_plan = False
        self._logged: set[str] = set()
        self._next_status = 0.0
        self._next_health = 0.0
        self._vehicle_lost = False
        self._taken_over = ""  # why the vehicle left our control ("" while it is ours)
        self._next_reconnect = 0.0
        self._fresh_after = -1.0  # plans stamped before this (monotonic s) are stale

    # -- control from outside --------------------------------------------------------

    def request_stop(self) -> None:
        """Ask :meth:`run` to stop (safe from a signal handler or another thread); a
        handshake in progress ends at once."""
        self.stop_event.set()
        self.link.interrupt()
        self.inbox.put(_STOP)

    # -- the loop --------------------------------------------------------------------

    def run(self) -> int:
        """Start the link, stream commands until stopped, then neutral, disarm, close.

        Returns the exit code: 0 after a requested stop (also one during the start-up
        handshake), EXIT_LINK_FAILED (3) if the link failed to start.
        """
        vid = self.cfg.bus.vehicle_id
        self.bus.subscribe(keys.plan_key(vid), Plan, self.inbox.put)
        self.bus.watch_liveliness("planner", self.inbox.put)
        try:
            self.link.start()
        except Exception:
            if self.stop_event.is_set():
                log.info("actuator: stopped during the handshake")
                self._shutdown()  # the vehicle may be half armed: disarm it
                return 0
            log.exception("actuator: the vehicle link failed to start")
            return EXIT_LINK_FAILED
        try:
            self._send_neutral(self._current_step(), "start")
            self._k_next = max(self._current_step() + 1, 0)
            while not self.stop_event.is_set():
                item = self.inbox.get(timeout=self._wait_s())
                if isinstance(item, _Stop):
                    break
                if isinstance(item, Plan):
                    self._on_plan(item)
                elif isinstance(item, PeerChange):
                    self._on_planner(item)
                self._send_due()
                self.link.poll()
                self._report()
        finally:
            self._shutdown()
        return 0

    def _report(self) -> None:
        """Publish VehicleStatus (every STATUS_PERIOD_S) and Health (every
        planner.health_period_s); raise the alarm and go neutral when the vehicle is lost or
        taken from us; handshake again when it is back (and, if it was taken, handed back)."""
        t = now()
        vid = self.cfg.bus.vehicle_id
        st = self.link.status()
        if st is not None:
            if not st.link_ok and not self._vehicle_lost:
                self._vehicle_lost = True
                self.counters["vehicle_lost"] += 1
                log.error("actuator: vehicle lost (no HEARTBEAT for %.1f s)", st.heartbeat_age_s)
                self._send_neutral(self._current_step(), "vehicle_lost")
                self._next_status = self._next_health = t  # report the loss at once
            if st.taken_over and not self._taken_over:
                self._taken_over = st.taken_over
                self.counters["taken_over"] += 1
                log.error("actuator: %s; neutral until it is handed back", st.taken_over)
                self._send_neutral(self._current_step(), "taken_over")
                self._next_status = self._next_health = t
            if st.link_ok and self._vehicle_lost and st.taken_over:
                self._vehicle_lost = False  # heard again, but still the pilot's: no handshake
            lost = self._vehicle_lost or self._taken_over
            if lost and st.link_ok and not st.taken_over and t >= self._next_reconnect:
                self._reconnect(t)
            if t >= self._next_status:
                self._next_status = t + STATUS_PERIOD_S
                try:
                    self.bus.publish(
                        keys.status_key(vid),
                        VehicleStatus(
                            stamp=t,
                            k=max(-1, self._current_step()),
                            armed=st.armed,
                            mode=st.mode,
                            attitude=list(st.attitude) if st.attitude else [0.0, 0.0, 0.0],
                            depth=st.depth if st.depth is not None else 0.0,
                            battery_v=st.battery_v,
                            link_ok=st.link_ok,
                            heartbeat_age_s=st.heartbeat_age_s,
                        ),
                    )
                except (BusError, ValueError) as exc:
                    self._log_once("status", f"actuator: cannot publish VehicleStatus: {exc}")
        if t >= self._next_health:
            self._next_health = t + self.cfg.planner.health_period_s
            bad = self._vehicle_lost or self._planner_lost or self._taken_over
            self._publish_health("degraded" if bad else "ok")

    def _reconnect(self, t: float) -> None:
        """The vehicle's heartbeat is back after a loss, or the vehicle was handed back
        after it was taken from us: handshake again (mode, arm); on
        success forget every buffered control, so that only a plan received from now on
        moves the vehicle; on failure stay neutral and try again RECONNECT_PERIOD_S later."""
        log.warning("actuator: vehicle heard and ours again; handshake again")
        try:
            self.link.reconnect()
        except Exception as exc:
            self.counters["reconnect_failures"] += 1
            self._next_reconnect = now() + RECONNECT_PERIOD_S
            log.error("actuator: handshake after a loss or a hand-back failed: %s", exc)
            return
        self._vehicle_lost = False
        self._taken_over = ""
        self.buffer.clear()
        self._had_plan = False
        self._fresh_after = now()
        self.counters["reconnects"] += 1
        log.warning("actuator: vehicle back under control; waiting for a fresh plan")
        self._next_status = self._next_health = now()
        self._send_neutral(self._current_step(), "reconnected")
        del t

    def _publish_health(self, state: str) -> None:
        """Publish the actuator's Health: counters (its own and the bus's) and alarms."""
        alarms = []
        if self._vehicle_lost:
            alarms.append("vehicle lost: no HEARTBEAT")
        if self._taken_over:
            alarms.append(
                f"vehicle taken over: {self._taken_over}; hand it back armed in "
                f"{'GUIDED' if self.link.mode == 'guided' else 'MANUAL'}"
            )
        if self._planner_lost:
            alarms.append("planner lost: neutral")
        counters = {k: int(v) for k, v in self.counters.items()}
        counters["inbox_dropped"] = self.inbox.dropped  # plans / peer changes lost to a flood
        counters.update({f"bus.{k}": v for k, v in self.bus.counters().items()})
        try:
            self.bus.publish(
                keys.health_key(self.cfg.bus.vehicle_id, "actuator"),
                Health(
                    stamp=now(),
                    k=max(-1, self._current_step()),
                    service="actuator",
                    state=state,
                    counters=counters,
                    alarms=alarms,
                ),
            )
        except (BusError, ValueError) as exc:
            self._log_once("health", f"actuator: cannot publish Health: {exc}")

    def _wait_s(self) -> float:
        """Return how long (s) the loop may sleep: until the next step, at most the poll
        period."""
        if self.clock is None:
            return POLL_PERIOD_S
        return max(0.0, min(self.clock.until(self._k_next), POLL_PERIOD_S))

    def _current_step(self) -> int:
        """Return the running step k (-1 before step 0 or before the clock is known)."""
        return -1 if self.clock is None else max(self.clock.step_now(), -1)

    def _send_due(self) -> None:
        """Send the command of the running step if its start has come (once per step)."""
        if self.clock is None:
            return
        k = self.clock.step_now()
        if k < self._k_next:
            return
        if k > self._k_next:
            self.counters["steps_missed"] += k - self._k_next
        self._send_step(k)
        self._k_next = k + 1

    def _send_step(self, k: int) -> None:
        """Send step ``k``'s buffered control, or neutral if there is none."""
        self.buffer.forget_before(k)
        lost = self._planner_lost or self._vehicle_lost or self._taken_over
        control = None if lost else self.buffer.control_at(k)
        if control is None:
            if self._vehicle_lost:
                reason = "vehicle_lost"
            elif self._taken_over:
                reason = "taken_over"
            elif self._planner_lost:
                reason = "planner_lost"
            else:
                reason = "underrun" if self._had_plan else "no_plan"
            self._send_neutral(k, reason)
            return
        sent = self.link.send_velocity(*control)
        self._sent_k = k
        self.counters["commands"] += 1
        self._publish(k, sent, neutral=False, plan_id=self.buffer.plan_id_at(k), reason="plan")

    def _send_neutral(self, k: int, reason: str) -> None:
        """Send neutral now for step ``k`` and publish it with ``reason``."""
        self.link.send_neutral()
        self._sent_k = max(self._sent_k, k)
        self.counters["neutral"] += 1
        self._publish(k, (0.0, 0.0, 0.0), neutral=True, plan_id=-1, reason=reason)

    def _publish(
        self, k: int, sent: tuple[float, float, float], *, neutral: bool, plan_id: int, reason: str
    ) -> None:
        """Publish what was sent during step ``k`` (a bus failure is logged, not raised)."""
        u, w, r = sent
        if neutral:
            u = w = r = 0.0
        try:
            cmd = Command(
                stamp=now(),
                k=max(k, -1),
                u=u,
                w=w,
                r=r,
                mode="guided" if self.link.mode == "guided" else "manual",
                neutral=neutral,
                plan_id=plan_id,
                reason=reason,
            )
            self.bus.publish(self._command_key, cmd)
        except (BusError, ValueError) as exc:
            self.counters["publish_errors"] += 1
            self._log_once("publish", f"actuator: cannot publish a Command: {exc}")

    def _on_plan(self, plan: Plan) -> None:
        """Take ``plan`` into the buffer (or count why not); a plan for the running step
        that was already commanded is sent at once."""
        if self._planner_lost:
            self._reject("planner_lost", f"plan {plan.plan_id} while the planner is gone")
            return
        if plan.stamp < self._fresh_after:
            self._reject("stale", f"plan {plan.plan_id} made before the vehicle came back")
            return
        if self.clock is None:
            # No configured t0: the plan's first step starts now.
            self.clock = StepClock(now() - plan.k_start * plan.dt, self.cfg.scenario.dt)
            self._k_next = plan.k_start
            log.info("actuator: t0 taken from plan %d (k_start %d)", plan.plan_id, plan.k_start)
        k_now = self.clock.step_now()
        if not self.buffer.accept(plan, k_now):
            rej = self.buffer.last_rejection
            assert rej is not None
            self._reject(rej.kind, f"plan {plan.plan_id}: {rej.detail}")
            return
        self._had_plan = True
        self.counters["plans"] += 1
        if plan.k_start == k_now and self._sent_k >= k_now:
            self.counters["late_plans"] += 1
            self._send_step(k_now)  # replaces what this step was sent so far

    def _on_planner(self, change: PeerChange) -> None:
        """React to the planner's liveliness: gone = clear the buffer, neutral at once."""
        if change.service != "planner":
            return
        if change.alive:
            if self._planner_lost:
                log.info("actuator: planner is back; waiting for a fresh plan")
            self._planner_lost = False
            return
        if self._planner_lost:
            return
        self._planner_lost = True
        self.buffer.clear()
        self.counters["planner_lost"] += 1
        log.warning("actuator: planner liveliness lost -> neutral")
        self._send_neutral(self._current_step(), "planner_lost")

    def _reject(self, kind: str, detail: str) -> None:
        self.counters[f"plans_rejected.{kind}"] += 1
        self._log_once(f"reject.{kind}", f"actuator: rejected {detail}")

    def _log_once(self, key: str, text: str) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.warning("%s (further ones are counted, not logged)", text)

    def _shutdown(self) -> None:
        """Neutral, then disarm and close the link (each step best effort)."""
        try:
            self._send_neutral(self._current_step(), "stop")
        except Exception:
            log.exception("actuator: neutral at stop failed")
        try:
            self.link.close()
        except Exception:
            log.exception("actuator: closing the link failed")
        self._publish_health("stopped")
        log.info("actuator: stopped; counters %s", dict(self.counters))
