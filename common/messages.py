"""The messages the services exchange over Zenoh, and their one wire format.

Owns: one msgspec Struct per message type (msgpack on the wire), the checks a payload must
pass beyond its types (finite floats, vector lengths, obvious ranges, a size limit per
type, the schema version), and :func:`encode` / :func:`decode`, which turn every failure
into one :class:`DecodeError` with a short ``kind`` so that services can count rejected
payloads per kind. Field-by-field units and the key each message travels on:
docs/messages.md.

Every message carries a header: ``msg`` (the type tag, set by msgspec), ``schema`` (the
version of that type's layout), ``stamp`` (the sender's ``time.monotonic()`` in s when it
built the message) and ``k`` (the control step it refers to). States are
``[chi, y, z, psi]`` in the target frame G (m, m, m, rad), inputs ``[u, w, r]``
(m/s, m/s, rad/s).

The same checks run when a message is built in Python (``__post_init__``), so a service
cannot even construct a message that its peers would reject.

Nothing here does I/O.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import Any, ClassVar, Final, Literal, TypeVar

import msgspec

__all__ = [
    "CAMERA_UNAVAILABLE",
    "MESSAGE_TYPES",
    "Command",
    "Commands",
    "DecodeError",
    "Estimate",
    "Frame",
    "Health",
    "Message",
    "Plan",
    "PowerCommand",
    "Truth",
    "VehicleStatus",
    "decode",
    "encode",
    "max_size",
]

KB = 1024
MB = 1024 * KB

#: The kinds a :class:`DecodeError` can have.
DECODE_ERROR_KINDS: tuple[str, ...] = (
    "size",  # payload longer than the type's limit (checked before parsing)
    "truncated",  # msgpack ended early
    "malformed",  # not msgpack at all, or trailing bytes
    "message",  # not a map with this type's ``msg`` tag (e.g. a Plan sent on an Estimate key)
    "schema",  # ``schema`` missing or not this type's version
    "type",  # a field of the wrong type
    "field",  # a required field missing, or an unknown field
    "nonfinite",  # NaN or infinity in a float field
    "shape",  # a vector of the wrong length / an inconsistent size
    "range",  # a value outside its obvious range
)

_CHECK_KINDS = ("nonfinite", "shape", "range")

#: Plausibility bounds of the checks below (not control limits: the actuator checks
#: controls against the configured input box itself).
MAX_ABS_POSITION_M = 1000.0
MAX_ABS_SPEED = 10.0  # m/s or rad/s
MAX_STEPS = 1000  # longest plan, in steps
MAX_TEXT = 256  # characters of a short text field (mode, reason, service, ...)
MAX_ITEMS = 256  # entries of a counters dict or an alarms list
MAX_BATCH = 64  # commands in one Commands message


class DecodeError(ValueError):
    """A payload that was rejected; ``kind`` is one of :data:`DECODE_ERROR_KINDS`."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def _fail(kind: str, text: str) -> None:
    """Raise the ValueError that msgspec turns into a ValidationError ``"<kind>: text"``."""
    raise ValueError(f"{kind}: {text}")


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            _fail("nonfinite", f"{name} = {v}")


def _vector(name: str, vec: Sequence[float], sizes: Iterable[int]) -> None:
    allowed = tuple(sizes)
    if len(vec) not in allowed:
        _fail("shape", f"{name} has {len(vec)} entries, expected {' or '.join(map(str, allowed))}")
    _finite(name, *vec)


def _state(name: str, x: Sequence[float]) -> None:
    """Check a state [chi, y, z, psi] in G: 4 finite entries, |psi| <= pi, plausible position."""
    _vector(name, x, (4,))
    if any(abs(v) > MAX_ABS_POSITION_M for v in x[:3]):
        _fail("range", f"{name} position beyond {MAX_ABS_POSITION_M} m")
    if abs(x[3]) > math.pi:
        _fail("range", f"{name} psi = {x[3]} outside [-pi, pi]")


def _speeds(name: str, v: Sequence[float]) -> None:
    """Check an input [u, w, r]: 3 finite entries, none beyond MAX_ABS_SPEED."""
    _vector(name, v, (3,))
    if any(abs(c) > MAX_ABS_SPEED for c in v):
        _fail("range", f"{name} = {list(v)} beyond {MAX_ABS_SPEED}")


def _nonneg(name: str, value: float) -> None:
    _finite(name, value)
    if value < 0:
        _fail("range", f"{name} = {value} < 0")


def _text(name: str, value: str, *, empty: bool = True) -> None:
    if len(value) > MAX_TEXT:
        _fail("range", f"{name} longer than {MAX_TEXT} characters")
    if not empty and not value:
        _fail("range", f"{name} is empty")


class Message(msgspec.Struct, tag_field="msg", forbid_unknown_fields=True, kw_only=True):
    """Header of every message: type tag ``msg``, ``schema`` version, ``stamp`` (s), ``k``.

    ``stamp`` is the sender's monotonic clock (s) when it built the message; ``k`` is the
    control step the message refers to (see each type).
    """

    MAX_SIZE: ClassVar[int] = 64 * KB

    schema: int = 1
    stamp: float
    k: int

    def _check_header(self) -> None:
        _finite("stamp", self.stamp)
        if self.k < -1:
            _fail("range", f"k = {self.k} < -1")


class Frame(Message, tag="frame", kw_only=True):
    """A camera frame (simplant or a real camera -> vision).

    ``k`` is the control step during which it was exposed, ``camera_stamp`` the exposure
    time (sender's monotonic s), ``wake_id`` the camera request it answers (0 = none).
    ``encoding``: "gray8" (1 byte/pixel), "bgr8" (3 bytes/pixel, row-major), or a
    compressed "jpeg" / "png" image of ``width`` x ``height``.
    """

    MAX_SIZE: ClassVar[int] = 2 * MB

    seq: int
    camera_stamp: float
    wake_id: int = 0
    width: int
    height: int
    encoding: Literal["gray8", "bgr8", "jpeg", "png"]
    data: bytes

    def __post_init__(self) -> None:
        self._check_header()
        _finite("camera_stamp", self.camera_stamp)
        if not (1 <= self.width <= 8192 and 1 <= self.height <= 8192):
            _fail("range", f"image size {self.width}x{self.height}")
        channels = {"gray8": 1, "bgr8": 3}.get(self.encoding)
        if channels is not None and len(self.data) != self.width * self.height * channels:
            _fail(
                "shape",
                f"{self.encoding} {self.width}x{self.height} needs "
                f"{self.width * self.height * channels} bytes, got {len(self.data)}",
            )
        if channels is None and not self.data:
            _fail("shape", f"empty {self.encoding} image")


#: ``Estimate.reason`` when the frame source cannot give a frame now (a camera stream that
#: is lost and reconnecting, a device that failed): no other estimate comes for that wake.
CAMERA_UNAVAILABLE: Final = "camera_unavailable"


class Estimate(Message, tag="estimate", kw_only=True):
    """A pose estimate (vision -> planner), or "no estimate" with its reason.

    ``k`` is the step of the frame it was measured from (``frame_stamp`` its exposure
    time), ``wake_id`` the power command that asked for it. When ``ok``: ``state`` is
    [chi, y, z, psi] in G (m, m, m, rad), ``covariance`` its covariance, either the 4
    variances or the full 4x4 matrix row-major (m^2, rad^2), ``reproj_px`` the RMS
    reprojection error (px), ``n_corners`` the corners used, ``range_m`` the distance to
    the target (m). When not ``ok``: ``reason`` says why; ``state`` may be empty.
    ``timing_ms`` says where vision's time for it went (ms, each >= 0; empty when not
    measured): ``power_rx`` the wake command's trip from its stamp to vision, ``frame_wait``
    waiting for a frame, ``decode`` decoding the stream, ``detect`` the marker detection
    and corner refinement, ``pose`` the pose fit and its covariance.
    """

    ok: bool
    wake_id: int = 0
    frame_stamp: float
    state: list[float] = []
    covariance: list[float] = []
    reproj_px: float = 0.0
    n_corners: int = 0
    range_m: float = 0.0
    reason: str = ""
    timing_ms: dict[str, float] = {}

    def __post_init__(self) -> None:
        self._check_header()
        _finite("frame_stamp", self.frame_stamp)
        _nonneg("reproj_px", self.reproj_px)
        _nonneg("range_m", self.range_m)
        _nonneg("n_corners", self.n_corners)
        _text("reason", self.reason)
        if len(self.timing_ms) > MAX_ITEMS:
            _fail("shape", f"more than {MAX_ITEMS} timing_ms entries")
        for name, ms in self.timing_ms.items():
            _text("timing_ms name", name, empty=False)
            _nonneg(f"timing_ms[{name}]", ms)
        if self.ok:
            _state("state", self.state)
            _vector("covariance", self.covariance, (4, 16))
            diag = self.covariance if len(self.covariance) == 4 else self.covariance[::5]
            if any(v < 0 for v in diag):
                _fail("range", "covariance has a negative variance")
        else:
            if not self.reason:
                _fail("range", "an estimate that is not ok needs a reason")
            if self.state:
                _state("state", self.state)
            _vector("covariance", self.covariance, (0, 4, 16))


class Plan(Message, tag="plan", kw_only=True):
    """A plan (planner -> actuator): the controls to apply from step ``k_start`` on.

    ``controls[j]`` = [u, w, r] (m/s, m/s, rad/s) applies during step ``k_start + j``, for
    ``dt`` s each. ``d_i`` is the number of steps until the planner's next trigger
    (1 <= d_i <= len(controls)). ``states[j]`` is the predicted state [chi, y, z, psi] in G
    at step ``k_start + j`` (len(controls) + 1 entries, or none). ``k`` is the step of the
    measurement it was computed from, ``plan_id`` counts the planner's plans, ``solve_ms``
    the solver time (ms), ``status`` how it was made, ``J`` its optimal cost.
    ``t_start`` is the time (the sender's monotonic s, the clock of ``stamp``) at which step
    ``k_start`` starts on the planner's step clock, or -1 when the sender does not say (a
    tool, a test): the actuator checks that its own step ``k_start`` starts then too.
    ``certificate``: the condition that certified the trigger ("decrease", "ultimate",
    "partial", "none"; "" when unknown), ``certificate_fraction`` I(d_i) / L_Q(d_i) (the
    share of the nominal decrease the disturbance may take; -1 when undefined),
    ``certificate_promise`` the fraction of its own gains the planner's next observer
    update is held to so that the trigger is certified (1: not held; docs/math.md 8.4),
    ``current`` the planner's estimate of the current's velocity in G (m/s, 3 entries, or
    none).
    """

    plan_id: int
    k_start: int
    dt: float
    controls: list[list[float]]
    states: list[list[float]] = []
    d_i: int
    solve_ms: float
    status: Literal["optimal", "suboptimal", "fallback", "hold"]
    J: float
    t_start: float = -1.0
    certificate: Literal["", "decrease", "ultimate", "partial", "none"] = ""
    certificate_fraction: float = -1.0
    certificate_promise: float = 1.0
    current: list[float] = []

    def __post_init__(self) -> None:
        self._check_header()
        _finite("dt", self.dt)
        _finite("certificate_fraction", self.certificate_fraction)
        _finite("certificate_promise", self.certificate_promise)
        if not 0.0 <= self.certificate_promise <= 1.0:
            _fail("range", f"certificate_promise = {self.certificate_promise}, not in [0, 1]")
        if self.current:
            _speeds("current", self.current)
        if not 0.0 < self.dt <= 10.0:
            _fail("range", f"dt = {self.dt} outside (0, 10] s")
        if not 1 <= len(self.controls) <= MAX_STEPS:
            _fail("shape", f"{len(self.controls)} controls, expected 1..{MAX_STEPS}")
        if self.states and len(self.states) != len(self.controls) + 1:
            _fail("shape", f"{len(self.states)} states for {len(self.controls)} controls")
        # Checked as flat lists first (fast path); the per-row checks name the culprit.
        flat_v = [c for v in self.controls if len(v) == 3 for c in v]
        flat_x = [c for x in self.states if len(x) == 4 for c in x]
        fast_ok = (
            len(flat_v) == 3 * len(self.controls)
            and len(flat_x) == 4 * len(self.states)
            and all(map(math.isfinite, flat_v))
            and all(map(math.isfinite, flat_x))
            and max(map(abs, flat_v)) <= MAX_ABS_SPEED
            and (not flat_x or max(map(abs, flat_x[3::4])) <= math.pi)
            and all(abs(c) <= MAX_ABS_POSITION_M for c in flat_x)
        )
        if not fast_ok:
            for j, v in enumerate(self.controls):
                _speeds(f"controls[{j}]", v)
            for j, x in enumerate(self.states):
                _state(f"states[{j}]", x)
        if not 1 <= self.d_i <= len(self.controls):
            _fail("range", f"d_i = {self.d_i} outside 1..{len(self.controls)}")
        if self.k_start < 0 or self.plan_id < 0:
            _fail("range", "k_start and plan_id must be >= 0")
        _nonneg("solve_ms", self.solve_ms)
        _nonneg("J", self.J)
        _finite("t_start", self.t_start)
        if self.t_start < 0 and self.t_start != -1.0:
            _fail("range", f"t_start = {self.t_start} (>= 0, or -1 for not stated)")

    def within_box(self, u_bar: float, w_bar: float, r_bar: float) -> bool:
        """Return True when every control lies in the input box (9) |u|<=u_bar, ... ."""
        return all(
            abs(u) <= u_bar and abs(w) <= w_bar and abs(r) <= r_bar for u, w, r in self.controls
        )


class PowerCommand(Message, tag="power", kw_only=True):
    """Wake or put to sleep a service (planner -> vision; vision -> camera source).

    ``target`` is the service (or "camera") meant, ``wake_id`` numbers the wake-ups of one
    sender (> 0 when ``state`` is "awake"), ``until_k`` the step after which the target may
    go back to sleep by itself (-1: until told otherwise). ``k`` is the sender's step.
    """

    target: str
    state: Literal["awake", "asleep"]
    wake_id: int
    until_k: int = -1
    #: the waker's prediction of the state at the wake [chi, y, z, psi] (G, m, rad), or
    #: empty: guides vision's region of interest and its choice of the planar solution
    predicted: list[float] = []

    def __post_init__(self) -> None:
        self._check_header()
        _text("target", self.target, empty=False)
        if self.predicted:
            _state("predicted", self.predicted)
        if self.wake_id < 0 or (self.state == "awake" and self.wake_id == 0):
            _fail("range", f"wake_id = {self.wake_id} (must be > 0 to wake)")
        if self.until_k < -1:
            _fail("range", f"until_k = {self.until_k} < -1")


class VehicleStatus(Message, tag="status", kw_only=True):
    """The vehicle as the actuator sees it over MAVLink (actuator -> planner, telemetry).

    ``attitude`` = [roll, pitch, yaw] (rad, NED body), ``depth`` (m, positive down),
    ``battery_v`` (V, -1 unknown), ``link_ok`` whether the autopilot's heartbeat is fresh,
    ``heartbeat_age_s`` the age of its last heartbeat (s), ``engaged`` whether the actuator's
    commands reach the vehicle now (with a pilot: it is armed in our mode; the planner holds
    its triggers while not). Schema 2: ``engaged`` is new and required, so that a version-1
    peer's status (which cannot say) is refused by kind "schema", not read as "not engaged".
    """

    schema: int = 2
    armed: bool
    mode: str
    attitude: list[float]
    depth: float
    battery_v: float = -1.0
    link_ok: bool
    heartbeat_age_s: float = 0.0
    engaged: bool

    def __post_init__(self) -> None:
        self._check_header()
        _text("mode", self.mode)
        _vector("attitude", self.attitude, (3,))
        if any(abs(a) > 2 * math.pi for a in self.attitude):
            _fail("range", "attitude beyond 2 pi")
        _finite("depth", self.depth)
        _finite("battery_v", self.battery_v)
        if self.battery_v < 0 and self.battery_v != -1.0:
            _fail("range", f"battery_v = {self.battery_v}")
        _nonneg("heartbeat_age_s", self.heartbeat_age_s)


class Health(Message, tag="health", kw_only=True):
    """A service's health (every service -> launcher, telemetry), about once a second.

    ``state`` e.g. "starting", "ok", "asleep", "degraded", "failed"; ``counters`` named
    counts (e.g. "rejected.truncated", "frames"); ``alarms`` the active alarms.
    """

    service: str
    state: str
    counters: dict[str, int] = {}
    alarms: list[str] = []

    def __post_init__(self) -> None:
        self._check_header()
        _text("service", self.service, empty=False)
        _text("state", self.state, empty=False)
        if len(self.counters) > MAX_ITEMS or len(self.alarms) > MAX_ITEMS:
            _fail("shape", f"more than {MAX_ITEMS} counters or alarms")
        for name in self.counters:
            _text("counter name", name, empty=False)
        for alarm in self.alarms:
            _text("alarm", alarm, empty=False)


class Command(Message, tag="command", kw_only=True):
    """What the actuator actually sent to the vehicle during step ``k`` (an entry of
    :class:`Commands`; ``stamp`` is when it was sent).

    [u, w, r] in m/s, m/s, rad/s (body frame), ``mode`` the MAVLink way it was sent
    ("guided" velocity set-point or "manual" control), ``neutral`` True for a stop
    command, ``plan_id`` the plan it came from (-1 for none), ``reason`` e.g. "plan",
    "underrun", "planner_lost", "link_lost", "start", "stop".
    """

    u: float
    w: float
    r: float
    mode: Literal["guided", "manual"]
    neutral: bool
    plan_id: int = -1
    reason: str = "plan"

    def __post_init__(self) -> None:
        self._check_header()
        _speeds("command", (self.u, self.w, self.r))
        _text("reason", self.reason, empty=False)
        if self.neutral and (self.u, self.w, self.r) != (0.0, 0.0, 0.0):
            _fail("range", "a neutral command must be zero")


class Commands(Message, tag="commands", kw_only=True):
    """What the actuator sent to the vehicle over its last steps (actuator -> telemetry, and
    a planner that starts while a mission flies): ``commands``, oldest first, each with its
    own step and the time it was sent.

    One message carries up to ``actuator.command_batch`` of them: it leaves when it holds
    that many, at once with a neutral command (a start, a stop, a loss, a plan run out),
    and on stop. The header's ``stamp`` is when it left (the sender's monotonic s), ``k``
    the step of its last command. The steps never decrease (a neutral command may repeat a
    step that was already commanded).
    """

    commands: list[Command]

    def __post_init__(self) -> None:
        self._check_header()
        if not 1 <= len(self.commands) <= MAX_BATCH:
            _fail("shape", f"{len(self.commands)} commands, expected 1 to {MAX_BATCH}")
        ks = [c.k for c in self.commands]
        if any(b < a for a, b in itertools.pairwise(ks)):
            _fail("range", f"command steps {ks} decrease")
        if ks[-1] != self.k:
            _fail("range", f"k = {self.k} is not the last command's step {ks[-1]}")


class Truth(Message, tag="truth", kw_only=True):
    """Simulated ground truth (simplant -> tests, telemetry only, never control).

    ``state`` [chi, y, z, psi] in G (m, m, m, rad) at the start of step ``k``, ``sway``
    the sway speed v (m/s), ``current`` the current's velocity in G (m/s, 3 entries).
    """

    state: list[float]
    sway: float = 0.0
    current: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])

    def __post_init__(self) -> None:
        self._check_header()
        _state("state", self.state)
        _finite("sway", self.sway)
        _speeds("current", self.current)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Frame,
    Estimate,
    Plan,
    PowerCommand,
    VehicleStatus,
    Health,
    Command,
    Commands,
    Truth,
)

M = TypeVar("M", bound=Message)


class _Header(msgspec.Struct):
    """Only the header fields; everything else in the payload is skipped."""

    msg: Any = None
    schema: Any = None


class _Codec:
    """The per-type decoder and the tag / schema / size it expects."""

    def __init__(self, cls: type[Message]) -> None:
        info = msgspec.inspect.type_info(cls)
        assert isinstance(info, msgspec.inspect.StructType)
        self.tag = info.tag
        self.schema = next(f.default for f in info.fields if f.name == "schema")
        self.max_size = cls.MAX_SIZE
        self.decoder: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(cls)


_ENCODER = msgspec.msgpack.Encoder()
_HEADER = msgspec.msgpack.Decoder(_Header)
_CODECS: dict[type[Message], _Codec] = {}


def _codec(cls: type[Message]) -> _Codec:
    codec = _CODECS.get(cls)
    if codec is None:
        codec = _CODECS[cls] = _Codec(cls)
    return codec


def max_size(cls: type[Message]) -> int:
    """Return the largest payload (bytes) accepted for messages of type ``cls``."""
    return cls.MAX_SIZE


def encode(msg: Message) -> bytes:
    """Return the msgpack payload of ``msg`` (raises DecodeError "size" if it is too long)."""
    data = _ENCODER.encode(msg)
    if len(data) > type(msg).MAX_SIZE:
        raise DecodeError("size", f"{type(msg).__name__} of {len(data)} B")
    return data


def _kind_of_validation(text: str) -> str:
    """Map a msgspec ValidationError message to a DecodeError kind."""
    for kind in _CHECK_KINDS:
        if text.startswith(f"{kind}: "):
            return kind
    if "missing required field" in text or "unknown field" in text:
        return "field"
    if text.startswith("Invalid enum value") or text.startswith("Expected `int` >="):
        return "range"
    return "type"


def decode(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Return the message of type ``cls`` in ``data``; raise DecodeError on any failure.

    The checks, in order: size limit, msgpack well-formed, ``msg`` tag of ``cls``,
    ``schema`` equal to ``cls``'s version, field types, then finiteness / shapes / ranges.
    No other exception escapes.
    """
    codec = _codec(cls)
    if len(data) > codec.max_size:
        raise DecodeError("size", f"{len(data)} B > {codec.max_size} B for {cls.__name__}")
    try:
        header = _HEADER.decode(data)
    except msgspec.ValidationError as exc:  # not a map at all
        raise DecodeError("message", f"not a {cls.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        text = str(exc)
        kind = "truncated" if "truncated" in text else "malformed"
        raise DecodeError(kind, text) from None
    except Exception as exc:  # pragma: no cover - msgspec raises only the two above
        raise DecodeError("malformed", repr(exc)) from None
    if header.msg != codec.tag:
        raise DecodeError("message", f"msg tag {header.msg!r}, expected {codec.tag!r}")
    if type(header.schema) is not int or header.schema != codec.schema:
        raise DecodeError(
            "schema", f"{cls.__name__} schema {header.schema!r}, expected {codec.schema}"
        )
    try:
        msg: M = codec.decoder.decode(data)
    except msgspec.ValidationError as exc:
        text = str(exc)
        raise DecodeError(_kind_of_validation(text), text) from None
    except msgspec.DecodeError as exc:
        text = str(exc)
        raise DecodeError("truncated" if "truncated" in text else "malformed", text) from None
    except Exception as exc:  # e.g. RecursionError on absurd nesting
        raise DecodeError("malformed", repr(exc)) from None
    return msg
