"""The actuator's MAVLink link: the companion (or GCS) end that drives an ArduSub vehicle
it shares with a pilot.

Owns: our identity (``mavlink.identity``: the vehicle's own system id with component 191 as
a companion computer, or a GCS id), the start-up handshake (wait for the autopilot's
HEARTBEAT from component 1, ask only for the telemetry that does not arrive by itself, and
with ``engage = "auto"`` set the mode and arm, confirmed by COMMAND_ACKs addressed to us
and the armed flag), engagement (with ``engage = "pilot"``, the default, commands leave
only while the pilot has the vehicle armed in our mode: the link never arms it and never
changes its mode), our HEARTBEAT at the configured rate, turning the paper's control
(u, w, r) into exactly one MAVLink command per step (GUIDED: SET_POSITION_TARGET_LOCAL_NED
in MAV_FRAME_BODY_NED with a velocity + yaw-rate type mask; MANUAL: MANUAL_CONTROL with
calibrated gains, y held 0), clamping it to the input box so that no out-of-range or
non-finite value ever leaves, refreshing it well inside ArduSub's 3 s guided timeout, the
link-side failsafes (a stale command becomes neutral; no vehicle HEARTBEAT for
``vehicle_timeout_s`` = vehicle lost), noticing that the pilot took the vehicle (disarmed,
by a pilot, a failsafe or a reboot; switched out of our mode) and then sending nothing but
our HEARTBEAT, what the pilot's GCS shows (STATUSTEXT on every change of state,
rate-limited; NAMED_VALUE_FLOAT figures), disarming (``engage = "auto"`` only), and parsing
telemetry into :class:`VehicleTelemetry`. :class:`MavlinkVehicleLink` is the service's
:class:`services.actuator.link.VehicleLink` over it; :func:`open_link` picks the link
``[actuator] link`` names (this one, or the logging link).

Mapping between the paper and MAVLink: common/vehicle_frame.py and docs/vehicle.md.
Not thread-safe by itself beyond one lock: :meth:`MavlinkLink.send_velocity` and
:meth:`MavlinkLink.poll` may be called from different threads.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from common.config import Config, Limits, Mavlink
from common.mavlink_io import MavlinkEndpoint, load_signing_key
from common.vehicle_frame import (
    MANUAL_Z_NEUTRAL,
    ManualGains,
    paper_to_body,
    paper_to_manual_control,
)
from services.actuator.link import (
    SEVERITY_INFO,
    SEVERITY_NOTICE,
    SEVERITY_WARNING,
    LinkStatus,
    LoggingLink,
    VehicleLink,
)

__all__ = [
    "GUIDED_VELOCITY_TYPE_MASK",
    "HandshakeError",
    "HandshakeInterruptedError",
    "MavlinkLink",
    "MavlinkVehicleLink",
    "VehicleTelemetry",
    "open_link",
]

log = logging.getLogger(__name__)

GUIDED_VELOCITY_TYPE_MASK = 0b0000_0101_1100_0111
"""SET_POSITION_TARGET type_mask: ignore position (bits 0-2), acceleration (6-8) and yaw
(10); use velocity (3-5) and yaw rate (11). = 0x05C7 = 1479."""

_MODE_GUIDED = 4
_MODE_MANUAL = 19
_MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 7: "CIRCLE"}
_MODE_NAMES |= {9: "SURFACE", 16: "POSHOLD", 19: "MANUAL", 20: "MOTOR_DETECT", 21: "SURFTRAK"}
_GRAVITY = 9.80665
#: STATUSTEXT text and NAMED_VALUE_FLOAT name lengths (MAVLink char[50], char[10])
_TEXT_LEN = 50
_NAME_LEN = 10


class HandshakeError(RuntimeError):
    """The vehicle did not come up for control: no HEARTBEAT, a refused or unacknowledged
    mode change or arming, or no armed flag in time. The message says which step failed."""


class HandshakeInterruptedError(HandshakeError):
    """:meth:`MavlinkLink.interrupt` ended a handshake before it finished (a stop request)."""


@dataclass
class VehicleTelemetry:
    """What the link knows of the vehicle; times on the link's clock (s).

    ``armed`` from HEARTBEAT.base_mode; ``mode`` ArduSub's custom_mode (None before the
    first HEARTBEAT); ``roll``, ``pitch``, ``yaw`` (rad, NED, yaw clockwise from north),
    ``yaw_rate`` (rad/s, clockwise) from ATTITUDE; ``depth_m`` (m, positive down) from
    VFR_HUD.alt (or, until a VFR_HUD came, from SCALED_PRESSURE2); ``depth_pressure_m``
    from SCALED_PRESSURE2 with the configured water density; ``battery_v`` (V) and
    ``battery_pct`` from SYS_STATUS; ``last_heartbeat`` the time of the last vehicle
    HEARTBEAT; ``lost`` when it is older than ``vehicle_timeout_s``; ``status_texts``
    the last STATUSTEXTs.
    """

    sysid: int | None = None
    armed: bool = False
    mode: int | None = None
    system_status: int | None = None
    roll: float | None = None
    pitch: float | None = None
    yaw: float | None = None
    yaw_rate: float | None = None
    depth_m: float | None = None
    depth_pressure_m: float | None = None
    battery_v: float | None = None
    battery_pct: int | None = None
    last_heartbeat: float | None = None
    last_attitude: float | None = None
    lost: bool = False
    status_texts: deque[str] = field(default_factory=lambda: deque(maxlen=20))

    @property
    def mode_name(self) -> str:
        """Return the ArduSub name of ``mode`` ("?" before the first HEARTBEAT)."""
        return mode_name(self.mode)

    def heartbeat_age(self, now: float) -> float:
        """Return the age (s) of the last vehicle HEARTBEAT at ``now``; inf if none yet."""
        return math.inf if self.last_heartbeat is None else now - self.last_heartbeat


def mode_name(mode: int | None) -> str:
    """Return the ArduSub name of custom_mode ``mode`` ("?" for None)."""
    return "?" if mode is None else _MODE_NAMES.get(mode, str(mode))


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class MavlinkLink:
    """The companion / GCS end of the MAVLink link to one ArduSub vehicle.

    ``cfg`` is the ``[mavlink]`` section, ``limits`` the input box (9) every command is
    clamped to; ``clock`` returns monotonic time in s; ``endpoint`` replaces the one
    opened from ``cfg.url`` (tests, benchmarks). Our (system, component) ids are
    ``cfg.identity_ids()``: ``sysid`` and ``compid``.
    """

    def __init__(
        self,
        cfg: Mavlink,
        limits: Limits,
        clock: Callable[[], float] = time.monotonic,
        endpoint: MavlinkEndpoint | None = None,
    ) -> None:
        self.cfg = cfg
        self.limits = limits
        self.clock = clock
        self.sysid, self.compid = cfg.identity_ids()
        key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        self.endpoint = (
            endpoint
            if endpoint is not None
            else MavlinkEndpoint(
                cfg.url, self.sysid, self.compid, key=key, link_id=cfg.signing_link_id
            )
        )
        m = self.mavlink = self.endpoint.mavlink
        self._mav: Any = self.endpoint.mav
        self._lock = threading.Lock()
        self._interrupt = threading.Event()  # set by interrupt(): handshakes end at once
        self._in_handshake = False
        self.telemetry = VehicleTelemetry()
        self._target_sysid = cfg.vehicle_sysid
        self._guided = cfg.command_mode == "guided_velocity"
        self._pilot = cfg.engage == "pilot"  # never arm, never change the mode
        companion = cfg.identity == "companion"
        self._gains = ManualGains(cfg.manual_gain_u, cfg.manual_gain_w, cfg.manual_gain_r)
        self._hb_type = m.MAV_TYPE_ONBOARD_CONTROLLER if companion else m.MAV_TYPE_GCS
        self._hb_period = 1.0 / cfg.heartbeat_hz
        # The neutral MANUAL_CONTROL keep-alive only as a GCS in GUIDED: ArduSub ignores
        # MANUAL_CONTROL from a companion, and it would compete with the pilot's sticks.
        keepalive = self._guided and not companion and cfg.pilot_keepalive_hz > 0
        self._keepalive_period = 1.0 / cfg.pilot_keepalive_hz if keepalive else math.inf
        self._next_heartbeat = -math.inf
        self._next_keepalive = -math.inf
        self._boot = clock()
        self._command: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._command_time: float | None = None  # when the caller last gave a command
        self._last_sent = -math.inf  # when the current command last left
        self._active = False  # handshake done: commands may be sent
        self._have_vfr_depth = False
        self._needs_handshake = False  # set by a vehicle loss, cleared by handshake()
        self._taken_over = ""  # why the vehicle is no longer ours ("" while it is)
        self._expected_mode = _MODE_GUIDED if self._guided else _MODE_MANUAL  # ours
        self._ready = False  # the vehicle was heard and the telemetry set up
        self._seen: dict[int, float] = {}  # message id -> when it last came from the vehicle
        self._acks: deque[tuple[int, int]] = deque(maxlen=50)
        self._texts: deque[tuple[int, str]] = deque(maxlen=16)  # STATUSTEXTs waiting
        self._next_text = -math.inf
        self.counters: dict[str, int] = {
            "commands_sent": 0,
            "clamped": 0,
            "nonfinite": 0,
            "stale_neutral": 0,
            "vehicle_lost": 0,
            "taken_over": 0,
            "foreign_ignored": 0,
            "acks_not_ours": 0,
            "telemetry_requested": 0,
            "statustexts": 0,
            "statustexts_dropped": 0,
            "named_values": 0,
        }
        self._prebuilt_msg = self._build_prebuilt()

    # ------------------------------------------------------------------ properties
    @property
    def local_address(self) -> tuple[str, int]:
        """Return the (host, port) of the link's socket."""
        return self.endpoint.local_address

    @property
    def vehicle_lost(self) -> bool:
        """Return True when no vehicle HEARTBEAT came within ``vehicle_timeout_s``."""
        return self.telemetry.lost

    @property
    def taken_over(self) -> str:
        """Return why the vehicle is not under our control although its heartbeat is fresh
        ("" while it is, and before the first handshake): it was disarmed (by a pilot, its
        own failsafe or a reboot) or switched out of our mode, or (``engage = "pilot"``)
        the pilot has not armed it in our mode yet. Meanwhile nothing but our HEARTBEAT (and
        STATUSTEXT / NAMED_VALUE_FLOAT for the pilot) is sent, and the link never arms the
        vehicle or changes its mode by itself: once the vehicle's HEARTBEAT shows it armed
        in our mode (the pilot handed it over) this is cleared and :meth:`handshake` is
        needed before commands leave."""
        return self._taken_over

    @property
    def active(self) -> bool:
        """Return True while commands from :meth:`send_velocity` reach the vehicle (it is
        engaged): after a successful handshake that found (``engage = "pilot"``) or made
        (``"auto"``) the vehicle armed in our mode, until it is disarmed, switched, closed
        or lost (after a loss only neutral is sent until :meth:`handshake` succeeds again)."""
        return self._active and not self._needs_handshake

    @property
    def ready(self) -> bool:
        """Return True once a handshake heard the vehicle and set up its telemetry (what the
        actuator's liveliness token announces), engaged or not."""
        return self._ready

    @property
    def last_command(self) -> tuple[float, float, float]:
        """Return the clamped paper-convention command (u m/s, w m/s down, r rad/s to port)
        the link is currently sending."""
        return self._command

    # ------------------------------------------------------------------ handshake
    def handshake(self) -> VehicleTelemetry:
        """Bring the link up for control and return the vehicle's telemetry.

        Waits for the autopilot's HEARTBEAT (component 1, ``vehicle_sysid``; at once when a
        fresh one was heard), asks for the telemetry that does not arrive by itself
        (:meth:`request_telemetry`), then:

        - ``engage = "pilot"``: engages if the vehicle is armed in our mode (GUIDED for
          ``guided_velocity``, MANUAL for ``manual_control``); otherwise :attr:`taken_over`
          says that it waits for the pilot. It never arms and never changes the mode.
        - ``engage = "auto"``: sets our mode, sends neutral, arms with
          MAV_CMD_COMPONENT_ARM_DISARM and waits for its COMMAND_ACK and for the armed flag.

        The first successful handshake tells the pilot that seaservo is ready (STATUSTEXT).
        Raises HandshakeError saying which step failed (with the vehicle's last STATUSTEXT,
        if any), HandshakeInterruptedError at once after :meth:`interrupt`. May be called
        again after a loss or a hand-over.
        """
        self._active = False
        self._taken_over = ""
        self._command = (0.0, 0.0, 0.0)
        self._command_time = None
        self._in_handshake = True
        try:
            fresh = min(1.5 * self._hb_period, self.cfg.vehicle_timeout_s)
            if self.telemetry.lost or self.telemetry.heartbeat_age(self.clock()) > fresh:
                self.telemetry.lost = False
                self.wait_heartbeat(self.cfg.heartbeat_wait_s)
            self.request_telemetry()
            if not self._ready:
                self._ready = True
                self.notify(
                    f"seaservo ready: arm in {mode_name(self._expected_mode)} to engage"
                    if self._pilot
                    else "seaservo ready: arming (engage = auto)",
                    SEVERITY_INFO,
                )
            if not self._pilot:
                self.set_mode(self._expected_mode)
                self._send_neutral_now()
                self.arm()
        finally:
            self._in_handshake = False
        tel = self.telemetry
        if self._pilot and not (tel.armed and tel.mode == self._expected_mode):
            self._needs_handshake = True
            self._taken_over = (
                f"waiting for the pilot to arm in {mode_name(self._expected_mode)} "
                f"(vehicle {'armed' if tel.armed else 'disarmed'} in {tel.mode_name})"
            )
            log.info("mavlink: vehicle %s heard; %s", self._target_sysid, self._taken_over)
            return tel
        self._active = True
        self._needs_handshake = False
        self._command_time = self.clock()
        self._send_command(self.clock())
        self.notify(f"seaservo engaged: driving in {tel.mode_name}", SEVERITY_INFO)
        log.info("mavlink: vehicle %s armed in %s: engaged", self._target_sysid, tel.mode_name)
        return tel

    def interrupt(self) -> None:
        """End a handshake in progress, and any later one, at once with
        HandshakeInterruptedError (how a stop request gets through a handshake that may wait
        tens of seconds for a silent vehicle). Commands, polls and :meth:`disarm` are not
        affected. Safe from a signal handler or another thread."""
        self._interrupt.set()

    def _wait_poll(self, timeout_s: float) -> None:
        """One poll of a handshake's wait loop; raise HandshakeInterruptedError after
        :meth:`interrupt` (only inside :meth:`handshake`: a disarm on close still runs)."""
        if self._in_handshake and self._interrupt.is_set():
            raise HandshakeInterruptedError("handshake interrupted by a stop request")
        self.poll(timeout_s=timeout_s)

    def wait_heartbeat(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` (s) for an autopilot HEARTBEAT from component 1 of the
        configured system (any system if ``vehicle_sysid`` is 0) and return its system id.
        Raises HandshakeError on timeout."""
        deadline = self.clock() + timeout_s
        start_hb = self.telemetry.last_heartbeat
        while True:
            self._wait_poll(0.02)
            hb = self.telemetry.last_heartbeat
            if hb is not None and hb != start_hb and self.telemetry.sysid is not None:
                return self.telemetry.sysid
            if self.clock() >= deadline:
                raise HandshakeError(
                    f"no HEARTBEAT from an autopilot (system {self.cfg.vehicle_sysid or 'any'}, "
                    f"component 1) within {timeout_s:g} s on {self.cfg.url}"
                )

    def request_telemetry(self) -> list[int]:
        """Ask for the telemetry that does not arrive by itself; return the message ids
        asked for.

        Listens up to ``telemetry_wait_s`` (s) for ATTITUDE, VFR_HUD, SCALED_PRESSURE2 and
        SYS_STATUS (those with a rate > 0), then asks for each one that did not come in that
        window at its configured rate with MAV_CMD_SET_MESSAGE_INTERVAL (where that is not
        accepted: REQUEST_DATA_STREAM). What already arrives is left at the rate it has: a
        pilot's GCS on the same autopilot channel asked for it, and ArduPilot keeps one rate
        per channel for everyone on it. Never raises: telemetry is not needed to drive.
        """
        m = self.mavlink
        wanted = [
            (msgid, hz, stream)
            for msgid, hz, stream in (
                (m.MAVLINK_MSG_ID_ATTITUDE, self.cfg.attitude_hz, m.MAV_DATA_STREAM_EXTRA1),
                (m.MAVLINK_MSG_ID_VFR_HUD, self.cfg.depth_hz, m.MAV_DATA_STREAM_EXTRA2),
                (
                    m.MAVLINK_MSG_ID_SCALED_PRESSURE2,
                    self.cfg.depth_hz,
                    m.MAV_DATA_STREAM_RAW_SENSORS,
                ),
                (
                    m.MAVLINK_MSG_ID_SYS_STATUS,
                    self.cfg.sys_status_hz,
                    m.MAV_DATA_STREAM_EXTENDED_STATUS,
                ),
            )
            if hz > 0
        ]
        window = self.cfg.telemetry_wait_s
        start = self.clock()

        def missing() -> list[tuple[int, float, int]]:
            t = self.clock()
            return [w for w in wanted if t - self._seen.get(w[0], -math.inf) > window]

        while missing() and self.clock() - start < window:
            self._wait_poll(0.02)
        asked = missing()
        if len(asked) < len(wanted):
            log.info(
                "mavlink: telemetry arriving by itself (left as it is): %s",
                [self._msg_name(w[0]) for w in wanted if w not in asked],
            )
        for msgid, hz, stream in asked:
            self.counters["telemetry_requested"] += 1
            result = self.command_long(
                m.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msgid), 1e6 / hz], retries=0
            )
            if result != m.MAV_RESULT_ACCEPTED:
                log.info(
                    "mavlink: SET_MESSAGE_INTERVAL(%d) -> %s; REQUEST_DATA_STREAM", msgid, result
                )
                with self._lock:
                    self.endpoint.send(
                        m.MAVLink_request_data_stream_message(
                            self._target_sysid, 1, stream, max(1, round(hz)), 1
                        )
                    )
        return [w[0] for w in asked]

    def _msg_name(self, msgid: int) -> str:
        cls = self.mavlink.mavlink_map.get(msgid)
        return str(cls.msgname) if cls is not None else str(msgid)

    def set_mode(self, mode: int) -> None:
        """Switch the vehicle to ArduSub mode number ``mode`` with MAV_CMD_DO_SET_MODE and
        wait until HEARTBEAT reports it. Raises HandshakeError if refused or not seen."""
        m = self.mavlink
        name = _MODE_NAMES.get(mode, str(mode))
        result = self.command_long(
            m.MAV_CMD_DO_SET_MODE, [float(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode)]
        )
        if result is None:
            raise HandshakeError(f"no COMMAND_ACK for the change to {name}{self._last_text()}")
        if result != m.MAV_RESULT_ACCEPTED:
            raise HandshakeError(
                f"vehicle refused mode {name} ({self._result_name(result)})"
                f"{self._last_text()}"
                + (
                    " - GUIDED needs a position estimate (DVL); use manual_control"
                    if mode == _MODE_GUIDED
                    else ""
                )
            )
        self._wait_for(lambda: self.telemetry.mode == mode, f"HEARTBEAT in mode {name}")

    def arm(self) -> None:
        """Arm with MAV_CMD_COMPONENT_ARM_DISARM and wait for the armed flag in HEARTBEAT.
        Raises HandshakeError on refusal, a missing COMMAND_ACK or no armed flag in time."""
        m = self.mavlink
        result = self.command_long(m.MAV_CMD_COMPONENT_ARM_DISARM, [1.0])
        if result is None:
            raise HandshakeError(f"no COMMAND_ACK for arming{self._last_text()}")
        if result != m.MAV_RESULT_ACCEPTED:
            raise HandshakeError(
                f"vehicle refused to arm ({self._result_name(result)}){self._last_text()}"
            )
        self._wait_for(lambda: self.telemetry.armed, "the armed flag in HEARTBEAT")

    def notify(self, text: str, severity: int = SEVERITY_INFO) -> None:
        """Queue STATUSTEXT ``text`` (at most 50 ASCII characters are sent) of MAV_SEVERITY
        ``severity`` for the pilot's GCS. At most one leaves per ``statustext_interval_s``
        (the others wait, the oldest is dropped beyond 16); a text equal to the last one
        queued is not repeated. Safe from any thread."""
        text = text.encode("ascii", "replace")[:_TEXT_LEN].decode("ascii")
        with self._lock:
            if self._texts and self._texts[-1][1] == text:
                return
            if len(self._texts) == self._texts.maxlen:
                self.counters["statustexts_dropped"] += 1
            self._texts.append((severity, text))
        log.info("mavlink: to the pilot: %s", text)

    def send_named_values(self, values: Mapping[str, float], now: float | None = None) -> None:
        """Send each finite value of ``values`` as NAMED_VALUE_FLOAT (names cut to 10
        characters), for the pilot's GCS; time_boot_ms is the link's clock since start."""
        t = self.clock() if now is None else now
        boot_ms = int((t - self._boot) * 1000.0) & 0xFFFFFFFF
        m = self.mavlink
        with self._lock:
            for name, value in values.items():
                if not _finite(value):
                    continue
                self._mav.send(
                    m.MAVLink_named_value_float_message(
                        boot_ms, name.encode("ascii", "replace")[:_NAME_LEN], float(value)
                    )
                )
                self.counters["named_values"] += 1

    def disarm(self, timeout_s: float | None = None) -> bool:
        """Send neutral, then MAV_CMD_COMPONENT_ARM_DISARM(0); return True once the vehicle
        acknowledged it (ACCEPTED) or reports itself disarmed within ``timeout_s`` (s)."""
        m = self.mavlink
        self._active = False
        self._command = (0.0, 0.0, 0.0)
        self._send_neutral_now()
        result = self.command_long(
            m.MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0],
            timeout_s=timeout_s if timeout_s is not None else self.cfg.ack_timeout_s,
        )
        ok = result == m.MAV_RESULT_ACCEPTED or not self.telemetry.armed
        if not ok:
            log.error("mavlink: disarm not acknowledged (%s)", result)
        return ok

    # ------------------------------------------------------------------ per step
    def send_velocity(
        self, u: float, w: float, r: float, now: float | None = None
    ) -> tuple[float, float, float]:
        """Command the paper's control (u m/s surge, w m/s heave down, r rad/s yaw rate to
        port) now and return what was sent after clamping to the input box. Non-finite
        input sends neutral instead (counted, logged). Before the handshake nothing leaves;
        after a vehicle loss, neutral is sent until a new handshake. Either way the
        returned triple is what the vehicle was told (m/s, m/s down, rad/s to port)."""
        t = self.clock() if now is None else now
        lim = self.limits
        if not _finite(u, w, r):
            self.counters["nonfinite"] += 1
            if self.counters["nonfinite"] % 100 == 1:
                log.warning("mavlink: non-finite control (%r, %r, %r) -> neutral", u, w, r)
            cu = cw = cr = 0.0
        else:
            cu = -lim.u_bar if u < -lim.u_bar else lim.u_bar if u > lim.u_bar else float(u)
            cw = -lim.w_bar if w < -lim.w_bar else lim.w_bar if w > lim.w_bar else float(w)
            cr = -lim.r_bar if r < -lim.r_bar else lim.r_bar if r > lim.r_bar else float(r)
            if cu != u or cw != w or cr != r:
                self.counters["clamped"] += 1
        with self._lock:
            if not self._active:
                return (0.0, 0.0, 0.0)
            if self.telemetry.lost or self._needs_handshake:
                cu = cw = cr = 0.0  # never resume on a lost link before a new handshake
            self._command = (cu, cw, cr)
            self._command_time = t
            self._send_command_locked(t)
        return (cu, cw, cr)

    def send_neutral(self, now: float | None = None) -> None:
        """Command zero surge, heave and yaw rate now (and keep sending it on refresh)."""
        self.send_velocity(0.0, 0.0, 0.0, now)

    def poll(self, now: float | None = None, timeout_s: float = 0.0) -> int:
        """Read telemetry (waiting up to ``timeout_s`` s for the first bytes), send our
        HEARTBEAT and the guided-mode pilot keep-alive when due, re-send the current
        command when older than ``setpoint_refresh_s``, turn a command older than
        ``command_timeout_s`` into neutral, and detect vehicle loss. ``now`` is the link
        clock (s). Returns the number of messages read."""
        msgs = self.endpoint.recv(timeout_s)
        t = self.clock() if now is None else now
        with self._lock:
            for msg in msgs:
                try:
                    self._handle(msg, t)
                except Exception:
                    log.exception("mavlink: error handling %s; dropped", msg.get_type())
            self._periodic_locked(t)
        return len(msgs)

    def close(self) -> None:
        """With ``engage = "auto"`` and ``disarm_on_close``, disarm the vehicle it armed
        (best effort; not a vehicle that was :attr:`taken_over`); with ``engage =
        "pilot"`` leave the vehicle as it is (the pilot armed it) and tell the pilot. Then
        close the socket."""
        try:
            # a vehicle someone else took (a pilot driving it) is left as it is
            mine = self._active or (self.telemetry.armed and not self._taken_over)
            if self.cfg.disarm_on_close and mine and not self._pilot:
                self.disarm(timeout_s=min(self.cfg.ack_timeout_s, 1.0))
            elif self._ready:
                with self._lock:
                    self._texts.clear()
                    self._send_text_locked(SEVERITY_NOTICE, "seaservo stopped: vehicle is yours")
        finally:
            self._active = False
            self.endpoint.close()

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _send_text_locked(self, severity: int, text: str) -> None:
        self._mav.send(
            self.mavlink.MAVLink_statustext_message(severity, text.encode("ascii")[:_TEXT_LEN])
        )
        self.counters["statustexts"] += 1

    def _periodic_locked(self, t: float) -> None:
        tel = self.telemetry
        if t >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = t + self._hb_period
        if self._texts and t >= self._next_text:
            self._send_text_locked(*self._texts.popleft())
            self._next_text = t + self.cfg.statustext_interval_s
        if (
            tel.last_heartbeat is not None
            and not tel.lost
            and t - tel.last_heartbeat >= self.cfg.vehicle_timeout_s
        ):
            tel.lost = True
            self._needs_handshake = True
            self.counters["vehicle_lost"] += 1
            self._command = (0.0, 0.0, 0.0)
            if self._active:
                self._send_command_locked(t)  # the uplink may still work
            self._texts.append((SEVERITY_WARNING, "seaservo: vehicle link lost, neutral"))
            log.error("mavlink: vehicle lost (no HEARTBEAT for %.1f s)", t - tel.last_heartbeat)
        if not self._active:
            return
        if (
            self._command != (0.0, 0.0, 0.0)
            and self._command_time is not None
            and t - self._command_time >= self.cfg.command_timeout_s
        ):
            self.counters["stale_neutral"] += 1
            log.warning("mavlink: no new command for %.2f s -> neutral", t - self._command_time)
            self._command = (0.0, 0.0, 0.0)
            self._send_command_locked(t)
        elif t - self._last_sent >= self.cfg.setpoint_refresh_s:
            self._send_command_locked(t)
        if self._keepalive_period < math.inf and t >= self._next_keepalive:  # GCS in GUIDED
            self._send_manual(0, MANUAL_Z_NEUTRAL, 0)
            self._next_keepalive = t + self._keepalive_period

    def _send_command(self, t: float) -> None:
        with self._lock:
            self._send_command_locked(t)

    def _build_prebuilt(self) -> Any:
        m = self.mavlink
        return m.MAVLink_set_position_target_local_ned_message(
            0, self._target_sysid, 1, m.MAV_FRAME_BODY_NED, GUIDED_VELOCITY_TYPE_MASK,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        )  # fmt: skip

    def _send_command_locked(self, t: float) -> None:
        """Send the current command as the mode's message (lock held)."""
        u, w, r = self._command
        if self._guided:
            body = paper_to_body(u, w, r)
            msg = self._prebuilt_msg
            msg.time_boot_ms = int((t - self._boot) * 1000.0) & 0xFFFFFFFF
            msg.target_system = self._target_sysid
            msg.vx, msg.vy, msg.vz, msg.yaw_rate = body.vx, body.vy, body.vz, body.yaw_rate
            self._mav.send(msg)
        else:
            mc = paper_to_manual_control(u, w, r, self._gains)
            self._send_manual(mc.x, mc.z, mc.r)
        self._last_sent = t
        self.counters["commands_sent"] += 1

    def _send_manual(self, x: int, z: int, r: int) -> None:
        self._mav.send(
            self.mavlink.MAVLink_manual_control_message(self._target_sysid, x, 0, z, r, 0)
        )

    def _send_neutral_now(self) -> None:
        """Send neutral at once: a zero set-point in GUIDED (and, as a GCS with the
        keep-alive, neutral sticks), neutral MANUAL_CONTROL in MANUAL."""
        with self._lock:
            if self._guided:
                saved = self._command
                self._command = (0.0, 0.0, 0.0)
                self._send_command_locked(self.clock())
                self._command = saved
                if self._keepalive_period < math.inf:
                    self._send_manual(0, MANUAL_Z_NEUTRAL, 0)
            else:
                self._send_manual(0, MANUAL_Z_NEUTRAL, 0)

    def _send_heartbeat(self) -> None:
        m = self.mavlink
        self._mav.send(
            m.MAVLink_heartbeat_message(
                self._hb_type, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3
            )
        )

    def _from_vehicle(self, msg: Any) -> bool:
        src = msg.get_srcSystem()
        if self._target_sysid and src != self._target_sysid:
            return False
        return bool(msg.get_srcComponent() == 1)

    def _handle(self, msg: Any, t: float) -> None:
        m = self.mavlink
        mtype = msg.get_type()
        tel = self.telemetry
        if self._from_vehicle(msg):
            self._seen[msg.get_msgId()] = t
        if mtype == "HEARTBEAT":
            if msg.autopilot == m.MAV_AUTOPILOT_INVALID or msg.get_srcComponent() != 1:
                return  # a GCS, a companion computer or a camera: not the autopilot
            src = msg.get_srcSystem()
            if self._target_sysid == 0:
                self._target_sysid = src
                self._prebuilt_msg.target_system = src
            if src != self._target_sysid:
                self.counters["foreign_ignored"] += 1
                return
            if msg.type != m.MAV_TYPE_SUBMARINE and tel.sysid is None:
                log.warning("mavlink: autopilot %d is MAV_TYPE %d, not a submarine", src, msg.type)
            tel.sysid = src
            tel.armed = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.mode = int(msg.custom_mode)
            tel.system_status = int(msg.system_status)
            if tel.lost:
                log.info("mavlink: vehicle heard again after loss")
                self._texts.append((SEVERITY_INFO, "seaservo: vehicle link restored"))
            tel.last_heartbeat = t
            tel.lost = False
            self._check_control_locked()
            return
        if not self._from_vehicle(msg):
            if mtype in ("ATTITUDE", "COMMAND_ACK", "VFR_HUD", "SYS_STATUS"):
                self.counters["foreign_ignored"] += 1
            return
        if mtype == "COMMAND_ACK":
            # ArduPilot addresses an ACK to the command's sender: with a pilot's GCS on
            # the same channel, an ACK for another (system, component) is not ours
            ours = (msg.target_system, msg.target_component) == (self.sysid, self.compid)
            if ours:
                self._acks.append((int(msg.command), int(msg.result)))
            else:
                self.counters["acks_not_ours"] += 1
        elif mtype == "ATTITUDE":
            if _finite(msg.roll, msg.pitch, msg.yaw, msg.yawspeed):
                tel.roll, tel.pitch, tel.yaw = msg.roll, msg.pitch, msg.yaw
                tel.yaw_rate = msg.yawspeed
                tel.last_attitude = t
        elif mtype == "VFR_HUD":
            if _finite(msg.alt):
                tel.depth_m = -float(msg.alt)
                self._have_vfr_depth = True
        elif mtype == "SCALED_PRESSURE2":
            if _finite(msg.press_abs) and msg.press_abs > 0:
                pa = float(msg.press_abs) * 100.0
                depth = (pa - self.cfg.surface_pressure_pa) / (self.cfg.fluid_density * _GRAVITY)
                tel.depth_pressure_m = depth
                if not self._have_vfr_depth:
                    tel.depth_m = depth
        elif mtype == "SYS_STATUS":
            tel.battery_v = msg.voltage_battery / 1000.0 if msg.voltage_battery != 0xFFFF else None
            tel.battery_pct = int(msg.battery_remaining) if msg.battery_remaining >= 0 else None
        elif mtype == "STATUSTEXT":
            text = (
                msg.text
                if isinstance(msg.text, str)
                else bytes(msg.text).decode("ascii", "replace")
            )
            tel.status_texts.append(text.rstrip("\x00"))
            log.info("mavlink: vehicle says %r", text)

    def _check_control_locked(self) -> None:
        """After a vehicle HEARTBEAT (lock held): notice that the vehicle left our control
        (disarmed, or in another mode than ours) while we drove it, and stop sending
        anything but our HEARTBEAT; notice it was handed (back) to us: armed in our mode."""
        tel = self.telemetry
        ours = tel.armed and tel.mode == self._expected_mode
        if self._active and not self._needs_handshake and not ours:
            if not tel.armed:
                why, short = "vehicle disarmed (by a pilot, its failsafe or a reboot)", "disarmed"
            else:
                why, short = f"vehicle switched to {tel.mode_name}", tel.mode_name
            last = self._last_text()
            self._taken_over = why + last
            self._active = False
            self._needs_handshake = True
            self._command = (0.0, 0.0, 0.0)
            self.counters["taken_over"] += 1
            self._texts.append((SEVERITY_NOTICE, f"seaservo disengaged ({short}): yours"))
            log.error("mavlink: %s: sending nothing but HEARTBEAT until handed back", why + last)
        elif self._taken_over and ours:
            log.warning("mavlink: vehicle armed in %s: handed to us", tel.mode_name)
            self._taken_over = ""

    def command_long(
        self,
        command: int,
        params: list[float],
        retries: int | None = None,
        timeout_s: float | None = None,
    ) -> int | None:
        """Send COMMAND_LONG ``command`` with ``params`` to the autopilot (``retries``
        re-sends, each waiting ``timeout_s``; the config's by default) and return the
        MAV_RESULT of its COMMAND_ACK addressed to us (our system and component), or None if
        none came. ACKs for another peer on the same channel (a pilot's GCS) never count."""
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        tries = 1 + (self.cfg.command_retries if retries is None else retries)
        wait = self.cfg.ack_timeout_s if timeout_s is None else timeout_s
        for attempt in range(tries):
            with self._lock:
                self._acks.clear()
                self._mav.send(
                    self.mavlink.MAVLink_command_long_message(
                        self._target_sysid, 1, command, attempt, *p
                    )
                )
            deadline = self.clock() + wait
            while self.clock() < deadline:
                self._wait_poll(0.01)
                for cmd, result in list(self._acks):
                    if cmd == command:
                        return result
        return None

    def _wait_for(self, cond: Callable[[], bool], what: str) -> None:
        """Poll until ``cond()`` holds; raise HandshakeError after ``arm_wait_s``. Asks for
        an immediate HEARTBEAT (MAV_CMD_REQUEST_MESSAGE) rather than waiting for the 1 Hz one."""
        m = self.mavlink
        with self._lock:
            self._mav.send(
                m.MAVLink_command_long_message(
                    self._target_sysid, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                    float(m.MAVLINK_MSG_ID_HEARTBEAT), 0, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
        deadline = self.clock() + self.cfg.arm_wait_s
        while not cond():
            if self.clock() >= deadline:
                raise HandshakeError(
                    f"no {what} within {self.cfg.arm_wait_s:g} s{self._last_text()}"
                )
            self._wait_poll(0.01)

    def _last_text(self) -> str:
        texts = self.telemetry.status_texts
        return f"; vehicle said: {texts[-1]!r}" if texts else ""

    def _result_name(self, result: int) -> str:
        entry = self.mavlink.enums["MAV_RESULT"].get(result)
        return entry.name if entry is not None else str(result)


class MavlinkVehicleLink:
    """:class:`VehicleLink` over :class:`services.actuator.mavlink_link.MavlinkLink`."""

    def __init__(self, cfg: Config) -> None:
        self.link = MavlinkLink(cfg.mavlink, cfg.limits)
        self.mode = "guided" if cfg.mavlink.command_mode == "guided_velocity" else "manual"

    def start(self) -> None:
        """Handshake: wait for the vehicle, set up telemetry, engage (``engage = "auto"``:
        set the mode and arm; "pilot": only if the pilot armed it); raises HandshakeError."""
        self.link.handshake()

    def reconnect(self) -> None:
        """Handshake again after a vehicle loss or a hand-back (raises HandshakeError)."""
        self.link.handshake()

    def interrupt(self) -> None:
        """End a handshake in progress at once (HandshakeInterruptedError)."""
        self.link.interrupt()

    def send_velocity(self, u: float, w: float, r: float) -> tuple[float, float, float]:
        """Send one velocity set-point; return what left after clamping."""
        return self.link.send_velocity(u, w, r)

    def send_neutral(self) -> None:
        """Send zero velocity."""
        self.link.send_neutral()

    def poll(self) -> None:
        """Read telemetry, send the heartbeat when due; never blocks."""
        self.link.poll(timeout_s=0.0)

    def close(self) -> None:
        """Disarm (if configured) and close the socket."""
        self.link.close()

    def status(self) -> LinkStatus | None:
        """Return the vehicle's status from its telemetry (None before its first HEARTBEAT)."""
        tel = self.link.telemetry
        if tel.last_heartbeat is None:
            return None
        attitude = None
        if tel.roll is not None and tel.pitch is not None and tel.yaw is not None:
            attitude = (float(tel.roll), float(tel.pitch), float(tel.yaw))
        return LinkStatus(
            armed=bool(tel.armed),
            mode=tel.mode_name,
            attitude=attitude,
            depth=None if tel.depth_m is None else float(tel.depth_m),
            battery_v=-1.0 if tel.battery_v is None else float(tel.battery_v),
            link_ok=not self.link.vehicle_lost,
            heartbeat_age_s=max(0.0, time.monotonic() - tel.last_heartbeat),
            taken_over=self.link.taken_over,
            engaged=self.link.active,
        )

    def notify(self, text: str, severity: int) -> None:
        """Queue STATUSTEXT ``text`` for the pilot's GCS (rate-limited by the link)."""
        self.link.notify(text, severity)

    def send_named_values(self, values: Mapping[str, float]) -> None:
        """Send NAMED_VALUE_FLOAT figures for the pilot's GCS."""
        self.link.send_named_values(values)

    def counters(self) -> dict[str, int]:
        """Return the MAVLink link's counts (foreign traffic ignored, commands sent, ...)
        and its endpoint's: ``bad_data`` (malformed packets dropped), ``bad_signature``."""
        ep = self.link.endpoint
        return {
            **self.link.counters,
            "bad_data": ep.bad_data,
            "bad_signature": ep.rejected_signature,
        }


def open_link(cfg: Config) -> VehicleLink:
    """Return the link named by ``cfg.actuator.link`` ("mavlink" or "log"), not started."""
    if cfg.actuator.link == "log":
        return LoggingLink(cfg.limits)
    return MavlinkVehicleLink(cfg)
