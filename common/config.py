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
import itertools
import math
import re
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import msgspec
import numpy as np
from msgspec import Meta

from common.constraints import (
    CONSTRAINT_NAMES,
    FovGeometry,
    state_constraint_values,
    state_constraints,
    tightening,
)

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
    "RecorderSection",
    "Scenario",
    "Services",
    "Stream",
    "Target",
    "Trigger",
    "Vehicle",
    "Vision",
    "Water",
    "default_config",
    "default_table",
    "load_config",
    "merge_tables",
    "parse_hostport",
    "read_table",
]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the key or constraint."""


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Base of every section: unknown keys are refused."""


# -- The ranges of single keys, as msgspec constraints (checked when a table is converted;
# a value out of range is refused naming its key, see ``_explain``). Every float must also
# be finite (``_require_finite``). Checks that involve more than one key, or a format, are
# in ``validate``.
Positive = Annotated[float, Meta(gt=0.0)]
NonNegative = Annotated[float, Meta(ge=0.0)]
NonNegativeInt = Annotated[int, Meta(ge=0)]
Unit = Annotated[float, Meta(ge=0.0, le=1.0)]  # a fraction in [0, 1]
OpenUnit = Annotated[float, Meta(gt=0.0, lt=1.0)]  # a fraction in (0, 1)
Seconds60 = Annotated[float, Meta(ge=0.0, le=60.0)]
Seconds3600 = Annotated[float, Meta(ge=0.0, le=3600.0)]
StreamSeconds = Annotated[float, Meta(ge=0.05, le=600.0)]
AngleOfView = Annotated[float, Meta(gt=0.0, lt=170.0)]  # deg
ImageSide = Annotated[int, Meta(ge=16)]  # px
SystemId = Annotated[int, Meta(ge=1, le=255)]  # a MAVLink system or component id
Byte = Annotated[int, Meta(ge=0, le=255)]
Port = Annotated[int, Meta(ge=1024, le=65535)]  # a port of the bus (not a privileged one)
State4 = Annotated[list[float], Meta(min_length=4, max_length=4)]  # [chi, y, z, psi]
Vector3 = Annotated[list[float], Meta(min_length=3, max_length=3)]
Diagonal4 = Annotated[list[Positive], Meta(min_length=4, max_length=4)]
Diagonal3 = Annotated[list[Positive], Meta(min_length=3, max_length=3)]
Pair = Annotated[list[float], Meta(min_length=2, max_length=2)]
NonNegativePair = Annotated[list[NonNegative], Meta(min_length=2, max_length=2)]


class Scenario(_Section):
    """The mission: initial and desired state in G (m, m, m, rad), sampling period (s),
    and ``t0``, the monotonic time (s) at which step 0 starts, the one mission clock of
    every process on a host (docs/messages.md "Mission clock"; < 0: not agreed, each
    service takes its own, see there)."""

    x_in: State4
    x_d: State4
    dt: Positive
    duration_s: Positive
    seed: int
    tolerance_m: Positive
    t0: float


class Limits(_Section):
    """The actuation: the input box (9), |u| <= u_bar (m/s), |w| <= w_bar (m/s), |r| <=
    r_bar (rad/s), and the thrusters' response, a first-order lag ``thrust_tau_s`` (s) of
    the achieved velocity towards the command (the simulated vehicle's, and the one the
    planner's certificate bounds)."""

    u_bar: Positive
    w_bar: Positive
    r_bar: Positive
    thrust_tau_s: NonNegative


class Cost(_Section):
    """Diagonals of Q (4), R (3) and P (4) of the costs F and E (eq. 10a)."""

    Q: Diagonal4
    R: Diagonal3
    P: Diagonal4


class Camera(_Section):
    """The camera: angles of view a (horizontal), b (vertical) in degrees as constraints
    (8a)-(8b) use them, image size, mounting, and ``calibration_file``: OpenCV's camera
    calibration (``camera_matrix``, ``distortion_coefficients``, as ``seaservo calibrate``
    and OpenCV's calibration tools write it); "" = the ideal pinhole of a and b."""

    a_deg: AngleOfView
    b_deg: AngleOfView
    width: ImageSide
    height: ImageSide
    mount_xyz_m: Vector3
    calibration_file: str


class Target(_Section):
    """Target half-sizes y_T, z_T (m), the largest recognisable range R_max (m) and the
    fiducial layout: one square marker of ``dictionary`` / ``marker_id`` whose black outer
    border spans [-y_T, y_T] x [-z_T, z_T] in the plane chi = 0, on a white plate that
    extends ``margin_modules`` marker modules beyond it; printed at ``print_dpi``."""

    y_T: Positive
    z_T: Positive
    R_max: Positive
    dictionary: Literal[
        "DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_6X6_50", "DICT_APRILTAG_36h11"
    ]
    marker_id: NonNegativeInt
    margin_modules: Annotated[float, Meta(ge=1.0, le=20.0)]
    print_dpi: Annotated[int, Meta(ge=72, le=2400)]


class Water(_Section):
    """The underwater look of the simulated camera (services/simplant/camera.py).

    Radiance of a target point at range d, channel c (fractions of full scale):
    ``(black + (white - black) * refl) * exp(-att_c d) + back_c (1 - exp(-att_c d))``,
    times an uneven light map, then blurred by ``blur_sigma_px + blur_sigma_per_m * d``
    (px), with marine snow and Gaussian sensor noise (8-bit levels) added.
    """

    attenuation_rgb_per_m: Annotated[list[NonNegative], Meta(min_length=3, max_length=3)]
    backscatter_rgb: Annotated[list[Unit], Meta(min_length=3, max_length=3)]
    white: Unit
    black: Unit
    blur_sigma_px: NonNegative
    blur_sigma_per_m: NonNegative
    noise_sigma: Annotated[float, Meta(ge=0.0, le=40.0)]
    light_falloff: Annotated[float, Meta(ge=0.0, lt=1.0)]
    light_centre: Annotated[list[Unit], Meta(min_length=2, max_length=2)]
    snow_per_frame: Annotated[int, Meta(ge=0, le=2000)]
    snow_radius_px: NonNegative
    snow_brightness: Unit


class Vision(_Section):
    """Frame source of the vision service (``source``: "sim", "device:N", "file:PATH",
    "rtsp://...", "rtp://HOST:PORT" or "sdp:PATH"), how a network stream is read
    (``stream_*`` and ``rtsp_transport``, common/video.py), the frames it shows the
    pilot (``wake_frames``), how long before the next wake's step it decodes a stream's
    kept packets (``predecode_lead_s``, s; 0 off), and the pose estimator settings
    (services/vision/estimator.py, docs/vision.md)."""

    source: str
    wake_frames: bool
    wake_frame_quality: Annotated[int, Meta(ge=1, le=100)]
    predecode_lead_s: NonNegative
    refine: Literal["edges", "subpix", "contour", "none"]
    pose: Literal["4dof", "6dof"]
    max_reproj_px: Positive
    max_range_m: Positive
    ambiguity_ratio: OpenUnit
    edge_margin_px: NonNegative
    corner_sigma_px: Positive
    roi_margin: NonNegative
    roi_min_px: Annotated[int, Meta(ge=16)]
    fast_threshold_window_px: Annotated[int, Meta(ge=0, le=99)]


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

    substeps: Annotated[int, Meta(ge=1, le=100)]
    camera_fps: Annotated[float, Meta(ge=0.5, le=120.0)]
    frame_encoding: Literal["gray8", "bgr8"]
    camera_output: Literal["stream", "zenoh"]
    stream_rtp: list[str]
    stream_rtsp: str
    stream_gop: Annotated[int, Meta(ge=1, le=600)]
    stream_crf: Annotated[int, Meta(ge=0, le=51)]
    stream_preset: Literal["ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow"]
    pitch_per_surge: Annotated[float, Meta(ge=-5.0, le=5.0)]
    roll_per_yaw_rate: Annotated[float, Meta(ge=-5.0, le=5.0)]
    occlusions: list[Pair] = msgspec.field(default_factory=list)
    current_changes: list[NonNegativePair] = msgspec.field(default_factory=list)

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

    sway_bar: NonNegative
    sway_coupling_s: NonNegative
    sway_noise: NonNegative
    sway_scale_m: Positive
    current_bar: NonNegative
    current_mean: NonNegative
    current_variation: NonNegative
    current_tau_s: Positive
    current_rate_bar: Positive
    current_steps: list[Pair]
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

    N: Annotated[int, Meta(ge=2, le=200)]
    disturbance_model: Literal["estimate", "none"]
    terminal_cost: Literal["lqr", "P"]
    terminal_surge_mps: Positive
    constants: Literal["tight", "paper"]
    eps_0: Positive
    terminal_radius_m: Positive
    solver: Literal["ipopt", "fatrop", "sqp"]
    jit: bool
    codegen: bool
    max_iter: Annotated[int, Meta(ge=1)]
    time_budget_ms: Positive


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
    n_sigma: Positive
    sigma: OpenUnit
    max_open_loop_steps: Annotated[int, Meta(ge=1)]
    ultimate_level: NonNegative
    ultimate_scaling: Literal["fixed", "disturbance"]
    ultimate_reference_mps: Positive
    promise_scales: list[Annotated[float, Meta(ge=0.0, lt=1.0)]]


class Estimator(_Section):
    """The current estimator (services/planner/disturbance.py, docs/math.md section 7).

    ``random_walk`` (m/s per sqrt(s)): the random walk of the current's velocity in the
    model the Kalman gains come from (tuning only: the bound holds for any gain);
    ``max_jump`` (m/s): the largest change of the estimate at one trigger;
    ``heading_min_current`` (m/s): a current well below this along x_d's heading does not
    turn the steady-state heading target; ``max_turn_rate_deg_s``: the target heading
    moves by at most this rate, deg/s (docs/math.md section 7).
    """

    random_walk: Positive
    max_jump: Positive
    heading_min_current: Positive
    max_turn_rate_deg_s: Positive


class BusPorts(_Section):
    """Loopback TCP ports of the embedded peer mesh, one per service (``[bus.ports]``)."""

    simplant: Port
    vision: Port
    planner: Port
    actuator: Port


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
    lease_ms: Annotated[int, Meta(ge=100, le=600_000)]
    keep_alive: Annotated[int, Meta(ge=1, le=100)]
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
    gcs_sysid: SystemId
    engage: Literal["pilot", "auto"]
    vehicle_sysid: Byte
    heartbeat_hz: Annotated[float, Meta(ge=1.0)]
    setpoint_refresh_s: Positive
    command_timeout_s: Positive
    pilot_keepalive_hz: NonNegative
    vehicle_timeout_s: Positive
    heartbeat_wait_s: Positive
    ack_timeout_s: Positive
    command_retries: NonNegativeInt
    arm_wait_s: Positive
    telemetry_wait_s: Annotated[float, Meta(ge=0.0, le=10.0)]
    attitude_hz: NonNegative
    depth_hz: NonNegative
    sys_status_hz: NonNegative
    statustext_interval_s: NonNegative
    named_value_hz: NonNegative
    fluid_density: Positive
    surface_pressure_pa: Positive
    manual_gain_u: Positive
    manual_gain_w: Positive
    manual_gain_r: Positive
    signing_key_file: str
    signing_link_id: Byte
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
    hosts"). ``command_batch``: how many steps' commands one
    :class:`common.messages.Commands` message carries at most (a neutral one leaves at
    once); its steps must last less than ``planner.join_wait_s``."""

    link: Literal["mavlink", "log"]
    box_tolerance: Annotated[float, Meta(ge=0.0, le=1e-3)]
    clock_tolerance_s: Annotated[float, Meta(ge=0.001, le=1.0)]
    command_batch: Annotated[int, Meta(ge=1, le=64)] = 5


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

    wake_lead_s: Seconds60
    estimate_timeout_s: Annotated[float, Meta(gt=0.0, le=60.0)]
    retry_period_s: Seconds60
    join_wait_s: Seconds60
    #: consistency check of an estimate against the last plan's prediction: the position
    #: may deviate by Lemma 2's rho_j plus this (m), the heading by this (rad)
    jump_gate_m: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.25
    jump_gate_rad: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.35
    #: consecutive rejected estimates after which the next one is trusted (the prediction
    #: itself is then the suspect) and the planner starts afresh
    max_jump_rejects: Annotated[int, Meta(ge=0, le=100)] = 3
    #: consecutive failed solves after which the planner publishes neutral (zero) plans
    neutral_after_failures: Annotated[int, Meta(ge=1, le=1000)] = 5


class Vehicle(_Section):
    """simplant's ArduSub-like vehicle (services/simplant/vehicle.py): its MAVLink identity,
    the ArduSub parameters it models (SYSID_MYGCS, SYSID_ENFORCE, FS_GCS_ENABLE,
    FS_GCS_TIMEOUT, FS_PILOT_INPUT, FS_PILOT_TIMEOUT), the guided set-point timeout, and
    its thrust response: a first-order lag (``limits.thrust_tau_s``) towards the command
    saturated at ``max_u`` / ``max_w`` (m/s) and ``max_r`` (rad/s). MANUAL_CONTROL at full
    stick asks for ``manual_full_u`` / ``manual_full_w`` (m/s) / ``manual_full_r`` (rad/s).
    ``heading_of_chi_deg`` is the NED yaw of G's chi axis, ``target_depth_m`` the depth of
    the target centre (z = 0 of G). ``url`` is the autopilot's channel 0 (on a BlueROV2 the
    link to BlueOS's MAVLink router), where ArduPilot accepts unsigned packets even with a
    signing key; ``extra_urls`` are further channels (1, 2, ...: ArduPilot's other MAVLink
    serial ports), where a signing key is enforced.
    """

    url: str
    sysid: SystemId
    compid: SystemId
    sysid_my_gcs: SystemId
    sysid_enforce: bool
    fs_gcs_enable: Annotated[int, Meta(ge=0, le=4)]
    fs_gcs_timeout_s: Positive
    fs_pilot_input: Annotated[int, Meta(ge=0, le=2)]
    fs_pilot_timeout_s: Positive
    guided_timeout_s: Positive
    has_position_estimate: bool
    prearm_ok: bool
    max_u: Positive
    max_w: Positive
    max_r: Positive
    manual_full_u: Positive
    manual_full_w: Positive
    manual_full_r: Positive
    surface_speed: Positive
    heading_of_chi_deg: float
    target_depth_m: NonNegative
    fluid_density: Positive
    surface_pressure_pa: Positive
    water_temperature_c: float
    battery_v: NonNegative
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
    start_timeout_s: Annotated[float, Meta(gt=0.0, le=3600.0)]
    max_restarts: Annotated[int, Meta(ge=0, le=1000)]
    restart_window_s: Seconds3600
    restart_delay_s: Seconds3600
    optional: list[str]
    status_period_s: Seconds3600
    zenoh_log: str
    roles: DeployRoles
    restart: DeployRestart


class Services(_Section):
    """What every service process shares: ``health_period_s``, the period of its Health
    message (s)."""

    health_period_s: Annotated[float, Meta(gt=0.0, le=60.0)]


class Stream(_Section):
    """How a camera stream is read (common/video.py: vision's source, the recorder's live
    view): without a packet for ``timeout_s`` it is lost and reopened with a backoff from
    ``reconnect_min_s`` doubling to ``reconnect_max_s`` (s); ``latency_s``: the camera's
    exposure-to-arrival delay (s); ``rtsp_transport``: "tcp" (interleaved) or "udp";
    ``rtp_receiver``: who depacketizes an ``rtp://`` port, "seaservo" (common/rtp.py) or
    "ffmpeg" (through an SDP written for it, as before common/rtp.py)."""

    timeout_s: StreamSeconds
    reconnect_min_s: StreamSeconds
    reconnect_max_s: StreamSeconds
    latency_s: Annotated[float, Meta(ge=0.0, le=5.0)]
    rtsp_transport: Literal["tcp", "udp"]
    rtp_receiver: Literal["seaservo", "ffmpeg"]


class RecorderSection(_Section):
    """The topside recorder (services/recorder): ``camera_stream``, a camera stream to
    show the pilot besides the frames of each wake (an RTSP URL or ``rtp://HOST:PORT``;
    "" = none), of which only keyframes are decoded, at most ``camera_hz`` per second;
    ``part_s``: the recording file is written in parts of this many seconds, merged into
    one at a clean close (0: one file; docs/telemetry.md "A 30-minute mission")."""

    camera_stream: str
    camera_hz: Annotated[float, Meta(ge=0.01, le=30.0)]
    part_s: Annotated[float, Meta(ge=0.0)]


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
    recorder: RecorderSection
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


def default_table() -> dict[str, Any]:
    """Return the packaged defaults (common/default.toml) as a plain TOML table."""
    text = resources.files("common").joinpath("default.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def merge_tables(
    base: Mapping[str, Any], over: Mapping[str, Any], *, known_only: bool = False, path: str = ""
) -> dict[str, Any]:
    """Return ``base`` with ``over`` merged in, table by table (``over`` wins; neither is
    changed). The one merge of TOML tables in seaservo: the defaults with a user's file
    (``known_only``: a key or table that ``base`` lacks raises ConfigError naming it, a
    value where ``base`` has a table too), the layers of common.config_layers, the
    launcher's and the demo's own settings over a user's table."""
    out = dict(base)
    for key, value in over.items():
        where = f"{path}.{key}" if path else key
        if known_only and key not in base:
            raise ConfigError(f"unknown config key '{where}'")
        if isinstance(out.get(key), dict):
            if not isinstance(value, Mapping):
                if known_only:
                    raise ConfigError(f"config key '{where}' must be a table")
                out[key] = value
            else:
                out[key] = merge_tables(out[key], value, known_only=known_only, path=where)
        else:
            out[key] = dict(value) if isinstance(value, Mapping) else value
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
    merged = merge_tables(default_table(), user, known_only=True)
    try:
        cfg = msgspec.convert(merged, Config)
    except msgspec.ValidationError as exc:
        raise ConfigError(_explain(exc, merged)) from exc
    _require_finite(merged)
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


def _key_of(path: str) -> str:
    """Return the dotted key of a msgspec error path (``$.mpc.N`` -> ``mpc.N``,
    ``$.cost.Q[2]`` -> ``cost.Q[2]``)."""
    return path[2:] if path.startswith("$.") else path.lstrip("$")


def _value_at(table: dict[str, Any], key: str) -> Any:
    """Return the value at the dotted ``key`` (with ``[i]`` indices) of ``table``, or None."""
    node: Any = table
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
        try:
            node = node[int(part[1:-1])] if part.startswith("[") else node[part]
        except (KeyError, IndexError, TypeError, ValueError):
            return None
    return node


def _range_of(key: str) -> str | None:
    """Return the range that the msgspec constraints of ``key`` (dotted, with ``[i]``
    indices) state, as ``in (0, 1)``, ``>= 2`` or ``4 entries``; None if it has none."""
    info: Any = msgspec.inspect.type_info(Config)
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
        if part.startswith("["):
            info = getattr(info, "item_type", None)
        else:
            fields = {f.name: f.type for f in getattr(info, "fields", ())}
            info = fields.get(part)
        if info is None:
            return None
    if isinstance(info, msgspec.inspect.ListType):
        lo, hi = info.min_length, info.max_length
        if lo is not None and lo == hi:
            return f"{lo} entries"
        return f"at least {lo} entries" if lo is not None else f"at most {hi} entries"
    lower: tuple[str, str] | None = None  # (interval's end, one-sided text)
    upper: tuple[str, str] | None = None
    if (v := getattr(info, "gt", None)) is not None:
        lower = (f"({v:g}", f"> {v:g}")
    if (v := getattr(info, "ge", None)) is not None:
        lower = (f"[{v:g}", f">= {v:g}")
    if (v := getattr(info, "lt", None)) is not None:
        upper = (f"{v:g})", f"< {v:g}")
    if (v := getattr(info, "le", None)) is not None:
        upper = (f"{v:g}]", f"<= {v:g}")
    if lower and upper:
        return f"in {lower[0]}, {upper[0]}"
    one = lower or upper
    return one[1] if one else None


def _explain(exc: msgspec.ValidationError, table: dict[str, Any]) -> str:
    """Return the message of a refused table: a value outside its key's range as
    ``'trigger.sigma' must be in (0, 1), got 2.0``, a list of the wrong length as
    ``'cost.Q' must have 4 entries, got 3``; anything else (a wrong type) as msgspec says
    it, with the key's path (``invalid config: Expected `int`, got `str` - at `$.mpc.N```)."""
    text = str(exc)
    m = re.fullmatch(r"Expected `\w+` (of length )?[<>]=? ?\S+ - at `(\$\S*)`", text)
    if m is None:
        return f"invalid config: {text}"
    key = _key_of(m.group(2))
    got = _value_at(table, key)
    if m.group(1):
        n = len(got) if isinstance(got, list) else got
        return f"'{key}' must have {_range_of(key)}, got {n!r}"
    return f"'{key}' must be {_range_of(key)}, got {got!r}"


def _require_finite(node: Any, key: str = "") -> None:
    """Refuse a NaN or infinite float anywhere in the table ``node`` (TOML can write both;
    no key of seaservo takes them), naming its key."""
    if isinstance(node, dict):
        for k, v in node.items():
            _require_finite(v, f"{key}.{k}" if key else k)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _require_finite(v, f"{key}[{i}]")
    elif isinstance(node, float):
        _require(math.isfinite(node), f"'{key}' must be finite, got {node}")


def validate(cfg: Config) -> None:
    """Check what no single key's range states (those are msgspec constraints on the
    fields, checked when the table is converted): the keys that depend on each other, the
    formats of URLs, names and endpoints, and the feasibility of the initial and desired
    states and of the horizon.

    Raises ConfigError naming the key, or the constraint of (8a)-(8c) / (9) that fails.
    """
    _validate_mavlink(cfg)
    _validate_disturbance(cfg)
    _validate_bus(cfg.bus)
    _validate_vision(cfg)
    _validate_services(cfg)
    _validate_trigger(cfg.trigger)
    _validate_horizon(cfg)
    batch_s = cfg.actuator.command_batch * cfg.scenario.dt
    _require(
        batch_s < cfg.planner.join_wait_s,
        f"'actuator.command_batch' = {cfg.actuator.command_batch} steps last {batch_s:g} s, "
        f"not less than 'planner.join_wait_s' = {cfg.planner.join_wait_s:g} s: a planner "
        "that starts while a mission flies would not hear the actuator's step clock",
    )
    sc = cfg.scenario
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


def _validate_mavlink(cfg: Config) -> None:
    """Check the [mavlink] and [vehicle] keys that depend on each other or on the input
    box (9); raise ConfigError naming the key."""
    mv, vh = cfg.mavlink, cfg.vehicle
    _validate_identity(mv)
    for i, url in enumerate(vh.extra_urls):
        _require(
            re.fullmatch(r"(udpin|udpout|tcp|tcpin):[^:]+:\d{1,5}", url) is not None,
            f"'vehicle.extra_urls[{i}]' = {url!r} must be 'scheme:host:port'",
        )
    _require(
        mv.setpoint_refresh_s < vh.guided_timeout_s,
        "'mavlink.setpoint_refresh_s' must be below 'vehicle.guided_timeout_s' (3 s on ArduSub)",
    )
    _require(
        mv.setpoint_refresh_s <= mv.command_timeout_s,
        "'mavlink.setpoint_refresh_s' must not exceed 'mavlink.command_timeout_s'",
    )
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


def _validate_disturbance(cfg: Config) -> None:
    """Check the current's means against its bound and the scheduled changes."""
    d = cfg.disturbance
    _require(
        d.current_mean <= d.current_bar,
        "'disturbance.current_mean' exceeds its bound 'disturbance.current_bar'",
    )
    for change in cfg.simplant.current_changes:
        _require(
            change[1] <= d.current_bar,
            f"'simplant.current_changes' entry {change}: the mean exceeds its bound"
            " 'disturbance.current_bar'",
        )
    for step in d.current_steps:
        _require(
            step[0] >= 0, f"'disturbance.current_steps': {step} must be [t_s >= 0, change_mps]"
        )
    for w in cfg.simplant.occlusions:
        _require(
            w[0] < w[1],
            f"'simplant.occlusions': window {w} must be [t_start, t_end] with t_start < t_end",
        )


def _validate_trigger(tr: Trigger) -> None:
    """Refuse ``trigger.promise_scales`` that are not strictly decreasing (each is tried
    only when the larger ones certified nothing)."""
    sc = tr.promise_scales
    _require(
        all(a > b for a, b in itertools.pairwise(sc)),
        f"'trigger.promise_scales' must be strictly decreasing, got {sc}",
    )


def _validate_horizon(cfg: Config) -> None:
    """Refuse a horizon whose tightened set X_N leaves x_d outside even with an exact
    measurement and estimate (docs/math.md section 8.2): the terminal state could never be
    at x_d. The floor of rho_N is the sway, the current's drift, the surge's heading error
    and the lag allowance over N steps; without the estimate (``mpc.disturbance_model =
    "none"``) also the whole current bound at every step."""
    d, N, dt = cfg.disturbance, cfg.mpc.N, cfg.scenario.dt
    base = np.zeros((N + 1, 4))
    if cfg.mpc.disturbance_model == "none":
        base[:, 0] = np.arange(N + 1) * d.current_bar * dt
    box = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
    rho, dpsi = tightening(base, np.zeros(3), dt=dt, sway=d.sway_bar * dt,
                           drift=d.current_rate_bar * dt * dt,
                           tau=cfg.limits.thrust_tau_s, box=box)  # fmt: skip
    geo = FovGeometry.from_config(cfg)
    xd = [float(v) for v in cfg.scenario.x_d]
    vals = state_constraints(xd, geo, float(rho[-1]), np, float(dpsi[-1]))
    worst = int(np.argmin(vals))
    if vals[worst] < 0:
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
    """Check the ``[bus]`` section: names usable in key expressions, distinct ports,
    endpoints, a client's way to a router, the Zenoh file."""
    _require(
        _ZENOH_NAME.fullmatch(bus.vehicle_id) is not None,
        f"'bus.vehicle_id' must be 1-64 of [A-Za-z0-9_-], got {bus.vehicle_id!r}",
    )
    ports = {
        name: getattr(bus.ports, name) for name in ("simplant", "vision", "planner", "actuator")
    }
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


#: Markers in each supported dictionary (ids are 0 .. n-1) and bits per side.
MARKER_DICTIONARIES: dict[str, tuple[int, int]] = {
    "DICT_4X4_50": (50, 4),
    "DICT_4X4_100": (100, 4),
    "DICT_5X5_50": (50, 5),
    "DICT_6X6_50": (50, 6),
    "DICT_APRILTAG_36h11": (587, 6),
}


def _validate_vision(cfg: Config) -> None:
    """Check the ``[target]`` layout, ``[water]``'s black and white levels, the camera
    source's format and the calibration file."""
    cam, tgt, wat, vis = cfg.camera, cfg.target, cfg.water, cfg.vision
    _require(
        math.isclose(tgt.y_T, tgt.z_T, rel_tol=1e-9),
        f"'target.y_T' ({tgt.y_T}) and 'target.z_T' ({tgt.z_T}) must be equal (square marker)",
    )
    n_ids, _ = MARKER_DICTIONARIES[tgt.dictionary]
    _require(
        tgt.marker_id < n_ids,
        f"'target.marker_id' must be in [0, {n_ids - 1}] for {tgt.dictionary}, got {tgt.marker_id}",
    )
    _require(
        wat.black < wat.white,
        f"'water.black' < 'water.white' must hold in [0, 1], got {wat.black}, {wat.white}",
    )
    rtp = re.fullmatch(r"rtp://[^:/\s]+:(\d{1,5})/?", vis.source)
    _require(
        vis.source == "sim"
        or (vis.source.startswith("device:") and len(vis.source) > 7)
        or (vis.source.startswith("file:") and len(vis.source) > 5)
        or (vis.source.startswith("sdp:") and len(vis.source) > 4)
        or re.fullmatch(r"rtsps?://[^/\s]+(/\S*)?", vis.source) is not None
        or (rtp is not None and 0 < int(rtp.group(1)) < 65536),
        f"'vision.source' = {vis.source!r}: use 'sim', 'device:N', 'file:PATH', "
        "'rtsp://HOST[:PORT]/PATH', 'rtp://HOST:PORT' or 'sdp:PATH'",
    )
    _require(
        vis.fast_threshold_window_px == 0 or vis.fast_threshold_window_px >= 3,
        "'vision.fast_threshold_window_px' must be 0 (off) or at least 3 (OpenCV's smallest "
        f"adaptive-threshold window), got {vis.fast_threshold_window_px}",
    )
    lead = cfg.planner.wake_lead_s
    _require(
        vis.predecode_lead_s == 0.0 or lead < vis.predecode_lead_s <= 1.0,
        f"'vision.predecode_lead_s' must be 0 (off) or in (planner.wake_lead_s = {lead:g}, 1] s, "
        f"got {vis.predecode_lead_s}",
    )
    if cam.calibration_file:
        _validate_calibration(cfg)


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """Return (host, port) of ``"HOST:PORT"`` (port in 1..65535); raise ValueError naming
    ``what``."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what} {text!r} must be HOST:PORT")
    return host, int(port)


def _host_port_ok(text: str) -> bool:
    """Return whether ``text`` is HOST:PORT with a port in 1..65535 (:func:`parse_hostport`)."""
    try:
        parse_hostport(text, "")
    except ValueError:
        return False
    return True


def _validate_services(cfg: Config) -> None:
    """Check the simulated camera's stream, the camera stream the recorder shows, the
    stream's backoff, and [deploy]: role lists, the identity and its certificates."""
    sp, dep = cfg.simplant, cfg.deploy
    for entry in sp.stream_rtp:
        _require(_host_port_ok(entry), f"'simplant.stream_rtp' entry {entry!r} must be HOST:PORT")
    _require(
        not sp.stream_rtsp or _host_port_ok(sp.stream_rtsp.partition("/")[0]),
        f"'simplant.stream_rtsp' = {sp.stream_rtsp!r} must be HOST:PORT/PATH",
    )
    _require(
        sp.camera_output != "stream" or bool(sp.stream_rtp or sp.stream_rtsp),
        "'simplant.camera_output' = 'stream' needs 'simplant.stream_rtp' or 'stream_rtsp'",
    )
    rec = cfg.recorder.camera_stream
    _require(
        not rec or rec.startswith(("rtsp://", "rtsps://", "rtp://", "sdp:")),
        f"'recorder.camera_stream' = {rec!r}: use rtsp://..., rtp://HOST:PORT or sdp:PATH",
    )
    _require(
        cfg.stream.reconnect_min_s <= cfg.stream.reconnect_max_s,
        "'stream.reconnect_min_s' exceeds 'stream.reconnect_max_s'",
    )
    for role in ("vehicle", "topside", "sim"):
        names = getattr(dep.roles, role)
        for name in names:
            _require(
                _ZENOH_NAME.fullmatch(name) is not None,
                f"'deploy.roles.{role}': {name!r} is not a service name",
            )
        _require(
            len(set(names)) == len(names),
            f"'deploy.roles.{role}' lists a service twice: {names}",
        )
    _require(
        not dep.identity or re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", dep.identity) is not None,
        f"'deploy.identity' {dep.identity!r} must be 1-64 of [A-Za-z0-9_.-]",
    )
    _require(
        bool(dep.identity) == bool(dep.certs_dir),
        "'deploy.identity' and 'deploy.certs_dir' must be set together",
    )
    _require(
        bool(dep.zenoh_log.strip()),
        "'deploy.zenoh_log' is empty (a Rust log filter such as 'warn')",
    )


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
