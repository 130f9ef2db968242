"""simplant's vehicle: an ArduSub-like MAVLink 2 autopilot endpoint.

Owns: what the simulated vehicle says and accepts on MAVLink, modelled on ArduSub's
source (GCS_MAVLink_Sub.cpp, GCS_Common.cpp, GCS_Signing.cpp, failsafe.cpp,
mode_guided.cpp; docs/vehicle.md cites the lines): HEARTBEAT at 1 Hz as
MAV_TYPE_SUBMARINE / MAV_AUTOPILOT_ARDUPILOTMEGA from component 1 on every channel,
ArduSub's mode numbers, which packets it accepts from whom (``accept_packet``: its own
system's components, its GCS, and anyone unless SYSID_ENFORCE), arming by
MAV_CMD_COMPONENT_ARM_DISARM, modes by MAV_CMD_DO_SET_MODE or SET_MODE, body- and
local-frame velocity set-points (SET_POSITION_TARGET_LOCAL_NED) in GUIDED, MANUAL_CONTROL
(from its GCS only) in the pilot modes, the guided set-point timeout (3 s), the pilot-input
failsafe (FS_PILOT_INPUT / FS_PILOT_TIMEOUT), the GCS heartbeat failsafe (FS_GCS_ENABLE /
FS_GCS_TIMEOUT, counting only traffic from SYSID_MYGCS), message signing per channel
(channel 0 accepts unsigned packets, as ArduPilot does; further channels refuse them),
telemetry at the rates each channel asked for (ATTITUDE, VFR_HUD with the heading,
GLOBAL_POSITION_INT, SCALED_PRESSURE2, SYS_STATUS, BATTERY_STATUS), REQUEST_MESSAGE, unknown
commands answered UNSUPPORTED, and a first-order, saturated thrust response.

The plant polls it from its simulation loop: :meth:`ArduSubVehicle.poll` handles what
arrived and sends what is due, :meth:`ArduSubVehicle.body_velocity` returns the velocity
actually applied, in the PAPER convention (u, w, r), and :meth:`ArduSubVehicle.set_state`
feeds the plant's state back for telemetry. Time comes from an injectable clock.

Deliberate simplifications (docs/vehicle.md): no position controller (position set-points
are logged and dropped), no sway actuator (vy is logged and dropped), every pilot mode maps
the sticks to velocities the same way, POSHOLD / AUTO / CIRCLE hold still, no geographic
position (GLOBAL_POSITION_INT has lat = lon = 0), no forwarding between channels (a router
in front of channel 0 does that), messages it does not simulate are answered as ArduPilot
answers an id it has no message for.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from common.config import Vehicle as VehicleConfig
from common.mavlink_io import MavlinkEndpoint, load_signing_key
from common.vehicle_frame import (
    ManualGains,
    body_to_paper,
    clamp,
    manual_control_to_paper,
    wrap_pi,
    yaw_ned_from_psi,
)

__all__ = ["MODE_NAMES", "ArduSubVehicle", "SubMode", "VehicleEvent"]

log = logging.getLogger(__name__)


class SubMode:
    """ArduSub's custom_mode numbers (ArduSub/mode.h, pymavlink's SUB_MODE)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    CIRCLE = 7
    SURFACE = 9
    POSHOLD = 16
    MANUAL = 19
    MOTOR_DETECT = 20
    SURFTRAK = 21


MODE_NAMES: dict[int, str] = {
    v: k for k, v in vars(SubMode).items() if not k.startswith("_") and isinstance(v, int)
}
"""ArduSub mode number -> name."""

_PILOT_MODES = frozenset({SubMode.MANUAL, SubMode.STABILIZE, SubMode.ACRO, SubMode.ALT_HOLD})
_NEEDS_POSITION = frozenset({SubMode.GUIDED, SubMode.AUTO, SubMode.CIRCLE, SubMode.POSHOLD})
_SIMULATED_MODES = _PILOT_MODES | _NEEDS_POSITION | {SubMode.SURFACE}

# SET_POSITION_TARGET type_mask bits (MAVLINK_SET_POS_TYPE_MASK_*).
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_ACC_IGNORE = 0b111 << 6
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11

_HEARTBEAT_PERIOD_S = 1.0
_GRAVITY = 9.80665


@dataclass(frozen=True, slots=True)
class VehicleEvent:
    """Something the vehicle did on its own or refused: ``time`` (vehicle clock, s), a
    short ``kind`` (e.g. ``"guided_timeout"``, ``"gcs_failsafe"``, ``"rejected"``) and a
    human ``text``."""

    time: float
    kind: str
    text: str


@dataclass
class _Channel:
    """One MAVLink channel of the autopilot (ArduPilot's MAVLINK_COMM_n): its endpoint and
    its own message intervals (s; ArduPilot keeps the rates per channel), next due times."""

    index: int
    endpoint: MavlinkEndpoint
    intervals: dict[int, float] = field(default_factory=dict)
    next_due: dict[int, float] = field(default_factory=dict)


class ArduSubVehicle:
    """The simulated ArduSub autopilot on one or more MAVLink 2 channels (see the module
    docstring).

    ``cfg`` is the ``[vehicle]`` config section; ``clock`` returns the simulation time in
    s (monotonic); ``endpoint`` replaces channel 0's, opened from ``cfg.url`` (tests);
    ``thrust_tau_s`` the thrusters' first-order lag (s, ``limits.thrust_tau_s``; 0: none).
    Channels 1.. are opened from ``cfg.extra_urls``.
    """

    def __init__(
        self,
        cfg: VehicleConfig,
        clock: Callable[[], float] = time.monotonic,
        endpoint: MavlinkEndpoint | None = None,
        thrust_tau_s: float = 0.0,
    ) -> None:
        self.cfg = cfg
        self.thrust_tau_s = thrust_tau_s
        self.clock = clock
        key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        # channel 0 accepts unsigned packets even with a key (GCS_Signing.cpp)
        self.endpoint = (
            endpoint
            if endpoint is not None
            else MavlinkEndpoint(cfg.url, cfg.sysid, cfg.compid, key=key, accept_unsigned=True)
        )
        self.channels: list[_Channel] = [_Channel(0, self.endpoint)]
        try:
            for i, url in enumerate(cfg.extra_urls, start=1):
                ep = MavlinkEndpoint(url, cfg.sysid, cfg.compid, key=key, link_id=i)
                self.channels.append(_Channel(i, ep))
        except BaseException:
            self.close()
            raise
        self.mavlink = self.endpoint.mavlink
        now = clock()
        self.boot_time = now
        self.armed = False
        self.mode = SubMode.MANUAL
        self._gains = ManualGains(
            u=1000.0 / cfg.manual_full_u, w=500.0 / cfg.manual_full_w, r=1000.0 / cfg.manual_full_r
        )
        # commanded state
        self._guided: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._guided_time: float | None = None
        self._pilot: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last_pilot_input = now  # ArduSub starts counting at boot
        self._last_gcs_seen: float | None = None
        self.failsafe_pilot = False
        self.failsafe_gcs = False
        self._guided_timed_out = False
        # applied (filtered) velocity, paper convention
        self._v = [0.0, 0.0, 0.0]
        self._target = (0.0, 0.0, 0.0)
        self._t = now
        # plant state for telemetry
        self._yaw_ned = yaw_ned_from_psi(0.0, math.radians(cfg.heading_of_chi_deg))
        self._roll = 0.0
        self._pitch = 0.0
        self._depth = cfg.target_depth_m
        self._next_heartbeat = now
        self.events: deque[VehicleEvent] = deque(maxlen=500)
        self.received: deque[tuple[float, str, tuple[float, ...]]] = deque(maxlen=2000)
        self.counters: dict[str, int] = {
            "messages": 0,
            "setpoints": 0,
            "manual_controls": 0,
            "commands": 0,
            "ignored_foreign": 0,
            "ignored_mode": 0,
            "ignored_unsupported": 0,
            "ignored_nonfinite": 0,
        }
        self._logged_once: set[str] = set()

    # ------------------------------------------------------------------ public API
    @property
    def local_address(self) -> tuple[str, int]:
        """Return the (host, port) of the vehicle's socket."""
        return self.endpoint.local_address

    @property
    def mode_name(self) -> str:
        """Return the name of the current ArduSub mode."""
        return MODE_NAMES.get(self.mode, str(self.mode))

    def poll(self, now: float | None = None, timeout_s: float = 0.0) -> int:
        """Handle every message that arrived on any channel (waiting up to ``timeout_s`` s of
        real time for the first on channel 0), run the failsafes and send the telemetry due
        at ``now`` (vehicle clock, s; the clock's time if None). Returns the number of
        messages handled."""
        t = self.clock() if now is None else now
        self._advance(t)
        n = 0
        for ch in self.channels:
            msgs = ch.endpoint.recv(timeout_s if ch.index == 0 else 0.0)
            n += len(msgs)
            for msg in msgs:
                try:
                    self._handle(msg, t, ch)
                except Exception:  # a malformed message must never stop the vehicle
                    log.exception("vehicle: error handling %s; dropped", msg.get_type())
        self._check_failsafes(t)
        self._update_target(t)
        self._send_telemetry(t)
        return n

    def body_velocity(self, now: float | None = None) -> tuple[float, float, float]:
        """Return the velocity the thrusters actually apply at ``now`` (vehicle clock, s),
        in the PAPER convention: (u m/s forward, w m/s down, r rad/s to port)."""
        t = self.clock() if now is None else now
        self._advance(t)
        return (self._v[0], self._v[1], self._v[2])

    def commanded_velocity(self, now: float | None = None) -> tuple[float, float, float]:
        """Return the saturated velocity the vehicle is steering to at ``now`` (before the
        first-order lag), paper convention (m/s, m/s down, rad/s to port)."""
        t = self.clock() if now is None else now
        self._advance(t)
        return self._target

    def set_state(
        self,
        x: Sequence[float],
        now: float | None = None,
        roll: float = 0.0,
        pitch: float = 0.0,
    ) -> None:
        """Feed the plant's state for telemetry: ``x`` = [chi, y, z, psi] in G (m, rad);
        ``roll``, ``pitch`` in rad (FRD). Non-finite values are logged and ignored."""
        vals = [float(v) for v in x[:4]] + [roll, pitch]
        if len(x) < 4 or not all(math.isfinite(v) for v in vals):
            self._log_once("bad_state", f"vehicle: non-finite or short state {list(x)} ignored")
            return
        if now is not None:
            self._advance(now)
        self._yaw_ned = yaw_ned_from_psi(vals[3], math.radians(self.cfg.heading_of_chi_deg))
        self._depth = self.cfg.target_depth_m + vals[2]
        self._roll, self._pitch = roll, pitch

    def reboot(self, now: float | None = None) -> None:
        """Restart the autopilot as a watchdog reset or a brown-out would, at ``now``
        (vehicle clock, s): disarmed, in MANUAL, no telemetry streams, the failsafe timers
        and the boot clock restarted. Its socket stays open; a caller that wants the
        vehicle silent for a while (the time a real autopilot takes to boot) stops polling
        it for that long."""
        t = self.clock() if now is None else now
        self.armed = False  # no "Disarming motors": the autopilot just stopped
        self._guided = self._pilot = (0.0, 0.0, 0.0)
        self._guided_time = None
        self.failsafe_gcs = False
        self.mode = SubMode.MANUAL
        for ch in self.channels:
            ch.intervals.clear()
            ch.next_due.clear()
        self.boot_time = t
        self._last_pilot_input = t
        self._last_gcs_seen = None
        self.failsafe_pilot = False
        self._guided_timed_out = False
        self._next_heartbeat = t
        self._event(t, "rebooted", "autopilot rebooted")
        self._update_target(t)

    def close(self) -> None:
        """Close the vehicle's sockets, every channel's (idempotent)."""
        for ch in self.channels:
            ch.endpoint.close()

    def __enter__(self) -> ArduSubVehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ dynamics
    def _advance(self, t: float) -> None:
        """Advance the failsafe timers and the first-order response to time ``t``, applying
        each timeout at its exact instant."""
        if t <= self._t:
            return
        while True:
            deadline = self._next_deadline()
            if deadline is None or deadline > t or deadline <= self._t:
                break
            self._filter_to(deadline)
            self._check_failsafes(deadline)
            self._update_target(deadline)
        self._filter_to(t)

    def _filter_to(self, t: float) -> None:
        dt = t - self._t
        if dt <= 0:
            return
        tau = self.thrust_tau_s
        a = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
        for i in range(3):
            self._v[i] += (self._target[i] - self._v[i]) * a
        self._t = t

    def _next_deadline(self) -> float | None:
        """Return the earliest pending failsafe / timeout instant (vehicle clock), if any."""
        cands: list[float] = []
        if (
            self.mode == SubMode.GUIDED
            and self._guided_time is not None
            and not self._guided_timed_out
        ):
            cands.append(self._guided_time + self.cfg.guided_timeout_s)
        if self.cfg.fs_pilot_input != 0 and not self.failsafe_pilot:
            cands.append(self._last_pilot_input + self.cfg.fs_pilot_timeout_s)
        if (
            self.cfg.fs_gcs_enable != 0
            and self._last_gcs_seen is not None
            and not self.failsafe_gcs
            and self.armed
        ):
            cands.append(self._last_gcs_seen + self.cfg.fs_gcs_timeout_s)
        return min(cands) if cands else None

    def _update_target(self, t: float) -> None:
        """Set the velocity the vehicle steers to from its mode and commands (paper
        convention, saturated)."""
        c = self.cfg
        if not self.armed:
            tgt = (0.0, 0.0, 0.0)
        elif self.mode == SubMode.GUIDED:
            tgt = (0.0, 0.0, 0.0) if self._guided_timed_out else self._guided
        elif self.mode in _PILOT_MODES:
            tgt = (0.0, 0.0, 0.0) if self.failsafe_pilot else self._pilot
        elif self.mode == SubMode.SURFACE:
            tgt = (0.0, -c.surface_speed if self._depth > 0.0 else 0.0, 0.0)
        else:
            tgt = (0.0, 0.0, 0.0)
        self._target = (
            clamp(tgt[0], -c.max_u, c.max_u),
            clamp(tgt[1], -c.max_w, c.max_w),
            clamp(tgt[2], -c.max_r, c.max_r),
        )

    # ------------------------------------------------------------------ failsafes
    def _check_failsafes(self, t: float) -> None:
        c = self.cfg
        if (
            self.mode == SubMode.GUIDED
            and self._guided_time is not None
            and not self._guided_timed_out
            and t - self._guided_time >= c.guided_timeout_s
        ):
            self._guided_timed_out = True
            self._event(t, "guided_timeout", "guided set-point timed out: stopping")
        if c.fs_pilot_input != 0:
            if t - self._last_pilot_input < c.fs_pilot_timeout_s:
                self.failsafe_pilot = False
            elif not self.failsafe_pilot:
                self.failsafe_pilot = True
                self._pilot = (0.0, 0.0, 0.0)
                self._event(t, "pilot_failsafe", "Lost manual control")
                self._statustext(2, "Lost manual control")
                if c.fs_pilot_input == 2 and self.armed:
                    self._disarm(t, "pilot input failsafe")
        if c.fs_gcs_enable == 0 or self._last_gcs_seen is None:
            return
        if t - self._last_gcs_seen < c.fs_gcs_timeout_s:
            self.failsafe_gcs = False
            return
        if self.failsafe_gcs or not self.armed:
            return
        self.failsafe_gcs = True
        self._event(t, "gcs_failsafe", f"MYGCS: {c.sysid_my_gcs}, heartbeat lost")
        self._statustext(4, f"MYGCS: {c.sysid_my_gcs}, heartbeat lost")
        if c.fs_gcs_enable == 2:
            self._disarm(t, "GCS failsafe")
        elif c.fs_gcs_enable == 3:
            self._set_mode(SubMode.ALT_HOLD, t, "GCS failsafe")
        elif c.fs_gcs_enable == 4:
            self._set_mode(SubMode.SURFACE, t, "GCS failsafe")

    # ------------------------------------------------------------------ messages
    def _accept_packet(self, msg: Any) -> bool:
        """Return whether ArduPilot looks at ``msg`` at all (GCS_MAVLINK::accept_packet):
        from its own system's components (companion computers), from its GCS, RADIO /
        RADIO_STATUS, and from anyone else only without SYSID_ENFORCE (MAV_OPTIONS bit 0)."""
        src = msg.get_srcSystem()
        if src == self.cfg.sysid or src == self.cfg.sysid_my_gcs:
            return True
        m = self.mavlink
        if msg.get_msgId() in (m.MAVLINK_MSG_ID_RADIO, m.MAVLINK_MSG_ID_RADIO_STATUS):
            return True
        return not self.cfg.sysid_enforce

    def _handle(self, msg: Any, t: float, ch: _Channel) -> None:
        self.counters["messages"] += 1
        mtype = msg.get_type()
        src = msg.get_srcSystem()
        if not self._accept_packet(msg):
            self._ignored_foreign(src, mtype)
            return
        from_gcs = src == self.cfg.sysid_my_gcs
        if mtype == "HEARTBEAT":
            if from_gcs:  # GCS_MAVLINK::handle_heartbeat: only the GCS's count
                self._last_gcs_seen = t
            return
        if mtype == "MANUAL_CONTROL":
            if not from_gcs:  # ArduSub: "Only accept control from our gcs"
                self._ignored_foreign(src, mtype)
                return
            self._handle_manual_control(msg, t)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._handle_command(msg, t, ch)
        elif mtype == "SET_MODE":
            if msg.target_system != self.cfg.sysid:
                return
            result = self._set_mode_common(msg.base_mode, msg.custom_mode, t)
            self._ack(msg, self.mavlink.MAVLINK_MSG_ID_SET_MODE, result, ch)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_set_position_target(msg, t)
        elif mtype == "REQUEST_DATA_STREAM":
            self._handle_request_data_stream(msg, ch)

    def _ignored_foreign(self, src: int, mtype: str) -> None:
        self.counters["ignored_foreign"] += 1
        self._log_once(
            f"foreign{src}{mtype}",
            f"vehicle: {mtype} from system {src} ignored (SYSID_MYGCS is "
            f"{self.cfg.sysid_my_gcs}, SYSID_ENFORCE {int(self.cfg.sysid_enforce)})",
        )

    def _handle_manual_control(self, msg: Any, t: float) -> None:
        if msg.target != self.cfg.sysid:
            return  # only accept control aimed at us
        vals = (float(msg.x), float(msg.y), float(msg.z), float(msg.r))
        self.received.append((t, "MANUAL_CONTROL", vals))
        self.counters["manual_controls"] += 1
        self._last_pilot_input = t
        self._last_gcs_seen = t  # ArduSub counts MANUAL_CONTROL as GCS traffic
        self.failsafe_pilot = False
        if msg.y != 0:
            self._log_once("sway", "vehicle: MANUAL_CONTROL y (sway) is not actuated; ignored")
        self._pilot = manual_control_to_paper(msg.x, msg.z, msg.r, self._gains)
        neutral = msg.x == 0 and msg.y == 0 and msg.z == 500 and msg.r == 0
        if self.mode not in _PILOT_MODES and not neutral:  # a neutral one is a keep-alive
            self.counters["ignored_mode"] += 1
            self._log_once(
                f"mc_mode{self.mode}",
                f"vehicle: MANUAL_CONTROL does not drive the vehicle in {self.mode_name}",
            )

    def _handle_set_position_target(self, msg: Any, t: float) -> None:
        if msg.target_system != self.cfg.sysid:
            return
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        vals = (float(frame), float(mask), msg.vx, msg.vy, msg.vz, msg.yaw_rate)
        self.received.append((t, "SET_POSITION_TARGET_LOCAL_NED", vals))
        if self.mode != SubMode.GUIDED:
            self.counters["ignored_mode"] += 1
            self._log_once(
                f"spt_mode{self.mode}",
                f"vehicle: SET_POSITION_TARGET_LOCAL_NED ignored in {self.mode_name} "
                "(ArduSub accepts it only in GUIDED)",
            )
            return
        m = self.mavlink
        body = (m.MAV_FRAME_BODY_NED, m.MAV_FRAME_BODY_OFFSET_NED, m.MAV_FRAME_BODY_FRD)
        local = (m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_LOCAL_OFFSET_NED)
        if frame not in body and frame not in local:
            self._unsupported(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} (ArduSub ignores it)")
            return
        pos_ignore = bool(mask & _POS_IGNORE)
        vel_ignore = bool(mask & _VEL_IGNORE)
        acc_ignore = bool(mask & _ACC_IGNORE)
        yaw_ignore = bool(mask & _YAW_IGNORE)
        yaw_rate_ignore = bool(mask & _YAW_RATE_IGNORE)
        if not acc_ignore or (pos_ignore and vel_ignore):
            self._unsupported(
                f"SET_POSITION_TARGET_LOCAL_NED type_mask {mask:#06x} (ArduSub ignores it)"
            )
            return
        if not pos_ignore:
            self._unsupported(
                f"SET_POSITION_TARGET_LOCAL_NED position target (mask {mask:#06x}): "
                "ArduSub accepts it, this simulator has no position controller"
            )
            return
        if not all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz, msg.yaw_rate)):
            self.counters["ignored_nonfinite"] += 1
            self._log_once("nonfinite", "vehicle: non-finite velocity set-point dropped")
            return
        vx, vy = float(msg.vx), float(msg.vy)
        if frame in local:  # NED velocity -> body axes through the current yaw
            cy, sy = math.cos(self._yaw_ned), math.sin(self._yaw_ned)
            vx, vy = cy * msg.vx + sy * msg.vy, -sy * msg.vx + cy * msg.vy
        if abs(vy) > 1e-6:
            self._log_once("vy", "vehicle: sway velocity (vy) is not actuated; ignored")
        yaw_rate = 0.0
        if not yaw_rate_ignore:
            yaw_rate = float(msg.yaw_rate)
        elif not yaw_ignore:
            self._log_once("yaw", "vehicle: yaw-angle targets are not simulated; holding yaw")
        self._guided = body_to_paper(vx, float(msg.vz), yaw_rate)
        self._guided_time = t
        self._guided_timed_out = False
        self.counters["setpoints"] += 1

    def _unsupported(self, what: str) -> None:
        self.counters["ignored_unsupported"] += 1
        self._log_once(what, f"vehicle: unsupported {what}")

    def _handle_command(self, msg: Any, t: float, ch: _Channel) -> None:
        command, tsys, tcomp = int(msg.command), msg.target_system, msg.target_component
        if tsys not in (0, self.cfg.sysid) or tcomp not in (0, self.cfg.compid):
            return  # not for us (a router would forward it)
        self.counters["commands"] += 1
        m = self.mavlink
        p1, p2 = float(msg.param1), float(msg.param2)
        requested: int | None = None  # a message asked for by REQUEST_MESSAGE
        if command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                result = self._arm(t)
            elif p1 == 0.0:
                self._disarm(t, "GCS command")
                result = m.MAV_RESULT_ACCEPTED
            else:
                result = m.MAV_RESULT_UNSUPPORTED
        elif command == m.MAV_CMD_DO_SET_MODE:
            result = self._set_mode_common(int(p1) if math.isfinite(p1) else 0, p2, t)
        elif command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            # GCS_MAVLINK::handle_command_set_message_interval: param3 must be 0
            p3 = float(msg.param3)
            result = m.MAV_RESULT_DENIED if p3 != 0.0 else self._set_interval(p1, p2, ch)
        elif command == m.MAV_CMD_REQUEST_MESSAGE:
            # handle_command_request_message: FAILED for an id it has no message for; the
            # message is queued (send_message) and so leaves after the ACK
            result = m.MAV_RESULT_FAILED
            if math.isfinite(p1) and (int(p1) in _STREAMABLE or int(p1) == 0):
                requested = int(p1)
                result = m.MAV_RESULT_ACCEPTED
        else:
            result = m.MAV_RESULT_UNSUPPORTED
            self._log_once(f"cmd{command}", f"vehicle: command {command} unsupported")
        self._ack(msg, command, result, ch)
        if requested == m.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat((ch,))
        elif requested is not None:
            self._send_message(requested, t, ch)

    def _ack(self, msg: Any, command: int, result: int, ch: _Channel) -> None:
        """COMMAND_ACK on the channel the command came in on, addressed to its sender
        (target_system / target_component = the sender's ids, as ArduPilot does)."""
        ch.endpoint.send(
            self.mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _arm(self, t: float) -> int:
        m = self.mavlink
        if self.armed:
            return int(m.MAV_RESULT_ACCEPTED)
        if not self.cfg.prearm_ok:
            self._statustext(2, "PreArm: simulated pre-arm check failure")
            self._event(t, "rejected", "arming refused: pre-arm check")
            return int(m.MAV_RESULT_FAILED)
        if self.mode in _NEEDS_POSITION and not self.cfg.has_position_estimate:
            self._statustext(2, "Arm: Mode requires position")
            return int(m.MAV_RESULT_FAILED)
        self.armed = True
        self._guided_time = None
        self._guided = (0.0, 0.0, 0.0)
        self._event(t, "armed", "armed")
        return int(m.MAV_RESULT_ACCEPTED)

    def _disarm(self, t: float, why: str) -> None:
        if self.armed:
            self._event(t, "disarmed", f"disarmed ({why})")
            self._statustext(6, f"Disarming motors ({why})")
        self.armed = False
        self._guided = (0.0, 0.0, 0.0)
        self._guided_time = None
        self._pilot = (0.0, 0.0, 0.0)
        self.failsafe_gcs = False
        self._update_target(t)

    def _set_mode_common(self, base_mode: float, custom_mode: float, t: float) -> int:
        m = self.mavlink
        if not int(base_mode) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(m.MAV_RESULT_UNSUPPORTED)
        if not math.isfinite(custom_mode):
            return int(m.MAV_RESULT_FAILED)
        return int(
            m.MAV_RESULT_ACCEPTED
            if self._set_mode(int(custom_mode), t, "GCS command")
            else m.MAV_RESULT_FAILED
        )

    def _set_mode(self, mode: int, t: float, why: str) -> bool:
        if mode not in _SIMULATED_MODES:
            self._statustext(4, f"Flight mode change failed: {mode}")
            return False
        if mode in _NEEDS_POSITION and not self.cfg.has_position_estimate:
            self._statustext(4, f"Mode change failed: {MODE_NAMES[mode]} requires position")
            self._event(t, "rejected", f"{MODE_NAMES[mode]} refused: no position estimate")
            return False
        if mode != self.mode:
            self._event(t, "mode", f"mode {MODE_NAMES[mode]} ({why})")
        self.mode = mode
        self._guided = (0.0, 0.0, 0.0)
        self._guided_time = None
        self._guided_timed_out = False
        self._update_target(t)
        return True

    # ------------------------------------------------------------------ telemetry
    def intervals(self, channel: int = 0) -> dict[int, float]:
        """Return the message intervals (s, by message id; 0 = not streamed) that channel
        ``channel`` was asked for."""
        return dict(self.channels[channel].intervals)

    def _set_interval(self, msgid: float, interval_us: float, ch: _Channel) -> int:
        """Set ``ch``'s interval of message ``msgid`` as GCS_MAVLINK::set_message_interval
        does: -1 stops it, 0 is the default rate (here: not streamed), below 1 ms is 1 ms,
        above 60 s is 60 s, other negatives and ids without a simulated message DENIED."""
        m = self.mavlink
        if not (math.isfinite(msgid) and math.isfinite(interval_us)):
            return int(m.MAV_RESULT_FAILED)
        mid = int(msgid)
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return int(m.MAV_RESULT_ACCEPTED if interval_us <= 0 else m.MAV_RESULT_DENIED)
        if mid not in _STREAMABLE:
            return int(m.MAV_RESULT_DENIED)
        if interval_us == -1 or interval_us == 0:
            ch.intervals[mid] = 0.0  # stop; "default rate": nothing is streamed by default
        elif interval_us < 0:
            return int(m.MAV_RESULT_DENIED)
        else:
            ch.intervals[mid] = min(max(interval_us * 1e-6, 0.001), 60.0)
            ch.next_due[mid] = self._t
        return int(m.MAV_RESULT_ACCEPTED)

    def _handle_request_data_stream(self, msg: Any, ch: _Channel) -> None:
        if msg.target_system != self.cfg.sysid:
            return
        m = self.mavlink
        streams = {
            m.MAV_DATA_STREAM_RAW_SENSORS: (m.MAVLINK_MSG_ID_SCALED_PRESSURE2,),
            m.MAV_DATA_STREAM_EXTENDED_STATUS: (m.MAVLINK_MSG_ID_SYS_STATUS,),
            m.MAV_DATA_STREAM_POSITION: (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
            m.MAV_DATA_STREAM_EXTRA1: (m.MAVLINK_MSG_ID_ATTITUDE,),
            m.MAV_DATA_STREAM_EXTRA2: (m.MAVLINK_MSG_ID_VFR_HUD,),
            m.MAV_DATA_STREAM_EXTRA3: (m.MAVLINK_MSG_ID_BATTERY_STATUS,),
        }
        sid = int(msg.req_stream_id)
        ids = tuple(i for v in streams.values() for i in v) if sid == 0 else streams.get(sid, ())
        rate = float(msg.req_message_rate)
        for mid in ids:
            on = msg.start_stop != 0 and rate > 0
            self._set_interval(mid, 1e6 / rate if on else -1, ch)

    def _send_telemetry(self, t: float) -> None:
        if t >= self._next_heartbeat:
            self._send_heartbeat(self.channels)
            self._next_heartbeat = max(self._next_heartbeat + _HEARTBEAT_PERIOD_S, t)
        for ch in self.channels:
            for mid, interval in ch.intervals.items():
                if interval <= 0:
                    continue
                due = ch.next_due.get(mid, t)
                if t >= due:
                    self._send_message(mid, t, ch)
                    nxt = due + interval
                    ch.next_due[mid] = nxt if nxt > t else t + interval

    def _send_heartbeat(self, channels: Sequence[_Channel] | None = None) -> None:
        """Send HEARTBEAT on ``channels`` (all if None)."""
        m = self.mavlink
        base = (
            m.MAV_MODE_FLAG_STABILIZE_ENABLED
            | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        )
        if self.mode in _NEEDS_POSITION:
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        if self.failsafe_gcs or self.failsafe_pilot:
            status = m.MAV_STATE_CRITICAL
        else:
            status = m.MAV_STATE_ACTIVE if self.armed else m.MAV_STATE_STANDBY
        msg = m.MAVLink_heartbeat_message(
            m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status, 3
        )
        for ch in self.channels if channels is None else channels:
            ch.endpoint.send(msg)

    def _boot_ms(self, t: float) -> int:
        return int((t - self.boot_time) * 1000.0) & 0xFFFFFFFF

    def _heading_cdeg(self) -> int:
        """Return the heading as ArduPilot's ``ahrs.yaw_sensor``: NED yaw in centidegrees,
        0..35999."""
        return int((math.degrees(self._yaw_ned) % 360.0) * 100.0) % 36000

    def _send_message(self, mid: int, t: float, ch: _Channel) -> None:
        """Send message ``mid`` (one of _STREAMABLE) on channel ``ch`` at time ``t``."""
        m = self.mavlink
        c = self.cfg
        u, w, r = self._v
        if mid == m.MAVLINK_MSG_ID_ATTITUDE:
            msg = m.MAVLink_attitude_message(
                self._boot_ms(t), self._roll, self._pitch, wrap_pi(self._yaw_ned), 0.0, 0.0, -r
            )
        elif mid == m.MAVLINK_MSG_ID_VFR_HUD:
            heading = self._heading_cdeg() // 100  # (ahrs.yaw_sensor / 100) % 360
            throttle = round(50 - 50 * clamp(w / c.max_w, -1.0, 1.0))
            msg = m.MAVLink_vfr_hud_message(abs(u), abs(u), heading, throttle, -self._depth, -w)
        elif mid == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            # GCS_MAVLINK::send_global_position_int with ArduSub's altitudes (mm, up):
            # velocity NED in cm/s, hdg = ahrs.yaw_sensor; no geographic position here
            alt_mm = round(-self._depth * 1000.0)
            vn, ve = u * math.cos(self._yaw_ned), u * math.sin(self._yaw_ned)
            msg = m.MAVLink_global_position_int_message(
                self._boot_ms(t), 0, 0, alt_mm, alt_mm, round(vn * 100), round(ve * 100),
                round(w * 100), self._heading_cdeg(),
            )  # fmt: skip
        elif mid == m.MAVLINK_MSG_ID_BATTERY_STATUS:
            # GCS_MAVLINK::send_battery_status without cell voltages: the pack voltage in
            # the first cell, the others "no cell" (UINT16_MAX); unknown temperature
            cells = [min(int(c.battery_v * 1000), 0xFFFE)] + [0xFFFF] * 9
            msg = m.MAVLink_battery_status_message(
                0, m.MAV_BATTERY_FUNCTION_UNKNOWN, m.MAV_BATTERY_TYPE_UNKNOWN, 0x7FFF, cells,
                -1, -1, -1, _BATTERY_REMAINING_PCT,
            )  # fmt: skip
        elif mid == m.MAVLINK_MSG_ID_SCALED_PRESSURE2:
            press = c.surface_pressure_pa + c.fluid_density * _GRAVITY * max(self._depth, 0.0)
            msg = m.MAVLink_scaled_pressure2_message(
                self._boot_ms(t), press / 100.0, 0.0, round(c.water_temperature_c * 100), 0
            )
        elif mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (
                m.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | m.MAV_SYS_STATUS_SENSOR_BATTERY
            )
            msg = m.MAVLink_sys_status_message(
                sensors, sensors, sensors, 100, int(c.battery_v * 1000), -1,
                _BATTERY_REMAINING_PCT, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
        else:
            return
        ch.endpoint.send(msg)

    def _statustext(self, severity: int, text: str) -> None:
        """Send STATUSTEXT on every channel (ArduPilot's send_text goes to all)."""
        msg = self.mavlink.MAVLink_statustext_message(severity, text.encode("ascii")[:50], 0, 0)
        for ch in self.channels:
            ch.endpoint.send(msg)

    # ------------------------------------------------------------------ logging
    def _event(self, t: float, kind: str, text: str) -> None:
        self.events.append(VehicleEvent(t, kind, text))
        self.counters[f"event.{kind}"] = self.counters.get(f"event.{kind}", 0) + 1
        log.info("vehicle t=%.3f: %s", t - self.boot_time, text)

    def _log_once(self, key: str, text: str) -> None:
        if key not in self._logged_once:
            self._logged_once.add(key)
            log.warning(text)


#: the messages it simulates (streamed on request, sent on REQUEST_MESSAGE): ATTITUDE,
#: VFR_HUD, SCALED_PRESSURE2, SYS_STATUS, GLOBAL_POSITION_INT, BATTERY_STATUS
_STREAMABLE = frozenset({30, 74, 137, 1, 33, 147})
_BATTERY_REMAINING_PCT = 90
