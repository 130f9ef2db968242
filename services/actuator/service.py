"""The actuator service: buffers the latest plan and streams each control to the vehicle at
its step time; fails safe.

Owns the actuator's one loop (:class:`ActuatorService`): plans and the planner's
liveliness arrive from Zenoh's thread through one :class:`common.bus.Inbox`; the loop
sleeps on it until the next step starts (no spinning), then sends that step's buffered
control, or neutral (zero velocity) when the buffer ran out or the planner vanished, and
publishes a :class:`common.messages.Command` for every command it sent, ``actuator.
command_batch`` of them in one :class:`common.messages.Commands` message (a neutral one at
once, the rest on stop). The planner's
loss wakes the loop at once: neutral leaves within milliseconds, and every following step
is neutral until a new plan comes from a planner that is alive again. A vehicle lost
(no HEARTBEAT for ``mavlink.vehicle_timeout_s``) means neutral and an alarm; when its
heartbeat returns the handshake is done again and the buffer emptied: only a plan received
after that moves the vehicle. With ``mavlink.engage = "pilot"`` (the default) the vehicle is
driven only while the pilot has it armed in our mode: the actuator never arms it and never
changes its mode, also not after a restart, a loss or a reboot. A vehicle taken from us
with its heartbeat fresh (disarmed by a pilot, its failsafe or a reboot; switched to
another mode) means neutral and nothing more sent (with ``engage = "auto"`` also an
alarm); once the pilot hands it over (armed in our mode) the handshake is done again and,
as after a loss, only a fresh plan moves it. VehicleStatus says whether it is ``engaged``
(the planner holds its triggers while it is not). The pilot's GCS is told every change of
state (STATUSTEXT: ready, engaged, disengaged, link lost / restored, no plan, planner lost,
solver fallback) and sees the figures of :meth:`ActuatorService.named_values`. The
liveliness token is declared once the link is up (the vehicle heard): it means "ready".
On stop (SIGINT / SIGTERM): neutral, then the link disarms what it armed (``engage =
"auto"``, not a vehicle taken from us) and closes.

Timing (docs/messages.md "Actuator timing"): step k starts at ``t0 + k dt`` on the host's
monotonic clock, ``t0`` from ``[scenario] t0``, or, when that is < 0, from the plans: the
planner's step 0 (a plan's ``t_start - k_start dt``, on the planner's clock) taken to this
host's clock through a :class:`common.clock.PeerClock` measured from the plans' stamps
(without ``t_start``: the first plan's ``k_start`` starts when it arrives). A plan whose
first step starts, on the planner's clock, more than ``actuator.clock_tolerance_s`` from
ours is refused (kind "clock", an alarm): it was made on another step clock (hosts whose
wall clocks disagree under ``--start-at``, a planner restarted on its own ``t0``). Plans of
one planner come in the order it made them: one stamped no later than the last accepted
one is a replay and refused (kind "replay"); after a re-handshake, one made before it
(stamp before the handshake, on the planner's clock) is stale. Stamps of the planner are
only ever compared with stamps of the planner, or through the PeerClock.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Final

from common import keys
from common.bus import Bus, BusError, Inbox, PeerChange
from common.clock import PeerClock, StepClock, now, process_cpu_ms
from common.config import Config
from common.messages import Command, Commands, Health, Plan, VehicleStatus
from services.actuator.buffer import PlanBuffer, command_message
from services.actuator.link import SEVERITY_INFO, SEVERITY_WARNING, LinkStatus, VehicleLink

__all__ = ["ActuatorService"]

log = logging.getLogger("seaservo.actuator")

#: Period of the looks at the link (telemetry, the heartbeat, noticing a loss or a takeover)
#: and of the reports that follow them, s: at the first wake this long after the last look
#: (a step start; a plan or a liveliness change looks at once), and the longest sleep
#: between two wakes. The loop wakes at every step start anyway (0.15 s): a shorter
#: period only added wake-ups between steps, each ~0.3 ms of CPU on a VM, and a look at
#: every step cost another ~0.3 ms (docs/performance.md, "Idle cost", "Vehicle side").
#: It bounds how late the link's housekeeping runs: the heartbeat (1 Hz), the set-point
#: refresh (0.5 s, only while no step is commanded), the pilot keep-alive (2 Hz, as a GCS
#: in GUIDED) and noticing a loss or a takeover (the vehicle's HEARTBEAT says it, at 1 Hz:
#: within 1.5 s of the change; ArduSub ignores our set-points once it is disarmed or in
#: another mode, and the planner's loss is heard at once).
POLL_PERIOD_S: Final = 0.5
#: Period of the VehicleStatus message, s (a change of engagement is published at once):
#: the vehicle's own HEARTBEAT and attitude come about this often to a GCS.
STATUS_PERIOD_S: Final = 1.0
#: While the vehicle is not ours (a pilot's, or taken over) nothing goes to it; the neutral
#: Command saying so is published at each change of reason and then once per this period
#: (s), not every step, and the loop wakes only every POLL_PERIOD_S: an idle actuator is
#: the planner's and the recorder's idle too (docs/performance.md, "Idle cost"). The
#: VehicleStatus (``engaged`` false, every STATUS_PERIOD_S) says it too; the repeat only
#: keeps the Commands' timeline going, as often as Health.
IDLE_COMMAND_PERIOD_S: Final = 2.0
#: While the vehicle is not ours the pilot's figures (``mavlink.named_value_hz``) hold
#: still (``SS_Engaged`` 0, nothing planned runs): they go at most once per this period
#: (s), and at once when the engagement changes. Three NAMED_VALUE_FLOATs a second were
#: ~0.01 s of an idle actuator's CPU a minute (docs/performance.md, "Idle cost").
IDLE_NAMED_PERIOD_S: Final = 5.0
#: Exit code when the vehicle link failed to start (2 and 1 are a refused config and an
#: unusable bus, common.service_main).
EXIT_LINK_FAILED: Final = 3
#: After a failed re-handshake, the next try comes no sooner than this, s.
RECONNECT_PERIOD_S: Final = 1.0
#: A plan whose stamp, taken to our clock, lies more than this after its arrival is refused
#: (kind "future"): a true stamp is before the arrival, late by at most the smallest delay.
FUTURE_S: Final = 1.0
#: What the pilot is told when the flow of plans changes while engaged (STATUSTEXT <= 50
#: characters): the actuator's own view (a plan's status, running out of plan, the
#: planner's liveliness), not a guess at the cause
_FLOW_TEXTS: Final = {
    "ok": (SEVERITY_INFO, "seaservo: planning again"),
    "fallback": (SEVERITY_WARNING, "seaservo: solver fallback (shifted plan)"),
    "hold": (SEVERITY_WARNING, "seaservo: solver failing, holding still"),
    "no_plan": (SEVERITY_WARNING, "seaservo: no plan, holding (target lost?)"),
    "planner_lost": (SEVERITY_WARNING, "seaservo: planner lost, holding"),
}


class _Stop:
    """Sentinel that wakes the loop to stop."""


_STOP: Final = _Stop()


@dataclass(frozen=True, slots=True)
class _Arrived:
    """A plan and when it arrived (monotonic s), stamped in Zenoh's callback: a plan that
    waited in the inbox (during the handshake) still starts the clock when it came."""

    plan: Plan
    t: float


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
        self.inbox: Inbox[_Arrived | PeerChange | _Stop] = Inbox(
            maxsize=keys.inbox_depth("planner", "plan", "actuator")
        )
        self.stop_event = threading.Event()
        self.clock: StepClock | None = (
            StepClock(cfg.scenario.t0, cfg.scenario.dt) if cfg.scenario.t0 >= 0 else None
        )
        self.counters: Counter[str] = Counter()
        self._command_key = keys.command_key(cfg.bus.vehicle_id)
        #: the commands sent and not yet published (at most ``actuator.command_batch``)
        self._batch: list[Command] = []
        self._k_next = 0  # the next step whose command is due
        self._sent_k = -1  # the last step a command was sent for
        self._planner_lost = False
        self._had_plan = False
        self._logged: set[str] = set()
        self._next_status = 0.0
        self._next_look = 0.0  # the next look at the link (monotonic s)
        self._next_health = 0.0
        self._vehicle_lost = False
        self._taken_over = ""  # why the vehicle left our control ("" while it is ours)
        #: the idle reason last published and when the next Command with it is due (s)
        self._idle_published: tuple[str, float] = ("", 0.0)
        self._engaged = False  # commands reach the vehicle
        self._pilot = cfg.actuator.link == "mavlink" and cfg.mavlink.engage == "pilot"
        self._next_reconnect = 0.0
        #: the planner's monotonic clock (the topside's, on a tether), from its plans' stamps
        self.planner_clock = PeerClock()
        #: plans stamped before this (the planner's clock: the last re-handshake) are stale
        self._fresh_after: float | None = None
        self._last_stamp: float | None = None  # stamp of the last accepted plan (planner's)
        #: t0 < 0: the planner's step 0 on its own clock (from the first plan with t_start)
        self._remote_t0: float | None = None
        self._clock_alarm = ""  # why plans are refused as made on another step clock
        self._planner_offset: float | None = None  # last measured, for Health
        self._plan_status: dict[int, str] = {}  # plan id -> Plan.status, recent plans
        self._last_plan: Plan | None = None
        self._flow = "ok"  # what the pilot was last told of the plans (_FLOW_TEXTS)
        hz = cfg.mavlink.named_value_hz
        self._named_period = 1.0 / hz if hz > 0 else None
        self._next_named = 0.0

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
        self.bus.subscribe(keys.plan_key(vid), Plan, lambda p: self.inbox.put(_Arrived(p, now())))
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
        self.bus.declare_alive()  # ready: the vehicle was heard, the link is up
        log.info("actuator: ready (link up)")
        try:
            self._send_neutral(self._current_step(), "start")
            self._k_next = max(self._current_step() + 1, 0)
            while not self.stop_event.is_set():
                item = self.inbox.get(timeout=self._wait_s())
                if isinstance(item, _Stop):
                    break
                if isinstance(item, _Arrived):
                    self._on_plan(item.plan, item.t)
                elif isinstance(item, PeerChange):
                    self._on_planner(item)
                self._send_due()
                t = now()
                if item is not None or t >= self._next_look:
                    self._next_look = t + POLL_PERIOD_S
                    self.link.poll()
                    self._report()
        finally:
            self._shutdown()
        return 0

    def _report(self) -> None:
        """Publish VehicleStatus (every STATUS_PERIOD_S, and at once when the engagement
        changes) and Health (every services.health_period_s); go neutral (and raise the alarm)
        when the vehicle is lost or taken from us; handshake again when it is back (and, if
        it was taken, handed over); send the pilot's figures (``mavlink.named_value_hz``)."""
        t = now()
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
                if self._engaged:  # it was ours: the pilot (or a failsafe) took it
                    self.counters["taken_over"] += 1
                    log_at = logging.WARNING if self._pilot else logging.ERROR
                    log.log(log_at, "actuator: %s; neutral until it is handed over", st.taken_over)
                else:
                    log.info("actuator: not engaged: %s", st.taken_over)
                self._send_neutral(self._current_step(), self._idle_reason())
                self._next_status = self._next_health = t
            if st.link_ok and self._vehicle_lost and st.taken_over:
                self._vehicle_lost = False  # heard again, but still the pilot's: no handshake
            lost = self._vehicle_lost or self._taken_over
            if lost and st.link_ok and not st.taken_over and t >= self._next_reconnect:
                self._reconnect(t)
                st = self.link.status() or st
            if st.engaged != self._engaged:
                self._engaged = st.engaged
                self.counters["engagements" if st.engaged else "disengagements"] += 1
                self._next_status = self._next_named = t  # the planner and the pilot at once
            if t >= self._next_status:
                self._next_status = t + STATUS_PERIOD_S
                self._publish_status(t, st)
            if self._named_period is not None and t >= self._next_named:
                idle = max(IDLE_NAMED_PERIOD_S, self._named_period)  # never more often
                self._next_named = t + (self._named_period if self._engaged else idle)
                self.link.send_named_values(self.named_values())
        if t >= self._next_health:
            self._next_health = t + self.cfg.services.health_period_s
            taken = self._taken_over and not self._pilot  # with a pilot, not an alarm
            if self._vehicle_lost or self._planner_lost or taken or self._clock_alarm:
                state = "degraded"
            elif self._taken_over:
                state = "standby"  # the pilot has the vehicle
            else:
                state = "ok"
            self._publish_health(state)

    def _publish_status(self, t: float, st: LinkStatus) -> None:
        """Publish the VehicleStatus of ``st`` at ``t`` (a bus failure is logged once)."""
        try:
            self.bus.publish(
                keys.status_key(self.cfg.bus.vehicle_id),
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
                    engaged=st.engaged,
                ),
            )
        except (BusError, ValueError) as exc:
            self._log_once("status", f"actuator: cannot publish VehicleStatus: {exc}")

    def named_values(self) -> dict[str, float]:
        """Return the figures for the pilot's GCS (NAMED_VALUE_FLOAT, names <= 10
        characters): ``SS_Engaged`` 1 / 0; from the last accepted plan ``SS_PosErr`` (m,
        the distance of its predicted position at the running step from x_d, in G) and
        ``SS_NextTrg`` (steps until the step the planner triggers next; < 0 = overdue);
        ``SS_OLLeft`` the open-loop steps left in the buffer from the running step."""
        k = self._current_step()
        out = {"SS_Engaged": 1.0 if self._engaged else 0.0}
        last = self.buffer.last_step()
        out["SS_OLLeft"] = float(max(0, last - k + 1)) if last is not None else 0.0
        plan = self._last_plan
        if plan is not None:
            if plan.states:
                x = plan.states[min(max(0, k - plan.k_start), len(plan.states) - 1)]
                out["SS_PosErr"] = math.dist(x[:3], self.cfg.scenario.x_d[:3])
            out["SS_NextTrg"] = float(plan.k_start + plan.d_i - k)
        return out

    def _idle_reason(self) -> str:
        """Return the Command reason of a neutral step while the vehicle is not ours."""
        return "not_engaged" if self._pilot else "taken_over"

    def _set_flow(self, flow: str) -> None:
        """Tell the pilot (STATUSTEXT, while engaged) that the flow of plans changed to
        ``flow`` (a key of _FLOW_TEXTS)."""
        if flow == self._flow:
            return
        self._flow = flow
        if self._engaged:
            self.link.notify(_FLOW_TEXTS[flow][1], _FLOW_TEXTS[flow][0])

    def _reconnect(self, t: float) -> None:
        """The vehicle's heartbeat is back after a loss, or the vehicle was handed back
        after it was taken from us: handshake again (mode, arm); on
        success forget every buffered control, so that only a plan received from now on
        moves the vehicle; on failure stay neutral and try again RECONNECT_PERIOD_S later."""
        log.warning("actuator: vehicle heard and handed to us; handshake again")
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
        self._last_plan = None
        self._flow = "ok"
        self._fresh_after = self.planner_clock.to_remote(now())  # None: no plan ever came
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
        if self._taken_over and not self._pilot:
            alarms.append(
                f"vehicle taken over: {self._taken_over}; hand it back armed in "
                f"{'GUIDED' if self.link.mode == 'guided' else 'MANUAL'}"
            )
        if self._planner_lost:
            alarms.append("planner lost: neutral")
        if self._clock_alarm:
            alarms.append(self._clock_alarm)
        counters = {k: int(v) for k, v in self.counters.items()}
        offset = self.planner_clock.offset
        if offset is not None:
            self._planner_offset = offset
        if self._planner_offset is not None:  # the planner's clock minus ours, last measured
            counters["clock.planner_offset_ms"] = round(1e3 * self._planner_offset)
        counters["inbox_dropped"] = self.inbox.dropped  # plans / peer changes lost to a flood
        # the link's own counts (MAVLink: foreign and malformed traffic, commands sent)
        counters.update({f"link.{k}": int(v) for k, v in self.link.counters().items()})
        counters.update({f"bus.{k}": v for k, v in self.bus.counters().items()})
        counters["cpu_ms"] = process_cpu_ms()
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
        if self._taken_over or self.clock is None:  # not ours, or no step clock: no step
            return POLL_PERIOD_S  # start is awaited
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
        if k > self._k_next and not self._taken_over:  # not ours: no step is awaited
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
                reason = self._idle_reason()
            elif self._planner_lost:
                reason = "planner_lost"
                self._set_flow("planner_lost")
            else:
                reason = "underrun" if self._had_plan else "no_plan"
                if self._had_plan:
                    self._set_flow("no_plan")
            self._send_neutral(k, reason)
            return
        sent = self.link.send_velocity(*control)
        self._sent_k = k
        self.counters["commands"] += 1
        plan_id = self.buffer.plan_id_at(k)
        status = self._plan_status.get(plan_id, "optimal")
        self._set_flow(status if status in ("fallback", "hold") else "ok")
        self._publish(k, sent, neutral=False, plan_id=plan_id, reason="plan")

    def _send_neutral(self, k: int, reason: str) -> None:
        """Send neutral now for step ``k`` and publish it with ``reason`` (while the vehicle
        is not ours, at a change of reason and then every IDLE_COMMAND_PERIOD_S: between
        those nothing is done, as the link sends the vehicle nothing then but its
        HEARTBEAT)."""
        t = now()
        idle = reason == self._idle_reason()
        if idle and reason == self._idle_published[0] and t < self._idle_published[1]:
            return
        self.link.send_neutral()
        self._sent_k = max(self._sent_k, k)
        self.counters["neutral"] += 1
        self._idle_published = (reason, t + IDLE_COMMAND_PERIOD_S) if idle else ("", 0.0)
        self._publish(k, (0.0, 0.0, 0.0), neutral=True, plan_id=-1, reason=reason)

    def _publish(
        self, k: int, sent: tuple[float, float, float], *, neutral: bool, plan_id: int, reason: str
    ) -> None:
        """Note what was sent during step ``k`` for the next Commands message, and publish
        that when it is full or this command is neutral (:meth:`_flush_commands`)."""
        try:
            cmd = command_message(
                k, sent, neutral=neutral, plan_id=plan_id, reason=reason, mode=self.link.mode,
                stamp=now(),
            )  # fmt: skip
        except ValueError as exc:  # not a Command a peer would accept (never sent as one)
            self.counters["publish_errors"] += 1
            self._log_once("publish", f"actuator: cannot publish a Command: {exc}")
            return
        if self._batch and k < self._batch[-1].k:  # a step clock started afresh
            self._flush_commands()
        self._batch.append(cmd)
        if neutral or len(self._batch) >= self.cfg.actuator.command_batch:
            self._flush_commands()

    def _flush_commands(self) -> None:
        """Publish the commands noted so far in one Commands message (none: nothing); a
        bus failure is counted and logged once, not raised."""
        batch, self._batch = self._batch, []
        if not batch:
            return
        try:
            self.bus.publish(
                self._command_key, Commands(stamp=now(), k=batch[-1].k, commands=batch)
            )
        except (BusError, ValueError) as exc:
            self.counters["publish_errors"] += 1
            self._log_once("publish", f"actuator: cannot publish the Commands: {exc}")

    def _on_plan(self, plan: Plan, arrived: float) -> None:
        """Take ``plan``, which arrived at ``arrived`` (monotonic s), into the buffer (or
        count why not); a plan for the running step that was already commanded is sent at
        once. Without a configured t0 the first plan's ``k_start`` began when it arrived."""
        if self._planner_lost:
            self._reject("planner_lost", f"plan {plan.plan_id} while the planner is gone")
            return
        if self._fresh_after is not None and plan.stamp < self._fresh_after:
            self._reject("stale", f"plan {plan.plan_id} made before the vehicle came back")
            return
        # Not made after the last accepted plan (the planner's own clock): a replay, refused
        # below unless its content is refused first. It does not measure the clock.
        replay = self._last_stamp is not None and plan.stamp <= self._last_stamp
        if not replay:
            self.planner_clock.observe(plan.stamp, arrived)
            made = self.planner_clock.to_local(plan.stamp)
            if made is not None and made > arrived + FUTURE_S:
                # stamped well after it arrived (a wrong or forged stamp): taken, it would
                # make every true plan after it a replay
                self._reject("future", f"plan {plan.plan_id} stamped {made - arrived:.1f} s"
                             " after it arrived (on our clock)")  # fmt: skip
                return
            if plan.t_start >= 0.0:
                if not self._on_planner_grid(plan):
                    return
            elif self.clock is None:
                # No configured t0, no t_start: the plan's first step began when it arrived
                # (not when it left the inbox: it may have waited there for the handshake).
                self.clock = StepClock(arrived - plan.k_start * plan.dt, self.cfg.scenario.dt)
                self._k_next = plan.k_start
                log.info("actuator: t0 taken from plan %d (k_start %d)", plan.plan_id, plan.k_start)
        assert self.clock is not None  # a replay comes after an accepted plan
        k_now = self.clock.step_now()
        rej = self.buffer.check(plan, k_now)
        if rej is not None:
            self._reject(rej.kind, f"plan {plan.plan_id}: {rej.detail}")
            return
        if replay:
            self._reject(
                "replay",
                f"plan {plan.plan_id} stamped {plan.stamp:.3f} s, not after the last accepted "
                f"plan ({self._last_stamp:.3f} s, the planner's clock)",
            )
            return
        self.buffer.accept(plan, k_now)  # checked above: taken
        self._had_plan = True
        self._last_plan = plan
        self._last_stamp = plan.stamp
        self._plan_status[plan.plan_id] = plan.status
        if len(self._plan_status) > 64:  # the buffer spans a few plans at most
            del self._plan_status[next(iter(self._plan_status))]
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
        # the next planner is another session (maybe another host): its own clock and order,
        # judged against our step clock until it is followed again
        self.planner_clock.reset()
        self._last_stamp = None
        self._fresh_after = None
        self._remote_t0 = None
        self.counters["planner_lost"] += 1
        log.warning("actuator: planner liveliness lost -> neutral")
        self._send_neutral(self._current_step(), "planner_lost")

    def _on_planner_grid(self, plan: Plan) -> bool:
        """Check (and, without a configured t0, take) the step clock of ``plan``, which
        states ``t_start``; return False when it is refused as made on another step clock.

        ``t0 < 0``: the mission's step 0 is the planner's, ``t_start - k_start dt`` on its
        clock, taken to ours through :attr:`planner_clock` again at each plan (the offset is
        refined and follows the drift); a plan whose step 0 lies more than
        ``actuator.clock_tolerance_s`` from the session's first one's (both on the planner's
        clock) is refused. ``t0 >= 0``, and the first plan of a new planner session (a
        restarted planner, maybe on another host): refused when our step ``k_start`` starts
        more than that from the planner's (taken to our clock, late by at most the tether's
        smallest delay).
        """
        dt, tol = self.cfg.scenario.dt, self.cfg.actuator.clock_tolerance_s
        remote_t0 = plan.t_start - plan.k_start * dt
        if self._remote_t0 is not None:  # following this planner session's step clock
            offset = self._remote_t0 - remote_t0
        elif self.clock is not None:  # a configured t0, or a new planner session: ours
            start = self.planner_clock.to_local(plan.t_start)
            assert start is not None  # observed just before
            offset = self.clock.time_of(plan.k_start) - start
        else:
            offset = 0.0  # t0 < 0, the first plan: its step clock becomes the mission's
        if abs(offset) > tol:
            when = f"{abs(offset):.3f} s {'before' if offset > 0 else 'after'} ours"
            self._clock_alarm = (
                f"mission clock: the planner's step {plan.k_start} starts {when}; its plans"
                " are refused"
            )
            self._reject(
                "clock",
                f"plan {plan.plan_id}: its step {plan.k_start} starts {when} (more than"
                f" actuator.clock_tolerance_s = {tol} s)",
            )
            return False
        self._clock_alarm = ""
        if self.cfg.scenario.t0 < 0:
            if self._remote_t0 is None:
                self._remote_t0 = remote_t0
            local_t0 = self.planner_clock.to_local(self._remote_t0)
            assert local_t0 is not None
            first = self.clock is None
            self.clock = StepClock(local_t0, dt)
            if first:
                self._k_next = plan.k_start
                log.info(
                    "actuator: t0 taken from plan %d (k_start %d): the planner's step 0 on"
                    " our clock, its clock %+.3f s from ours",
                    plan.plan_id,
                    plan.k_start,
                    self.planner_clock.offset or 0.0,
                )
        return True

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
        self._flush_commands()  # what "stop" did not publish (it failed)
        try:
            self.link.close()
        except Exception:
            log.exception("actuator: closing the link failed")
        self._publish_health("stopped")
        log.info("actuator: stopped; counters %s", dict(self.counters))
