"""The one typed configuration of seaservo.

Owns: the msgspec Structs of every config section, loading a TOML file merged over the
packaged defaults (``common/default.toml``, the single source of every default value), and
the checks that refuse a broken or unsafe config at load time with a message that names
the key or the violated constraint.

Nothing here does I/O at import time; ``load_config`` is called once per process and the
resulting :class:`Config` is passed in to whatever needs it.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args

import msgspec

from common.constraints import state_constraint_values

__all__ = [
    "COMPANION_COMPID",
    "GCS_COMPID",
    "Actuator",
    "BusPorts",
    "BusRouter",
    "BusSection",
    "Camera",
    "Config",
    "ConfigError",
    "Cost",
    "Deploy",
    "DeployRestart",
    "DeployRoles",
    "Disturbance",
    "Limits",
    "Mavlink",
    "Mpc",
    "PlannerSection",
    "Recorder",
    "Scenario",
    "Services",
    "Stream",
    "Target",
    "Trigger",
    "Vehicle",
    "Vision",
    "Water",
    "default_config",
    "load_config",
    "read_table",
]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key or constraint."""


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Base of every section: unknown keys are refused."""


class Scenario(_Section):
    """The mission: initial and desired state in G (m, m, m, rad), sampling period (s),
    and ``t0``, the monotonic time (s) at which step 0 starts, the one mission clock of
    every process on a host (docs/messages.md "Mission clock"; < 0: not agreed, each
    service takes its own, see there)."""

    x_in: list[float]
    x_d: list[float]
    dt: float
    duration_s: float
    seed: int
    tolerance_m: float
    t0: float


class Limits(_Section):
    """Input box (9): |u| <= u_bar (m/s), |w| <= w_bar (m/s), |r| <= r_bar (rad/s)."""

    u_bar: float
    w_bar: float
    r_bar: float


class Cost(_Section):
    """Diagonals of Q (4), R (3) and P (4) of the costs F and E (eq. 10a)."""

    Q: list[float]
    R: list[float]
    P: list[float]


class Camera(_Section):
    """The camera: angles of view a (horizontal), b (vertical) in degrees as constraints
    (8a)-(8b) use them, image size, mounting, and ``calibration_file``: OpenCV's camera
    calibration (``camera_matrix``, ``distortion_coefficients``, as ``seaservo calibrate``
    and OpenCV's calibration tools write it); "" = the ideal pinhole of a and b."""

    a_deg: float
    b_deg: float
    width: int
    height: int
    mount_xyz_m: list[float]
    calibration_file: str


class Target(_Section):
    """Target half-sizes y_T, z_T (m), the largest recognisable range R_max (m) and the
    fiducial layout: one square marker of ``dictionary`` / ``marker_id`` whose black outer
    border spans [-y_T, y_T] x [-z_T, z_T] in the plane chi = 0, on a white plate that
    extends ``margin_modules`` marker modules beyond it; printed at ``print_dpi``."""

    y_T: float
    z_T: float
    R_max: float
    dictionary: Literal[
        "DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_6X6_50", "DICT_APRILTAG_36h11"
    ]
    marker_id: int
    margin_modules: float
    print_dpi: int


class Water(_Section):
    """The underwater look of the simulated camera (services/simplant/camera.py).

    Radiance of a target point at range d, channel c (fractions of full scale):
    ``(black + (white - black) * refl) * exp(-att_c d) + back_c (1 - exp(-att_c d))``,
    times an uneven light map, then blurred by ``blur_sigma_px + blur_sigma_per_m * d``
    (px), with marine snow and Gaussian sensor noise (8-bit levels) added.
    """

    attenuation_rgb_per_m: list[float]
    backscatter_rgb: list[float]
    white: float
    black: float
    blur_sigma_px: float
    blur_sigma_per_m: float
    noise_sigma: float
    light_falloff: float
    light_centre: list[float]
    snow_per_frame: int
    snow_radius_px: float
    snow_brightness: float


class Vision(_Section):
    """Frame source of the vision service (``source``: "sim", "device:N", "file:PATH",
    "rtsp://...", "rtp://HOST:PORT" or "sdp:PATH"), how a network stream is read
    (``stream_*`` and ``rtsp_transport``, common/video.py), the frames it shows the
    pilot (``wake_frames``), how long before the next wake's step it decodes a stream's
    kept packets (``predecode_lead_s``, s; 0 off), and the pose estimator settings
    (services/vision/estimator.py, docs/vision.md)."""

    source: str
    wake_frames: bool
    wake_frame_quality: int
    predecode_lead_s: float
    refine: Literal["edges", "subpix", "contour", "none"]
    pose: Literal["4dof", "6dof"]
    max_reproj_px: float
    max_range_m: float
    ambiguity_ratio: float
    edge_margin_px: float
    corner_sigma_px: float
    roi_margin: float
    roi_min_px: int

    def __post_init__(self) -> None:
        rtp = re.fullmatch(r"rtp://[^:/\s]+:(\d{1,5})/?", self.source)
        if not (
            self.source == "sim"
            or (self.source.startswith("device:") and len(self.source) > 7)
            or (self.source.startswith("file:") and len(self.source) > 5)
            or (self.source.startswith("sdp:") and len(self.source) > 4)
            or re.fullmatch(r"rtsps?://[^/\s]+(/\S*)?", self.source) is not None
            or (rtp is not None and 0 < int(rtp.group(1)) < 65536)
        ):
            raise ValueError(
                f"vision.source = {self.source!r}: use 'sim', 'device:N', 'file:PATH', "
                "'rtsp://HOST[:PORT]/PATH', 'rtp://HOST:PORT' or 'sdp:PATH'"
            )
        if not 1 <= self.wake_frame_quality <= 100:
            raise ValueError(
                f"vision.wake_frame_quality = {self.wake_frame_quality} outside 1..100"
            )


class Simplant(_Section):
    """The simulated world's process (services/simplant/service.py): ``substeps`` samples
    of the vehicle's applied velocity per control step, and ``camera_fps`` (Hz), the frame
    rate of the simulated camera. ``camera_output``: "stream", H.264 over RTP all the time
    as a BlueROV2's camera sends it (to the UDP destinations ``stream_rtp`` and / or the
    RTSP server ``stream_rtsp`` = "HOST:PORT/PATH"; encoder ``stream_preset`` /
    ``stream_crf``, a keyframe every ``stream_gop`` frames; services/simplant/stream.py),
    or "zenoh", raw frames on ``simplant/frame`` only while vision asks (unit tests), in
    the pixel format ``frame_encoding``: "gray8" (what the estimator uses) or "bgr8".
    ``pitch_per_surge`` (rad per m/s) and ``roll_per_yaw_rate`` (rad per rad/s): the
    attitude the vehicle takes when it moves, as the camera sees it (0: the paper's level
    vehicle). ``occlusions``: mission-time windows [t_start, t_end] (s after step 0) in
    which the target is hidden from the camera (frames show only water): fault injection
    for the lost-target tests. ``current_changes``: ``[t, mean]`` pairs, from mission time
    ``t`` (s after step 0) on, the current's mean speed is ``mean`` (m/s, at most
    ``disturbance.current_bar``) instead of ``disturbance.current_mean`` (the soak's
    current that changes)."""

    substeps: int
    camera_fps: float
    frame_encoding: Literal["gray8", "bgr8"]
    camera_output: Literal["stream", "zenoh"]
    stream_rtp: list[str]
    stream_rtsp: str
    stream_gop: int
    stream_crf: int
    stream_preset: Literal["ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow"]
    pitch_per_surge: float
    roll_per_yaw_rate: float
    occlusions: list[list[float]] = msgspec.field(default_factory=list)
    current_changes: list[list[float]] = msgspec.field(default_factory=list)

    def __post_init__(self) -> None:
        for entry in self.stream_rtp:
            host, sep, port = entry.rpartition(":")
            if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
                raise ValueError(f"simplant.stream_rtp entry {entry!r} must be HOST:PORT")
        if self.stream_rtsp:
            hostport = self.stream_rtsp.partition("/")[0]
            host, sep, port = hostport.rpartition(":")
            if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
                raise ValueError(
                    f"simplant.stream_rtsp = {self.stream_rtsp!r} must be HOST:PORT/PATH"
                )
        if self.camera_output == "stream" and not (self.stream_rtp or self.stream_rtsp):
            raise ValueError(
                "simplant.camera_output = 'stream' needs simplant.stream_rtp or stream_rtsp"
            )
        if not 1 <= self.stream_gop <= 600:
            raise ValueError(f"simplant.stream_gop = {self.stream_gop} outside 1..600 frames")
        if not 0 <= self.stream_crf <= 51:
            raise ValueError(f"simplant.stream_crf = {self.stream_crf} outside 0..51")
        for name in ("pitch_per_surge", "roll_per_yaw_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and abs(value) <= 5.0):
                raise ValueError(f"simplant.{name} = {value} outside [-5, 5]")
        if not 1 <= self.substeps <= 100:
            raise ValueError(f"simplant.substeps = {self.substeps} outside [1, 100]")
        if not (math.isfinite(self.camera_fps) and 0.5 <= self.camera_fps <= 120.0):
            raise ValueError(f"simplant.camera_fps = {self.camera_fps} outside [0.5, 120]")
        for w in self.occlusions:
            if len(w) != 2 or not all(math.isfinite(v) for v in w) or not w[0] < w[1]:
                raise ValueError(
                    f"simplant.occlusions: window {w} must be [t_start, t_end] with t_start < t_end"
                )
        for c in self.current_changes:
            if len(c) != 2 or not all(math.isfinite(v) and v >= 0 for v in c):
                raise ValueError(
                    f"simplant.current_changes: entry {c} must be [t_mission_s, mean_mps] >= 0"
                )

    def current_mean_at(self, t_mission: float) -> float | None:
        """Return the current's mean speed (m/s) set by ``current_changes`` for mission
        time ``t_mission`` (s), None before the first change (the configured mean holds)."""
        past = [c for c in self.current_changes if c[0] <= t_mission]
        return max(past, key=lambda c: c[0])[1] if past else None

    def occluded(self, t_mission: float) -> bool:
        """Return whether the target is hidden at mission time ``t_mission`` (s)."""
        return any(a <= t_mission < b for a, b in self.occlusions)


class Disturbance(_Section):
    """Sway (eq. 2, 4) and current (eq. 5) parameters; speeds in m/s, angles in degrees."""

    sway_bar: float
    sway_coupling_s: float
    sway_noise: float
    sway_scale_m: float
    current_bar: float
    current_mean: float
    current_variation: float
    current_tau_s: float
    current_rate_bar: float
    current_steps: list[list[float]]
    current_beta_deg: float
    current_alpha_deg: float


class Mpc(_Section):
    """The OCP (10a)-(10d): horizon, constant set, terminal set and solver settings.

    ``disturbance_model``: "estimate" (offset-free: the current estimated at every trigger
    is in the model and the input target, its residual bound in the tightening) or "none"
    (the nominal model (3), the whole disturbance bound in the tightening).
    ``terminal_cost``: "lqr" (the Riccati cost-to-go of the model at the station against
    a surge ``terminal_surge_mps``, m/s) or "P" (the paper's diag(cost.P)); the terminal set
    (10d) is diag(cost.P)'s either way.
    ``jit``: the NLP functions compiled; ``codegen``: the whole FATROP solver generated to
    C (services/planner/codegen.py).
    """

    N: int
    disturbance_model: Literal["estimate", "none"]
    terminal_cost: Literal["lqr", "P"]
    terminal_surge_mps: float
    constants: Literal["tight", "paper"]
    eps_0: float
    terminal_radius_m: float
    solver: Literal["ipopt", "fatrop", "sqp"]
    jit: bool
    codegen: bool
    max_iter: int
    time_budget_ms: float


#: The trigger policies (``services.planner.trigger``): the certified default, periodic,
#: the paper's (19) as printed and the rule of issue 9.
TriggerPolicyName = Literal["periodic", "paper", "lipschitz", "selftriggered"]
TRIGGER_POLICIES: tuple[str, ...] = get_args(TriggerPolicyName)


class Trigger(_Section):
    """The trigger policy and its parameters (eq. 19-20 and docs/math.md).

    ``ultimate_level``: J_ub (cost units) with ``ultimate_scaling`` = "fixed"; with
    "disturbance", J_ub at the disturbance bound ``ultimate_reference_mps`` (sway_bar +
    current_bar, m/s), in proportion to the configured bound elsewhere
    (common.model.ultimate_level).
    """

    policy: TriggerPolicyName
    n_sigma: float
    sigma: float
    max_open_loop_steps: int
    ultimate_level: float
    ultimate_scaling: Literal["fixed", "disturbance"]
    ultimate_reference_mps: float


class Estimator(_Section):
    """The current estimator (services/planner/disturbance.py, docs/math.md section 7).

    ``random_walk`` (m/s per sqrt(s)): the random walk of the current's velocity in the
    model the Kalman gains come from (tuning only: the bound holds for any gain);
    ``max_jump`` (m/s): the largest change of the estimate at one trigger;
    ``heading_min_current`` (m/s): a current well below this along x_d's heading does not
    turn the steady-state heading target; ``max_turn_rate_deg_s``: the target heading
    moves by at most this rate, deg/s (docs/math.md section 7).
    """

    random_walk: float
    max_jump: float
    heading_min_current: float
    max_turn_rate_deg_s: float


class BusPorts(_Section):
    """Loopback TCP ports of the embedded peer mesh, one per service (``[bus.ports]``)."""

    simplant: int
    vision: int
    planner: int
    actuator: int


class BusRouter(_Section):
    """A Zenoh router opened from Python (``[bus.router]``): its listen / connect endpoints."""

    listen: list[str]
    connect: list[str]


class BusSection(_Section):
    """The Zenoh session of every process (``[bus]``, see docs/messages.md).

    ``mode`` "peer" with empty ``listen`` / ``connect`` is the embedded one-machine mesh:
    each service listens on ``tcp/127.0.0.1:<ports.service>`` and connects to the others.
    ``lease_ms`` is the Zenoh link lease (a frozen peer is declared gone after it).
    """

    vehicle_id: str
    mode: Literal["peer", "client"]
    listen: list[str]
    connect: list[str]
    multicast_scouting: bool
    shared_memory: bool
    zenoh_config: str
    lease_ms: int
    keep_alive: int
    ports: BusPorts
    router: BusRouter


class Mavlink(_Section):
    """The companion / GCS end of the MAVLink link (services/actuator/mavlink_link.py).

    ``url``: ``udpin:HOST:PORT`` (listen, the usual topside 14550), ``udpout:HOST:PORT`` or
    ``tcp:HOST:PORT``. ``command_mode``: ``guided_velocity`` (GUIDED + body-frame velocity
    set-points; needs a position estimate on the vehicle) or ``manual_control`` (MANUAL +
    MANUAL_CONTROL sticks). ``identity``: ``companion`` (our system id is the vehicle's
    ``vehicle_sysid``, component 191 MAV_COMP_ID_ONBOARD_COMPUTER, HEARTBEAT
    MAV_TYPE_ONBOARD_CONTROLLER) or ``gcs`` (system ``gcs_sysid``, component 190, HEARTBEAT
    MAV_TYPE_GCS; what ``manual_control`` needs). ``engage``: ``pilot`` (never arm nor change
    the mode: drive only while the pilot has the vehicle armed in our mode) or ``auto`` (set
    the mode and arm at the handshake: simulations without a pilot). Times in s, rates in
    Hz; gains in MANUAL_CONTROL units per m/s (``manual_gain_u``, ``manual_gain_w``) and per
    rad/s (``manual_gain_r``). An empty ``signing_key_file`` sends unsigned.
    docs/vehicle.md explains every key.
    """

    url: str
    command_mode: Literal["guided_velocity", "manual_control"]
    identity: Literal["companion", "gcs"]
    gcs_sysid: int
    engage: Literal["pilot", "auto"]
    vehicle_sysid: int
    heartbeat_hz: float
    setpoint_refresh_s: float
    command_timeout_s: float
    pilot_keepalive_hz: float
    vehicle_timeout_s: float
    heartbeat_wait_s: float
    ack_timeout_s: float
    command_retries: int
    arm_wait_s: float
    telemetry_wait_s: float
    attitude_hz: float
    depth_hz: float
    sys_status_hz: float
    statustext_interval_s: float
    named_value_hz: float
    fluid_density: float
    surface_pressure_pa: float
    manual_gain_u: float
    manual_gain_w: float
    manual_gain_r: float
    signing_key_file: str
    signing_link_id: int
    disarm_on_close: bool

    def identity_ids(self) -> tuple[int, int]:
        """Return our (system id, component id): (``vehicle_sysid``, 191) as a companion,
        (``gcs_sysid``, 190) as a GCS."""
        if self.identity == "companion":
            return (self.vehicle_sysid, COMPANION_COMPID)
        return (self.gcs_sysid, GCS_COMPID)


#: MAV_COMP_ID_ONBOARD_COMPUTER: the component id of a companion computer
COMPANION_COMPID = 191
#: MAV_COMP_ID_MISSIONPLANNER: the component id a ground station uses (QGroundControl too)
GCS_COMPID = 190


class Actuator(_Section):
    """The actuator service (services/actuator/): which vehicle link it drives (``link``:
    "mavlink" = :class:`services.actuator.mavlink_link.MavlinkLink`, "log" = record only,
    for tests and dry runs) and ``box_tolerance`` (m/s, rad/s), the amount by which a
    planned control may exceed the input box (9) and still be accepted (then clamped).
    ``clock_tolerance_s`` (s): how far the planner's start of a plan's first step (its
    ``t_start``, taken to the actuator's clock) may lie from the actuator's own before the
    plan is refused as made on another step clock (docs/deploy.md "Mission clock across
    hosts")."""

    link: Literal["mavlink", "log"]
    box_tolerance: float
    clock_tolerance_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.box_tolerance) and 0.0 <= self.box_tolerance <= 1e-3):
            raise ValueError(f"actuator.box_tolerance = {self.box_tolerance} outside [0, 1e-3]")
        if not (math.isfinite(self.clock_tolerance_s) and 0.001 <= self.clock_tolerance_s <= 1.0):
            raise ValueError(
                f"actuator.clock_tolerance_s = {self.clock_tolerance_s} outside [0.001, 1] s"
            )


class PlannerSection(_Section):
    """The planner service (services/planner/service.py, docs/messages.md "Mission clock").

    Step 0 is ``scenario.t0``, or the moment the planner is ready when that is < 0. At a trigger
    the planner wakes vision ``wake_lead_s`` (s) before the trigger step starts, waits up to
    ``estimate_timeout_s`` (s) for the first good estimate of that wake, and after a failed
    wake tries again no sooner than ``retry_period_s`` (s) later. ``join_wait_s`` (s): with
    ``scenario.t0 < 0``, how long a starting planner listens for the commands of an actuator
    already flying a mission (a planner restarted mid-mission) to take its step clock
    instead of its own.
    """

    wake_lead_s: float
    estimate_timeout_s: float
    retry_period_s: float
    join_wait_s: float
    #: consistency check of an estimate against the last plan's prediction: the position
    #: may deviate by Lemma 2's rho_j plus this (m), the heading by this (rad)
    jump_gate_m: float = 0.25
    jump_gate_rad: float = 0.35
    #: consecutive rejected estimates after which the next one is trusted (the prediction
    #: itself is then the suspect) and the planner starts afresh
    max_jump_rejects: int = 3
    #: consecutive failed solves after which the planner publishes neutral (zero) plans
    neutral_after_failures: int = 5

    def __post_init__(self) -> None:
        for name in ("wake_lead_s", "estimate_timeout_s", "retry_period_s", "join_wait_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 60.0):
                raise ValueError(f"planner.{name} = {value} outside [0, 60] s")
        for name in ("jump_gate_m", "jump_gate_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 10.0):
                raise ValueError(f"planner.{name} = {value} outside (0, 10]")
        if not 0 <= self.max_jump_rejects <= 100:
            raise ValueError(f"planner.max_jump_rejects = {self.max_jump_rejects} outside [0, 100]")
        if not 1 <= self.neutral_after_failures <= 1000:
            raise ValueError(
                f"planner.neutral_after_failures = {self.neutral_after_failures} outside [1, 1000]"
            )
        if self.estimate_timeout_s <= 0.0:
            raise ValueError("planner.estimate_timeout_s must be > 0")


class Vehicle(_Section):
    """simplant's ArduSub-like vehicle (services/simplant/vehicle.py): its MAVLink identity,
    the ArduSub parameters it models (SYSID_MYGCS, SYSID_ENFORCE, FS_GCS_ENABLE,
    FS_GCS_TIMEOUT, FS_PILOT_INPUT, FS_PILOT_TIMEOUT), the guided set-point timeout, and
    its thrust response: a first-order lag ``thrust_tau_s`` (s) towards the command
    saturated at ``max_u`` / ``max_w`` (m/s) and ``max_r`` (rad/s). MANUAL_CONTROL at full
    stick asks for ``manual_full_u`` / ``manual_full_w`` (m/s) / ``manual_full_r`` (rad/s).
    ``heading_of_chi_deg`` is the NED yaw of G's chi axis, ``target_depth_m`` the depth of
    the target centre (z = 0 of G). ``url`` is the autopilot's channel 0 (on a BlueROV2 the
    link to BlueOS's MAVLink router), where ArduPilot accepts unsigned packets even with a
    signing key; ``extra_urls`` are further channels (1, 2, ...: ArduPilot's other MAVLink
    serial ports), where a signing key is enforced.
    """

    url: str
    sysid: int
    compid: int
    sysid_my_gcs: int
    sysid_enforce: bool
    fs_gcs_enable: int
    fs_gcs_timeout_s: float
    fs_pilot_input: int
    fs_pilot_timeout_s: float
    guided_timeout_s: float
    has_position_estimate: bool
    prearm_ok: bool
    thrust_tau_s: float
    max_u: float
    max_w: float
    max_r: float
    manual_full_u: float
    manual_full_w: float
    manual_full_r: float
    surface_speed: float
    heading_of_chi_deg: float
    target_depth_m: float
    fluid_density: float
    surface_pressure_pa: float
    water_temperature_c: float
    battery_v: float
    signing_key_file: str
    extra_urls: list[str] = msgspec.field(default_factory=list)


RestartPolicy = Literal["always", "on-failure", "never"]


class DeployRoles(_Section):
    """The services each role of ``seaservo launch`` runs, in start order (``[deploy.roles]``).

    Placement is configuration: the planner may be listed under ``vehicle`` or ``topside``.
    """

    vehicle: list[str]
    topside: list[str]
    sim: list[str]

    def __post_init__(self) -> None:
        for role in ("vehicle", "topside", "sim"):
            names = getattr(self, role)
            for name in names:
                if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name) is None:
                    raise ValueError(f"deploy.roles.{role}: {name!r} is not a service name")
            if len(set(names)) != len(names):
                raise ValueError(f"deploy.roles.{role} lists a service twice: {names}")


class DeployRestart(_Section):
    """Restart policy per service under ``seaservo launch`` (``[deploy.restart]``):
    "always", "on-failure" (exit code != 0 or a signal) or "never"."""

    simplant: RestartPolicy
    vision: RestartPolicy
    planner: RestartPolicy
    actuator: RestartPolicy
    recorder: RestartPolicy


class Deploy(_Section):
    """``seaservo launch`` (seaservo/launch.py, docs/deploy.md): this host's tether identity
    (``identity``, the certificate's common name; "" = no TLS), ``certs_dir`` with
    ``ca.pem``, ``<identity>.pem`` and ``<identity>.key``, the router's Zenoh json5
    (``router_zenoh_config``: access control; relative paths are taken from the directory of
    the config file that names them), and the supervision: a service must be alive within
    ``start_timeout_s`` (s); at most ``max_restarts`` restarts within ``restart_window_s``
    (s), ``restart_delay_s`` (s) apart; a service in ``optional`` may fail for good without
    stopping the others; a status line of the mission every ``status_period_s`` (s, 0 =
    none); ``zenoh_log``, the Rust log filter of the router's own messages (refusals)."""

    identity: str
    certs_dir: str
    router_zenoh_config: str
    start_timeout_s: float
    max_restarts: int
    restart_window_s: float
    restart_delay_s: float
    optional: list[str]
    status_period_s: float
    zenoh_log: str
    roles: DeployRoles
    restart: DeployRestart

    def __post_init__(self) -> None:
        if self.identity and re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", self.identity) is None:
            raise ValueError(f"deploy.identity {self.identity!r} must be 1-64 of [A-Za-z0-9_.-]")
        if bool(self.identity) != bool(self.certs_dir):
            raise ValueError("deploy.identity and deploy.certs_dir must be set together")
        for name in ("start_timeout_s", "restart_window_s", "restart_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 3600.0):
                raise ValueError(f"deploy.{name} = {value} outside [0, 3600] s")
        if not (math.isfinite(self.status_period_s) and 0.0 <= self.status_period_s <= 3600.0):
            raise ValueError(f"deploy.status_period_s = {self.status_period_s} outside [0, 3600] s")
        if not self.zenoh_log.strip():
            raise ValueError("deploy.zenoh_log is empty (a Rust log filter such as 'warn')")
        if self.start_timeout_s <= 0.0:
            raise ValueError("deploy.start_timeout_s must be > 0")
        if not 0 <= self.max_restarts <= 1000:
            raise ValueError(f"deploy.max_restarts = {self.max_restarts} outside [0, 1000]")


class Services(_Section):
    """What every service process shares: ``health_period_s``, the period of its Health
    message (s)."""

    health_period_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.health_period_s) and 0.0 < self.health_period_s <= 60.0):
            raise ValueError(f"services.health_period_s = {self.health_period_s} outside (0, 60] s")


class Stream(_Section):
    """How a camera stream is read (common/video.py: vision's source, the recorder's live
    view): without a packet for ``timeout_s`` it is lost and reopened with a backoff from
    ``reconnect_min_s`` doubling to ``reconnect_max_s`` (s); ``latency_s``: the camera's
    exposure-to-arrival delay (s); ``rtsp_transport``: "tcp" (interleaved) or "udp"."""

    timeout_s: float
    reconnect_min_s: float
    reconnect_max_s: float
    latency_s: float
    rtsp_transport: Literal["tcp", "udp"]

    def __post_init__(self) -> None:
        for name in ("timeout_s", "reconnect_min_s", "reconnect_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.05 <= value <= 600.0):
                raise ValueError(f"stream.{name} = {value} outside [0.05, 600] s")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("stream.reconnect_min_s exceeds stream.reconnect_max_s")
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 5.0):
            raise ValueError(f"stream.latency_s = {self.latency_s} outside [0, 5] s")


class Recorder(_Section):
    """The topside recorder (services/recorder): ``camera_stream``, a camera stream to
    show the pilot besides the frames of each wake (an RTSP URL or ``rtp://HOST:PORT``;
    "" = none), of which only keyframes are decoded, at most ``camera_hz`` per second."""

    camera_stream: str
    camera_hz: float

    def __post_init__(self) -> None:
        if self.camera_stream and not self.camera_stream.startswith(
            ("rtsp://", "rtsps://", "rtp://", "sdp:")
        ):
            raise ValueError(
                f"recorder.camera_stream = {self.camera_stream!r}: use rtsp://..., "
                "rtp://HOST:PORT or sdp:PATH"
            )
        if not (math.isfinite(self.camera_hz) and 0.01 <= self.camera_hz <= 30.0):
            raise ValueError(f"recorder.camera_hz = {self.camera_hz} outside [0.01, 30]")


class Config(_Section):
    """The whole configuration, one Struct per TOML section."""

    scenario: Scenario
    limits: Limits
    cost: Cost
    camera: Camera
    target: Target
    water: Water
    vision: Vision
    disturbance: Disturbance
    mpc: Mpc
    trigger: Trigger
    estimator: Estimator
    mavlink: Mavlink
    vehicle: Vehicle
    bus: BusSection
    actuator: Actuator
    planner: PlannerSection
    simplant: Simplant
    recorder: Recorder
    services: Services
    stream: Stream
    deploy: Deploy

    @property
    def a(self) -> float:
        """Horizontal angle of view a, rad."""
        return math.radians(self.camera.a_deg)

    @property
    def b(self) -> float:
        """Vertical angle of view b, rad."""
        return math.radians(self.camera.b_deg)


def _default_table() -> dict[str, Any]:
    """Return the packaged defaults as a plain TOML table."""
    text = resources.files("common").joinpath("default.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _merge(base: dict[str, Any], override: dict[str, Any], path: str = "") -> dict[str, Any]:
    """Return ``base`` with ``override`` merged in; unknown keys raise ConfigError."""
    out = dict(base)
    for key, value in override.items():
        where = f"{path}.{key}" if path else key
        if key not in base:
            raise ConfigError(f"unknown config key '{where}'")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{where}' must be a table")
            out[key] = _merge(base[key], value, where)
        else:
            out[key] = value
    return out


def _set_path(table: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``table[a][b] = value`` for ``dotted = "a.b"`` (for command-line overrides)."""
    *parents, leaf = dotted.split(".")
    node = table
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value


def build_config(
    table: dict[str, Any] | None = None, overrides: dict[str, Any] | None = None
) -> Config:
    """Return a validated Config from defaults merged with ``table`` and dotted ``overrides``.

    ``overrides`` maps dotted keys (``"trigger.policy"``) to values. Raises ConfigError
    naming the offending key or the violated constraint.
    """
    user: dict[str, Any] = copy.deepcopy(table or {})  # the caller's table stays as it was
    for dotted, value in (overrides or {}).items():
        _set_path(user, dotted, value)
    merged = _merge(_default_table(), user)
    try:
        cfg = msgspec.convert(merged, Config)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"invalid config: {exc}") from exc
    validate(cfg)
    return cfg


def read_table(path: str | Path) -> dict[str, Any]:
    """Return the TOML table of the file at ``path`` (not merged, not checked).

    Raises ConfigError naming the file when it is missing, unreadable (e.g. by the user
    that runs the service) or malformed.
    """
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {p}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: malformed TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"config file {p}: {exc.strerror}") from exc


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Load the TOML file at ``path`` (or only the defaults) and return a validated Config.

    Raises ConfigError with the file name and the key or constraint at fault.
    """
    table: dict[str, Any] = read_table(path) if path is not None else {}
    try:
        return build_config(table, overrides)
    except ConfigError as exc:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}{exc}") from exc


def default_config(**overrides: Any) -> Config:
    """Return the default Config, with keyword overrides as ``section__key=value``."""
    return build_config(None, {k.replace("__", "."): v for k, v in overrides.items()})


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


def _validate_mavlink(cfg: Config) -> None:
    """Check the [mavlink] and [vehicle] sections; raise ConfigError naming the key."""
    mv, vh = cfg.mavlink, cfg.vehicle
    for key, value in (
        ("mavlink.heartbeat_hz", mv.heartbeat_hz),
        ("mavlink.setpoint_refresh_s", mv.setpoint_refresh_s),
        ("mavlink.command_timeout_s", mv.command_timeout_s),
        ("mavlink.vehicle_timeout_s", mv.vehicle_timeout_s),
        ("mavlink.heartbeat_wait_s", mv.heartbeat_wait_s),
        ("mavlink.ack_timeout_s", mv.ack_timeout_s),
        ("mavlink.arm_wait_s", mv.arm_wait_s),
        ("mavlink.fluid_density", mv.fluid_density),
        ("mavlink.surface_pressure_pa", mv.surface_pressure_pa),
        ("mavlink.manual_gain_u", mv.manual_gain_u),
        ("mavlink.manual_gain_w", mv.manual_gain_w),
        ("mavlink.manual_gain_r", mv.manual_gain_r),
        ("vehicle.fs_gcs_timeout_s", vh.fs_gcs_timeout_s),
        ("vehicle.fs_pilot_timeout_s", vh.fs_pilot_timeout_s),
        ("vehicle.guided_timeout_s", vh.guided_timeout_s),
        ("vehicle.max_u", vh.max_u),
        ("vehicle.max_w", vh.max_w),
        ("vehicle.max_r", vh.max_r),
        ("vehicle.manual_full_u", vh.manual_full_u),
        ("vehicle.manual_full_w", vh.manual_full_w),
        ("vehicle.manual_full_r", vh.manual_full_r),
        ("vehicle.surface_speed", vh.surface_speed),
        ("vehicle.fluid_density", vh.fluid_density),
        ("vehicle.surface_pressure_pa", vh.surface_pressure_pa),
    ):
        _require(math.isfinite(value) and value > 0, f"'{key}' must be > 0, got {value}")
    for key, value in (
        ("mavlink.pilot_keepalive_hz", mv.pilot_keepalive_hz),
        ("mavlink.attitude_hz", mv.attitude_hz),
        ("mavlink.depth_hz", mv.depth_hz),
        ("mavlink.sys_status_hz", mv.sys_status_hz),
        ("mavlink.telemetry_wait_s", mv.telemetry_wait_s),
        ("mavlink.statustext_interval_s", mv.statustext_interval_s),
        ("mavlink.named_value_hz", mv.named_value_hz),
        ("vehicle.thrust_tau_s", vh.thrust_tau_s),
        ("vehicle.target_depth_m", vh.target_depth_m),
        ("vehicle.battery_v", vh.battery_v),
    ):
        _require(math.isfinite(value) and value >= 0, f"'{key}' must be >= 0, got {value}")
    for key, ident in (
        ("mavlink.gcs_sysid", mv.gcs_sysid),
        ("vehicle.sysid", vh.sysid),
        ("vehicle.sysid_my_gcs", vh.sysid_my_gcs),
    ):
        _require(1 <= ident <= 255, f"'{key}' must be a system id in [1, 255], got {ident}")
    _require(0 <= mv.vehicle_sysid <= 255, "'mavlink.vehicle_sysid' must be in [0, 255]")
    _validate_identity(mv)
    for i, url in enumerate(vh.extra_urls):
        _require(
            re.fullmatch(r"(udpin|udpout|tcp|tcpin):[^:]+:\d{1,5}", url) is not None,
            f"'vehicle.extra_urls[{i}]' = {url!r} must be 'scheme:host:port'",
        )
    _require(1 <= vh.compid <= 255, "'vehicle.compid' must be in [1, 255]")
    _require(mv.command_retries >= 0, "'mavlink.command_retries' must be >= 0")
    _require(0 <= mv.signing_link_id <= 255, "'mavlink.signing_link_id' must be in [0, 255]")
    _require(0 <= vh.fs_gcs_enable <= 4, "'vehicle.fs_gcs_enable' must be in 0..4 (FS_GCS_ENABLE)")
    _require(
        0 <= vh.fs_pilot_input <= 2, "'vehicle.fs_pilot_input' must be in 0..2 (FS_PILOT_INPUT)"
    )
    _require(
        mv.setpoint_refresh_s < vh.guided_timeout_s,
        "'mavlink.setpoint_refresh_s' must be below 'vehicle.guided_timeout_s' (3 s on ArduSub)",
    )
    _require(
        mv.setpoint_refresh_s <= mv.command_timeout_s,
        "'mavlink.setpoint_refresh_s' must not exceed 'mavlink.command_timeout_s'",
    )
    _require(mv.heartbeat_hz >= 1.0, f"'mavlink.heartbeat_hz' must be >= 1 (got {mv.heartbeat_hz})")
    lim = cfg.limits
    for key, gain, bar, span in (
        ("mavlink.manual_gain_u", mv.manual_gain_u, lim.u_bar, 1000),
        ("mavlink.manual_gain_w", mv.manual_gain_w, lim.w_bar, 500),
        ("mavlink.manual_gain_r", mv.manual_gain_r, lim.r_bar, 1000),
    ):
        _require(
            gain * bar <= span,
            f"'{key}' = {gain} saturates MANUAL_CONTROL within the input box: "
            f"gain * bound = {gain * bar:g} > {span}",
        )
    for key, mx, bar in (
        ("vehicle.max_u", vh.max_u, lim.u_bar),
        ("vehicle.max_w", vh.max_w, lim.w_bar),
        ("vehicle.max_r", vh.max_r, lim.r_bar),
    ):
        _require(mx >= bar, f"'{key}' = {mx} is below the input bound {bar} of 'limits'")


def _validate_identity(mv: Mavlink) -> None:
    """Check who we are on MAVLink against what ArduSub accepts from whom (docs/vehicle.md
    "Identity"); raise ConfigError naming the key and saying what to do."""
    _require(
        mv.telemetry_wait_s <= 10.0,
        f"'mavlink.telemetry_wait_s' = {mv.telemetry_wait_s} must be <= 10 s",
    )
    if mv.identity == "companion":
        _require(
            mv.vehicle_sysid != 0,
            "'mavlink.vehicle_sysid' = 0 (the first autopilot heard) cannot be used with "
            "'mavlink.identity' = \"companion\": a companion takes the vehicle's own system id; "
            "set vehicle_sysid to the vehicle's SYSID_THISMAV (MAV_SYSID), 1 by default",
        )
        _require(
            mv.command_mode != "manual_control",
            "'mavlink.command_mode' = \"manual_control\" needs 'mavlink.identity' = \"gcs\": "
            "ArduSub takes MANUAL_CONTROL only from its GCS system id (SYSID_MYGCS, "
            'MAV_GCS_SYSID in 4.7) and ignores it from a companion; set identity = "gcs" '
            "with 'mavlink.gcs_sysid' one of the vehicle's GCS ids and not the pilot's GCS's "
            'own id, or use command_mode = "guided_velocity"',
        )
    else:
        _require(
            mv.gcs_sysid != mv.vehicle_sysid,
            f"'mavlink.gcs_sysid' = {mv.gcs_sysid} is the vehicle's own system id: that is "
            "the companion identity (set 'mavlink.identity' = \"companion\")",
        )


def validate(cfg: Config) -> None:
    """Check ranges, shapes and the feasibility of the initial and desired states.

    Raises ConfigError naming the key, or the constraint of (8a)-(8c) / (9) that fails.
    """

    sc, lim, cost = cfg.scenario, cfg.limits, cfg.cost
    _validate_mavlink(cfg)
    for key, vec, n in (("scenario.x_in", sc.x_in, 4), ("scenario.x_d", sc.x_d, 4)):
        _require(len(vec) == n, f"'{key}' must have {n} entries [chi, y, z, psi], got {len(vec)}")
        _require(all(math.isfinite(v) for v in vec), f"'{key}' must be finite")
    for key, vec, n in (("cost.Q", cost.Q, 4), ("cost.R", cost.R, 3), ("cost.P", cost.P, 4)):
        _require(len(vec) == n, f"'{key}' must have {n} entries, got {len(vec)}")
        _require(all(v > 0 and math.isfinite(v) for v in vec), f"'{key}' must be positive")
    positives = {
        "scenario.dt": sc.dt,
        "scenario.duration_s": sc.duration_s,
        "scenario.tolerance_m": sc.tolerance_m,
        "limits.u_bar": lim.u_bar,
        "limits.w_bar": lim.w_bar,
        "limits.r_bar": lim.r_bar,
        "target.y_T": cfg.target.y_T,
        "target.z_T": cfg.target.z_T,
        "target.R_max": cfg.target.R_max,
        "mpc.eps_0": cfg.mpc.eps_0,
        "mpc.terminal_radius_m": cfg.mpc.terminal_radius_m,
        "mpc.time_budget_ms": cfg.mpc.time_budget_ms,
        "trigger.ultimate_reference_mps": cfg.trigger.ultimate_reference_mps,
        "trigger.n_sigma": cfg.trigger.n_sigma,
        "mpc.terminal_surge_mps": cfg.mpc.terminal_surge_mps,
        "estimator.random_walk": cfg.estimator.random_walk,
        "estimator.max_jump": cfg.estimator.max_jump,
        "estimator.heading_min_current": cfg.estimator.heading_min_current,
        "estimator.max_turn_rate_deg_s": cfg.estimator.max_turn_rate_deg_s,
        "disturbance.current_tau_s": cfg.disturbance.current_tau_s,
        "disturbance.current_rate_bar": cfg.disturbance.current_rate_bar,
        "disturbance.sway_scale_m": cfg.disturbance.sway_scale_m,
    }
    for key, value in positives.items():
        _require(math.isfinite(value) and value > 0, f"'{key}' must be > 0, got {value}")
    non_negatives = {
        "disturbance.sway_bar": cfg.disturbance.sway_bar,
        "disturbance.sway_coupling_s": cfg.disturbance.sway_coupling_s,
        "disturbance.sway_noise": cfg.disturbance.sway_noise,
        "disturbance.current_bar": cfg.disturbance.current_bar,
        "disturbance.current_mean": cfg.disturbance.current_mean,
        "disturbance.current_variation": cfg.disturbance.current_variation,
        "trigger.ultimate_level": cfg.trigger.ultimate_level,
    }
    for key, value in non_negatives.items():
        _require(math.isfinite(value) and value >= 0, f"'{key}' must be >= 0, got {value}")
    _require(
        cfg.disturbance.current_mean <= cfg.disturbance.current_bar,
        "'disturbance.current_mean' exceeds its bound 'disturbance.current_bar'",
    )
    for change in cfg.simplant.current_changes:
        _require(
            change[1] <= cfg.disturbance.current_bar,
            f"'simplant.current_changes' entry {change}: the mean exceeds its bound"
            " 'disturbance.current_bar'",
        )
    for step in cfg.disturbance.current_steps:
        _require(
            len(step) == 2 and all(math.isfinite(v) for v in step) and step[0] >= 0,
            f"'disturbance.current_steps': {step} must be [t_s >= 0, change_mps], finite",
        )
    _require(
        0.0 < cfg.trigger.sigma < 1.0, f"'trigger.sigma' must be in (0, 1), got {cfg.trigger.sigma}"
    )
    _require(2 <= cfg.mpc.N <= 200, f"'mpc.N' must be in [2, 200], got {cfg.mpc.N}")
    _require(cfg.mpc.max_iter >= 1, "'mpc.max_iter' must be >= 1")
    _require(cfg.trigger.max_open_loop_steps >= 1, "'trigger.max_open_loop_steps' must be >= 1")
    _require(0.0 < cfg.camera.a_deg < 170.0, "'camera.a_deg' must be in (0, 170)")
    _require(0.0 < cfg.camera.b_deg < 170.0, "'camera.b_deg' must be in (0, 170)")
    _require(cfg.camera.width >= 16 and cfg.camera.height >= 16, "'camera.width/height' too small")
    _validate_bus(cfg.bus)
    _validate_vision(cfg)

    _validate_horizon(cfg)
    names = ("chi", "y", "z", "psi")
    for key, vec in (("scenario.x_in", sc.x_in), ("scenario.x_d", sc.x_d)):
        values = state_constraint_values(vec, cfg)
        for cname, value in values.items():
            if value < 0:
                state = ", ".join(f"{n}={v:g}" for n, v in zip(names, vec, strict=True))
                raise ConfigError(
                    f"'{key}' = [{state}] is infeasible: it violates constraint {cname} "
                    f"by {-value:.4g}"
                )


def _validate_horizon(cfg: Config) -> None:
    """Refuse a horizon whose tightened set X_N leaves x_d outside even with an exact
    measurement and estimate (docs/math.md section 8.2): the terminal state could never be
    at x_d. The floor of rho_N is the sway, the current's drift, the surge's heading error
    and the lag allowance over N steps; without the estimate (``mpc.disturbance_model =
    "none"``) also the whole current bound at every step."""
    import numpy as np

    from common.constraints import FovGeometry, state_constraints, tightening

    d, N, dt = cfg.disturbance, cfg.mpc.N, cfg.scenario.dt
    base = np.zeros((N + 1, 4))
    if cfg.mpc.disturbance_model == "none":
        base[:, 0] = np.arange(N + 1) * d.current_bar * dt
    box = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    rho, dpsi = tightening(base, np.zeros(3), dt=dt, sway=d.sway_bar * dt,
                           drift=d.current_rate_bar * dt * dt,
                           tau=max(0.0, cfg.vehicle.thrust_tau_s), box=box)  # fmt: skip
    geo = FovGeometry.from_config(cfg)
    xd = [float(v) for v in cfg.scenario.x_d]
    vals = state_constraints(xd, geo, float(rho[-1]), np, float(dpsi[-1]))
    worst = int(np.argmin(vals))
    if vals[worst] < 0:
        from common.constraints import CONSTRAINT_NAMES

        floor = (
            "with an exact measurement and the whole current bound (no estimate)"
            if cfg.mpc.disturbance_model == "none"
            else "even with an exact measurement and estimate"
        )
        raise ConfigError(
            f"'mpc.N' = {N}: the tightened set X_N (rho_N = {rho[-1]:.3f} m, dpsi_N = "
            f"{dpsi[-1]:.3f} rad {floor}) leaves "
            f"'scenario.x_d' outside ({CONSTRAINT_NAMES[worst]} short by {-vals[worst]:.3f}); "
            "choose a shorter horizon or smaller disturbance bounds (docs/math.md 8.2)"
        )


_ZENOH_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


def _validate_bus(bus: BusSection) -> None:
    """Check the ``[bus]`` section: names usable in key expressions, ports, endpoints, lease."""
    _require(
        _ZENOH_NAME.fullmatch(bus.vehicle_id) is not None,
        f"'bus.vehicle_id' must be 1-64 of [A-Za-z0-9_-], got {bus.vehicle_id!r}",
    )
    ports = {
        name: getattr(bus.ports, name) for name in ("simplant", "vision", "planner", "actuator")
    }
    for name, port in ports.items():
        _require(1024 <= port <= 65535, f"'bus.ports.{name}' must be in [1024, 65535], got {port}")
    _require(len(set(ports.values())) == len(ports), "'bus.ports' must be four different ports")
    endpoints = {
        "bus.listen": bus.listen,
        "bus.connect": bus.connect,
        "bus.router.listen": bus.router.listen,
        "bus.router.connect": bus.router.connect,
    }
    for key, values in endpoints.items():
        for value in values:
            _require(
                _ENDPOINT.fullmatch(value) is not None,
                f"'{key}' entry {value!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'",
            )
    _require(
        bus.mode != "client" or bool(bus.connect) or bool(bus.router.listen),
        "'bus.mode' = 'client' needs 'bus.connect' or 'bus.router.listen' to reach a router",
    )
    _require(
        not bus.zenoh_config or Path(bus.zenoh_config).is_file(),
        f"'bus.zenoh_config' file not found: {bus.zenoh_config!r}",
    )
    _require(
        100 <= bus.lease_ms <= 600_000,
        f"'bus.lease_ms' must be in [100, 600000], got {bus.lease_ms}",
    )
    _require(
        1 <= bus.keep_alive <= 100, f"'bus.keep_alive' must be in [1, 100], got {bus.keep_alive}"
    )


#: Markers in each supported dictionary (ids are 0 .. n-1) and bits per side.
MARKER_DICTIONARIES: dict[str, tuple[int, int]] = {
    "DICT_4X4_50": (50, 4),
    "DICT_4X4_100": (100, 4),
    "DICT_5X5_50": (50, 5),
    "DICT_6X6_50": (50, 6),
    "DICT_APRILTAG_36h11": (587, 6),
}


def _validate_vision(cfg: Config) -> None:
    """Check ``[camera]`` mounting, ``[target]`` layout, ``[water]`` and ``[vision]``."""
    cam, tgt, wat, vis = cfg.camera, cfg.target, cfg.water, cfg.vision
    _require(
        len(cam.mount_xyz_m) == 3 and all(math.isfinite(v) for v in cam.mount_xyz_m),
        "'camera.mount_xyz_m' must be 3 finite numbers [x, y, z] in the body frame, m",
    )
    _require(
        math.isclose(tgt.y_T, tgt.z_T, rel_tol=1e-9),
        f"'target.y_T' ({tgt.y_T}) and 'target.z_T' ({tgt.z_T}) must be equal (square marker)",
    )
    n_ids, _ = MARKER_DICTIONARIES[tgt.dictionary]
    _require(
        0 <= tgt.marker_id < n_ids,
        f"'target.marker_id' must be in [0, {n_ids - 1}] for {tgt.dictionary}, got {tgt.marker_id}",
    )
    _require(
        1.0 <= tgt.margin_modules <= 20.0,
        f"'target.margin_modules' must be in [1, 20] (the quiet zone), got {tgt.margin_modules}",
    )
    _require(72 <= tgt.print_dpi <= 2400, "'target.print_dpi' must be in [72, 2400]")
    for key, vec in (
        ("water.attenuation_rgb_per_m", wat.attenuation_rgb_per_m),
        ("water.backscatter_rgb", wat.backscatter_rgb),
    ):
        _require(
            len(vec) == 3 and all(math.isfinite(v) and v >= 0 for v in vec),
            f"'{key}' must be 3 numbers >= 0 [r, g, b]",
        )
    _require(all(v <= 1.0 for v in wat.backscatter_rgb), "'water.backscatter_rgb' must be <= 1")
    _require(
        0.0 <= wat.black < wat.white <= 1.0,
        f"'water.black' < 'water.white' must hold in [0, 1], got {wat.black}, {wat.white}",
    )
    non_negatives = {
        "water.blur_sigma_px": wat.blur_sigma_px,
        "water.blur_sigma_per_m": wat.blur_sigma_per_m,
        "water.noise_sigma": wat.noise_sigma,
        "water.snow_radius_px": wat.snow_radius_px,
        "water.snow_brightness": wat.snow_brightness,
    }
    for key, value in non_negatives.items():
        _require(math.isfinite(value) and value >= 0, f"'{key}' must be >= 0, got {value}")
    _require(wat.noise_sigma <= 40.0, "'water.noise_sigma' must be <= 40 (8-bit levels)")
    _require(0.0 <= wat.light_falloff < 1.0, "'water.light_falloff' must be in [0, 1)")
    _require(
        len(wat.light_centre) == 2 and all(0.0 <= v <= 1.0 for v in wat.light_centre),
        "'water.light_centre' must be 2 fractions [x, y] of the image in [0, 1]",
    )
    _require(0 <= wat.snow_per_frame <= 2000, "'water.snow_per_frame' must be in [0, 2000]")
    _require(wat.snow_brightness <= 1.0, "'water.snow_brightness' must be <= 1")
    positives = {
        "vision.max_reproj_px": vis.max_reproj_px,
        "vision.max_range_m": vis.max_range_m,
        "vision.corner_sigma_px": vis.corner_sigma_px,
    }
    for key, value in positives.items():
        _require(math.isfinite(value) and value > 0, f"'{key}' must be > 0, got {value}")
    _require(
        0.0 < vis.ambiguity_ratio < 1.0,
        f"'vision.ambiguity_ratio' must be in (0, 1), got {vis.ambiguity_ratio}",
    )
    _require(vis.edge_margin_px >= 0.0, "'vision.edge_margin_px' must be >= 0")
    _require(vis.roi_margin >= 0.0, "'vision.roi_margin' must be >= 0")
    _require(vis.roi_min_px >= 16, "'vision.roi_min_px' must be >= 16")
    lead = cfg.planner.wake_lead_s
    _require(
        vis.predecode_lead_s == 0.0 or lead < vis.predecode_lead_s <= 1.0,
        f"'vision.predecode_lead_s' must be 0 (off) or in (planner.wake_lead_s = {lead:g}, 1] s, "
        f"got {vis.predecode_lead_s}",
    )
    if cam.calibration_file:
        _validate_calibration(cfg)


def _validate_calibration(cfg: Config) -> None:
    """Check ``camera.calibration_file``: readable, of the configured image size, and
    seeing at least the angles of view a, b that constraints (8a)-(8b) are built with."""
    from common.optics import CalibrationError, Intrinsics, calibrated_fov_deg

    cam = cfg.camera
    try:
        intr = Intrinsics.from_config(cfg)
    except CalibrationError as exc:
        raise ConfigError(f"'camera.calibration_file': {exc}") from exc
    a, b = calibrated_fov_deg(intr)
    for key, claimed, seen in (("camera.a_deg", cam.a_deg, a), ("camera.b_deg", cam.b_deg, b)):
        _require(
            claimed <= seen + 0.05,
            f"'{key}' = {claimed:g} deg, but the calibrated lens ({cam.calibration_file}) sees "
            f"only {seen:.2f} deg whole: set '{key}' <= {math.floor(seen * 100) / 100:g}, or "
            "constraint (8a)-(8b) would keep the target in a view the camera does not have",
        )
