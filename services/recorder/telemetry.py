"""The map from seaservo messages to Rerun entities: one place, used by every logger.

Owns the entity layout of a seaservo recording, its timelines and its blueprint. The
topside recorder (``python -m services.recorder``) feeds it what it receives over Zenoh;
the one-process ``seaservo sim`` feeds it messages built from its step loop
(:class:`SimTelemetry`); both therefore write the same entities. Nothing here imports
Zenoh, and no vehicle-side service imports this module (nor Rerun).

Timelines: ``step`` (sequence, the control step ``k`` a message refers to; a plan is
logged at its ``k_start``, a frame at its exposure step) and ``wall`` (timestamp, the
message's monotonic ``stamp`` mapped to the wall clock of the logging host).

Entities (frames: the target frame G of docs/math.md, x = chi toward the target's face,
y starboard, z down; metres and radians):

===================================  ===============  ========================================
entity                               archetype        rows
===================================  ===============  ========================================
world                                ViewCoordinates  static (FRD: chi, y, z of G)
world/target, world/target/marker    Boxes3D, Lines   static: plate and marker border in G
world/x_d                            Points3D         static: the desired position
world/vehicle                        Transform3D      one per Truth (true pose in G)
world/vehicle/body                   Boxes3D          static
world/vehicle/camera                 Transform3D+     static: mount and pinhole (frustum)
                                     Pinhole
world/vehicle/camera/image           EncodedImage     one per Frame (JPEG)
world/vehicle/camera/projected_true  LineStrips2D     one per Truth: target projected, px
world/vehicle/camera/projected_est   LineStrips2D     one per ok Estimate: target projected
world/vehicle/camera/corners         Points2D         one per detected estimate with corners
world/path/true                      LineStrips3D     one per Truth: the path so far
world/estimate                       Transform3D      one per ok Estimate
world/plan                           LineStrips3D     one per Plan: predicted positions,
                                     + AnyValues      with plan_id, k_start, d_i, status...
plots/state/<chi|y|z|psi>/true       Scalars          one per Truth
plots/state/<chi|y|z|psi>/estimate   Scalars          one per ok Estimate
plots/fov/<8a_1|...|psi_2>           Scalars          one per Truth: g_i(x) >= 0 (m, m^2, rad)
plots/inputs/<u|w|r>/command         Scalars          one per Command (sent over MAVLink)
plots/inputs/<u|w|r>/min, max        Scalars          one per Command: the box (9)
plots/trigger/d_i                    Scalars          one per Plan, at k_start (the instant)
plots/solver/solve_ms, J             Scalars          one per Plan
plots/power/<vision|camera>          Scalars          one per PowerCommand: 1 awake, 0 asleep
plots/vision/reproj_px               Scalars          one per ok Estimate
mavlink/commands                     TextLog          one per Command
events/planner, events/vision        TextLog          one per Plan / failed Estimate
health/<service>, vehicle/status     AnyValues        one per Health / VehicleStatus
config                               TextDocument     static: the run's Config as JSON
===================================  ===============  ========================================
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from common.config import Config
from common.constraints import CONSTRAINT_NAMES, FovGeometry, state_constraints
from common.messages import (
    Command,
    Estimate,
    Frame,
    Health,
    Message,
    Plan,
    PowerCommand,
    Truth,
    VehicleStatus,
)
from common.optics import R_BC, Intrinsics, project_points, rotation_G_from_body
from common.target import TargetLayout

__all__ = [
    "APPLICATION_ID",
    "ENTITY",
    "INPUT_NAMES",
    "STATE_NAMES",
    "Telemetry",
    "blueprint",
    "fov_entity",
    "input_entity",
    "jpeg_of",
    "open_stream",
    "power_entity",
    "state_entity",
]

FloatArray = npt.NDArray[np.float64]

APPLICATION_ID = "seaservo"
STATE_NAMES = ("chi", "y", "z", "psi")
INPUT_NAMES = ("u", "w", "r")
#: JPEG quality of the logged camera frames (0-100)
JPEG_QUALITY = 70

#: The entity paths whose row counts the tests and the plots read back.
ENTITY: dict[str, str] = {
    "vehicle": "world/vehicle",
    "camera": "world/vehicle/camera",
    "image": "world/vehicle/camera/image",
    "projected_true": "world/vehicle/camera/projected_true",
    "projected_est": "world/vehicle/camera/projected_est",
    "corners": "world/vehicle/camera/corners",
    "path": "world/path/true",
    "estimate": "world/estimate",
    "plan": "world/plan",
    "d_i": "plots/trigger/d_i",
    "solve_ms": "plots/solver/solve_ms",
    "J": "plots/solver/J",
    "reproj_px": "plots/vision/reproj_px",
    "mavlink": "mavlink/commands",
    "events_planner": "events/planner",
    "events_vision": "events/vision",
    "status": "vehicle/status",
    "config": "config",
}

_TRUE_COLOR = (40, 160, 255)
_EST_COLOR = (255, 140, 0)
_PLAN_COLOR = (60, 220, 90)
#: Body box drawn for the vehicle (half sizes, m, body frame; about half a BlueROV2)
_BODY_HALF = (0.12, 0.09, 0.07)


def state_entity(name: str, source: str) -> str:
    """Return the entity of state component ``name`` from ``source`` ("true", "estimate")."""
    return f"plots/state/{name}/{source}"


def fov_entity(name: str) -> str:
    """Return the entity of the constraint margin ``name`` (one of CONSTRAINT_NAMES)."""
    return f"plots/fov/{name}"


def input_entity(name: str, series: str = "command") -> str:
    """Return the entity of input ``name`` (u, w, r): "command", "min" or "max"."""
    return f"plots/inputs/{name}/{series}"


def power_entity(target: str) -> str:
    """Return the entity of the power state of ``target`` ("vision", "camera")."""
    return f"plots/power/{target}"


def jpeg_of(frame: Frame, quality: int = JPEG_QUALITY) -> tuple[bytes, str]:
    """Return ``(bytes, media type)`` of ``frame`` compressed for the recording.

    Raw ``bgr8`` / ``gray8`` frames are JPEG-encoded at ``quality``; ``jpeg`` and ``png``
    payloads are kept as they are.
    """
    if frame.encoding == "jpeg":
        return bytes(frame.data), "image/jpeg"
    if frame.encoding == "png":
        return bytes(frame.data), "image/png"
    import cv2

    channels = 3 if frame.encoding == "bgr8" else 1
    shape = (frame.height, frame.width, channels) if channels == 3 else (frame.height, frame.width)
    image = np.frombuffer(frame.data, dtype=np.uint8).reshape(shape)
    ok, buf = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("JPEG encoding failed")
    return buf.tobytes(), "image/jpeg"


def blueprint() -> rrb.Blueprint:
    """Return the viewer layout of a seaservo recording (sent with it).

    Left: the 3-D scene in G (target, true and estimated vehicle, camera frustum, plan)
    over the camera image with the projected target. Right: states against estimates,
    inputs against their bounds, FOV margins, triggers / solve time / power, text logs.
    """
    states = [
        rrb.TimeSeriesView(origin=f"plots/state/{n}", name=f"{n} true / estimate")
        for n in STATE_NAMES
    ]
    inputs = [
        rrb.TimeSeriesView(origin=f"plots/inputs/{n}", name=f"{n} sent, bounds (9)")
        for n in INPUT_NAMES
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="G: target, vehicle, plan"),
                rrb.Spatial2DView(origin=ENTITY["camera"], name="camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Grid(*states, grid_columns=2),
                rrb.Horizontal(*inputs),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="plots/fov", name="FOV margins g(x) >= 0"),
                    rrb.TimeSeriesView(origin="plots/trigger", name="triggers: d_i"),
                    rrb.TimeSeriesView(origin="plots/solver", name="solve ms, J"),
                    rrb.TimeSeriesView(origin="plots/power", name="power (1 awake)"),
                ),
                rrb.Tabs(
                    rrb.TextLogView(origin="mavlink", name="MAVLink commands"),
                    rrb.TextLogView(origin="events", name="planner / vision events"),
                ),
                row_shares=[4, 2, 2, 1],
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="step", expanded=False),
        collapse_panels=True,
    )


def open_stream(
    rrd: str | None, connect: str | None, *, recording_id: str | None = None
) -> rr.RecordingStream:
    """Return a RecordingStream writing to the file ``rrd`` and/or streaming to ``connect``.

    ``connect`` is a viewer's gRPC URL (``rerun+http://127.0.0.1:9876/proxy``). The
    blueprint is sent with the recording. Application id "seaservo"; ``recording_id``
    lets several loggers join one recording.
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    sinks: list[Any] = []
    if rrd is not None:
        sinks.append(rr.FileSink(str(rrd)))
    if connect is not None:
        sinks.append(rr.GrpcSink(connect))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint())
    return rec


class Telemetry:
    """Logs seaservo messages into one Rerun recording (see the module table).

    ``log(msg)`` dispatches on the message type; ``logged`` counts the messages logged
    per type name. Not thread-safe: call from one thread.
    """

    def __init__(self, cfg: Config, rec: rr.RecordingStream) -> None:
        self.cfg = cfg
        self.rec = rec
        self.geo = FovGeometry.from_config(cfg)
        self.intr = Intrinsics.from_config(cfg)
        self.mount = np.asarray(cfg.camera.mount_xyz_m, dtype=float)
        self.layout = TargetLayout.from_config(cfg)
        self.bounds = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
        self.wall_offset = time.time() - time.monotonic()
        self.logged: Counter[str] = Counter()
        self._path: list[list[float]] = []
        self._static()

    # -- static scene --------------------------------------------------------------

    def _static(self) -> None:
        """Log the config, the axes of G, the target, x_d, the vehicle body and camera."""
        rec = self.rec
        rec.log(
            ENTITY["config"],
            rr.TextDocument(msgspec.json.encode(self.cfg).decode(), media_type="text/plain"),
            static=True,
        )
        rec.log("world", rr.ViewCoordinates.FRD, static=True)
        plate = self.layout.plate_half_m
        rec.log(
            "world/target",
            rr.Boxes3D(
                centers=[[0.002, 0.0, 0.0]],
                half_sizes=[[0.002, plate, plate]],
                colors=[(235, 235, 235)],
                fill_mode="solid",
                labels=["target"],
            ),
            static=True,
        )
        border = self.layout.corners_G()
        rec.log(
            "world/target/marker",
            rr.LineStrips3D([np.vstack([border, border[:1]])], colors=[(20, 20, 20)]),
            static=True,
        )
        rec.log(
            "world/x_d",
            rr.Points3D([self.cfg.scenario.x_d[:3]], radii=0.02, labels=["x_d"]),
            static=True,
        )
        rec.log(
            "world/vehicle/body",
            rr.Boxes3D(half_sizes=[_BODY_HALF], colors=[(*_TRUE_COLOR, 60)], labels=["true"]),
            static=True,
        )
        rec.log(
            "world/estimate/body",
            rr.Boxes3D(half_sizes=[_BODY_HALF], colors=[(*_EST_COLOR, 60)], labels=["estimate"]),
            static=True,
        )
        rec.log(
            ENTITY["camera"],
            rr.Transform3D(translation=self.mount, mat3x3=R_BC),
            rr.Pinhole(
                image_from_camera=self.intr.K,
                resolution=[self.intr.width, self.intr.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.3,
            ),
            static=True,
        )
        for name in INPUT_NAMES:
            rec.log(
                input_entity(name, "min"),
                rr.SeriesLines(colors=[(220, 60, 60)], names=[f"-{name}_bar"]),
                static=True,
            )
            rec.log(
                input_entity(name, "max"),
                rr.SeriesLines(colors=[(220, 60, 60)], names=[f"+{name}_bar"]),
                static=True,
            )
        for name in STATE_NAMES:
            rec.log(
                state_entity(name, "true"),
                rr.SeriesLines(colors=[_TRUE_COLOR], names=["true"]),
                static=True,
            )
            rec.log(
                state_entity(name, "estimate"),
                rr.SeriesPoints(colors=[_EST_COLOR], names=["estimate"], marker_sizes=[2.0]),
                static=True,
            )
        for name in ("d_i", "solve_ms", "J"):
            rec.log(ENTITY[name], rr.SeriesPoints(names=[name], marker_sizes=[2.5]), static=True)

    # -- timelines -----------------------------------------------------------------

    def _at(self, k: int, stamp: float) -> None:
        """Set the timelines: ``step`` = k, ``wall`` = the monotonic ``stamp`` as wall time."""
        self.rec.set_time("step", sequence=int(k))
        self.rec.set_time("wall", timestamp=stamp + self.wall_offset)

    # -- messages ------------------------------------------------------------------

    def log(self, msg: Message, *, corners_px: Any = None) -> None:
        """Log one message (any seaservo type); count it in ``logged`` by type name.

        ``corners_px`` (4 x (u, v), px): the detected corners of an Estimate, when known.
        """
        match msg:
            case Truth():
                self.truth(msg)
            case Estimate():
                self.estimate(msg, corners_px)
            case Plan():
                self.plan(msg)
            case Command():
                self.command(msg)
            case PowerCommand():
                self.power(msg)
            case Frame():
                self.frame(msg)
            case Health():
                self.health(msg)
            case VehicleStatus():
                self.status(msg)
            case _:
                return
        self.logged[type(msg).__name__] += 1

    def _projected(self, x: list[float] | FloatArray) -> list[FloatArray]:
        """Return the marker border projected from state ``x`` (px), [] if behind the camera."""
        border = self.layout.corners_G()
        uv, depth = project_points(x, border, self.intr, self.mount)
        if np.any(depth <= 0.0):
            return []
        return [np.vstack([uv, uv[:1]])]

    def truth(self, m: Truth) -> None:
        """True pose in G, its path, its state components and the FOV margins g_i(x)."""
        rec, x = self.rec, m.state
        self._at(m.k, m.stamp)
        rec.log(
            ENTITY["vehicle"],
            rr.Transform3D(translation=x[:3], mat3x3=rotation_G_from_body(x[3])),
        )
        self._path.append(list(x[:3]))
        rec.log(ENTITY["path"], rr.LineStrips3D([self._path], colors=[_TRUE_COLOR]))
        for name, value in zip(STATE_NAMES, x, strict=True):
            rec.log(state_entity(name, "true"), rr.Scalars(value))
        margins = state_constraints(list(x), self.geo)
        for name, g in zip(CONSTRAINT_NAMES, margins, strict=True):
            rec.log(fov_entity(name), rr.Scalars(float(g)))
        rec.log(
            ENTITY["projected_true"],
            rr.LineStrips2D(self._projected(x), colors=[_TRUE_COLOR]),
        )

    def estimate(self, m: Estimate, corners_px: Any = None) -> None:
        """Estimated pose in G and its components, or the reason there is none."""
        rec = self.rec
        self._at(m.k, m.frame_stamp if m.frame_stamp > 0 else m.stamp)
        if not m.ok:
            rec.log(
                ENTITY["events_vision"],
                rr.TextLog(f"k={m.k}: no estimate ({m.reason})", level=rr.TextLogLevel.WARN),
            )
            return
        x = m.state
        rec.log(
            ENTITY["estimate"],
            rr.Transform3D(translation=x[:3], mat3x3=rotation_G_from_body(x[3])),
        )
        for name, value in zip(STATE_NAMES, x, strict=True):
            rec.log(state_entity(name, "estimate"), rr.Scalars(value))
        rec.log(ENTITY["reproj_px"], rr.Scalars(m.reproj_px))
        rec.log(ENTITY["projected_est"], rr.LineStrips2D(self._projected(x), colors=[_EST_COLOR]))
        if corners_px is not None and len(corners_px):
            rec.log(
                ENTITY["corners"],
                rr.Points2D(np.asarray(corners_px, dtype=float), radii=3.0, colors=[_EST_COLOR]),
            )

    def plan(self, m: Plan) -> None:
        """The predicted trajectory, d_i at the trigger instant, solve time and cost."""
        rec = self.rec
        self._at(m.k_start, m.stamp)
        strips = [[s[:3] for s in m.states]] if m.states else []
        rec.log(
            ENTITY["plan"],
            rr.LineStrips3D(strips, colors=[_PLAN_COLOR]),
            rr.AnyValues(
                plan_id=m.plan_id,
                k=m.k,
                k_start=m.k_start,
                d_i=m.d_i,
                status=m.status,
                J=m.J,
                solve_ms=m.solve_ms,
                controls=[v for c in m.controls for v in c],
                states=[v for s in m.states for v in s],
            ),
        )
        rec.log(ENTITY["d_i"], rr.Scalars(m.d_i))
        rec.log(ENTITY["solve_ms"], rr.Scalars(m.solve_ms))
        rec.log(ENTITY["J"], rr.Scalars(m.J))
        level = rr.TextLogLevel.INFO if m.status == "optimal" else rr.TextLogLevel.WARN
        rec.log(
            ENTITY["events_planner"],
            rr.TextLog(
                f"plan {m.plan_id} at k={m.k_start} (measured k={m.k}): d_i={m.d_i}, "
                f"{m.status}, J={m.J:.4g}, {m.solve_ms:.2f} ms",
                level=level,
            ),
        )

    def command(self, m: Command) -> None:
        """The velocity the actuator sent over MAVLink at step k, with the box (9)."""
        rec = self.rec
        self._at(m.k, m.stamp)
        for name, value, bound in zip(INPUT_NAMES, (m.u, m.w, m.r), self.bounds, strict=True):
            rec.log(input_entity(name), rr.Scalars(value))
            rec.log(input_entity(name, "min"), rr.Scalars(-bound))
            rec.log(input_entity(name, "max"), rr.Scalars(bound))
        level = rr.TextLogLevel.WARN if m.neutral else rr.TextLogLevel.INFO
        rec.log(
            ENTITY["mavlink"],
            rr.TextLog(
                f"k={m.k} {m.mode}: u={m.u:+.3f} w={m.w:+.3f} r={m.r:+.3f}"
                f" plan={m.plan_id} ({m.reason})",
                level=level,
            ),
        )

    def power(self, m: PowerCommand) -> None:
        """The power state asked of vision (by the planner) or of the camera (by vision)."""
        self._at(m.k, m.stamp)
        self.rec.log(power_entity(m.target), rr.Scalars(1.0 if m.state == "awake" else 0.0))

    def frame(self, m: Frame) -> None:
        """The camera image, compressed (JPEG), at its exposure step and time."""
        data, media = jpeg_of(m)
        self._at(m.k, m.camera_stamp)
        self.rec.log(ENTITY["image"], rr.EncodedImage(contents=data, media_type=media))

    def health(self, m: Health) -> None:
        """A service's health: state, counters and alarms."""
        self._at(m.k, m.stamp)
        counters: dict[str, Any] = dict(m.counters)
        self.rec.log(
            f"health/{m.service}",
            rr.AnyValues(state=m.state, alarms=", ".join(m.alarms) or "-"),
            rr.AnyValues(**counters),
        )

    def status(self, m: VehicleStatus) -> None:
        """The vehicle's status as the actuator sees it over MAVLink."""
        self._at(m.k, m.stamp)
        self.rec.log(
            ENTITY["status"],
            rr.AnyValues(
                armed=m.armed,
                mode=m.mode,
                link_ok=m.link_ok,
                depth=m.depth,
                heartbeat_age_s=m.heartbeat_age_s,
            ),
        )

    def close(self) -> None:
        """Flush everything logged so far to the sinks and disconnect them."""
        self.rec.flush()
        self.rec.disconnect()
