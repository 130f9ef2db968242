"""The map from seaservo messages to Rerun entities: one place, used by every logger.

Owns the entity layout of a seaservo recording, its timelines and its blueprint. The
topside recorder (``python -m services.recorder``) feeds it what it receives over Zenoh;
the one-process ``seaservo sim`` feeds it messages built from its step loop
(:class:`SimTelemetry`); both therefore write the same entities. Nothing here imports
Zenoh, and no vehicle-side service imports this module (nor Rerun).

Timelines: ``step`` (sequence, the control step ``k`` a message refers to; a plan is
logged at its ``k_start``, a frame at its exposure step) and ``wall`` (timestamp, the
message's monotonic ``stamp`` mapped to the wall clock of the logging host).

Size: a recording grows linearly with the mission. Into a file, the scalar series are
buffered per entity and sent every :data:`FILE_FLUSH_S` s as columns (``send_columns``),
sorted by step, one chunk per entity and flush; everything else goes through Rerun's
batcher with the same tick (:func:`file_batcher`), so that a chunk holds the rows of many
steps instead of one. The true path is logged as the segment of each step, not the whole
path again (the blueprint shows the segments up to the time cursor). At a clean close the
file is compacted by Rerun's own ``rerun rrd optimize`` (:func:`compact_recording`: one
chunk per entity where it fits), so that a recording of any length reads as optimized.
With ``recorder.part_s`` the file is written in parts (:meth:`Streams.rotate`: Rerun's
file sink keeps an index of every chunk until it closes a file), merged into the one file
at that close; a recorder that is killed leaves the file and its parts as written (open
them together), every chunk in them. A live viewer
gets its own stream with Rerun's low-latency default (every row at once).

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
world/path/true                      LineStrips3D     one per Truth after the first: the segment
                                                      from the previous position (shown up to
                                                      the cursor: the path so far)
world/estimate                       Transform3D      one per ok Estimate
world/plan                           LineStrips3D     one per Plan: predicted positions,
                                     + AnyValues      with plan_id, k_start, d_i, status...
plots/state/<chi|y|z|psi>/true       Scalars          one per Truth
plots/state/<chi|y|z|psi>/estimate   Scalars          one per ok Estimate
plots/fov                            Scalars (7)      one per Truth: g_i(x) >= 0 (m, m^2, rad),
                                                      one series per constraint (8a_1..psi_2)
plots/inputs/<u|w|r>                 Scalars (3)      one per Command: what was sent over MAVLink,
                                                      then the box (9): -bar, +bar
plots/trigger/d_i                    Scalars          one per Plan, at k_start (the instant)
plots/solver/solve_ms, J             Scalars          one per Plan
plots/power/<vision|camera>          Scalars          one per PowerCommand: 1 awake, 0 asleep
plots/vision/reproj_px               Scalars          one per ok Estimate
plots/vehicle/depth                  Scalars          one per VehicleStatus: depth, m (down)
plots/vehicle/attitude/<roll|...>    Scalars          one per VehicleStatus: roll, pitch, yaw, rad
plots/vehicle/battery_v              Scalars          one per VehicleStatus that knows it, V
plots/cpu/<service>                  Scalars          one per Health after a service's first:
                                                      its CPU, % of one core (counter cpu_ms)
mavlink/commands                     TextLog          one per Command
events/planner, events/vision        TextLog          one per Plan / failed Estimate
health/<service>                     AnyValues        state and alarms per Health; the counters
                                                      every HEALTH_COUNTERS_S s per service (and
                                                      at a change of state or alarms), as two
                                                      lists: counter_names, counter_values
vehicle/status                       AnyValues        one per VehicleStatus
config                               TextDocument     static: the run's Config as JSON
===================================  ===============  ========================================
"""

from __future__ import annotations

import glob
import logging
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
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
    Commands,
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
    "ATTITUDE_NAMES",
    "ENTITY",
    "FILE_FLUSH_S",
    "INPUT_NAMES",
    "STATE_NAMES",
    "Streams",
    "Telemetry",
    "attitude_entity",
    "blueprint",
    "compact_recording",
    "cpu_entity",
    "file_batcher",
    "input_entity",
    "jpeg_of",
    "open_stream",
    "part_path",
    "power_entity",
    "recording_files",
    "rerun_executable",
    "state_entity",
]

log = logging.getLogger("seaservo.telemetry")

FloatArray = npt.NDArray[np.float64]

APPLICATION_ID = "seaservo"
STATE_NAMES = ("chi", "y", "z", "psi")
INPUT_NAMES = ("u", "w", "r")
ATTITUDE_NAMES = ("roll", "pitch", "yaw")
#: Seconds between the chunks of one entity in a recording file: the scalar columns and
#: Rerun's batcher are flushed this often (and at close). A longer tick makes fewer, larger
#: chunks (each chunk costs about 1 KiB of schema); a recorder killed with SIGKILL loses at
#: most this much of its file. 30 s: a 60 s mission has ~3 chunks per entity.
FILE_FLUSH_S = 30.0
#: A chunk is cut earlier once this much is pending (the camera frames reach it first).
FILE_FLUSH_BYTES = 8 * 1024 * 1024
#: Seconds between two logged sets of a service's Health counters (its state and alarms are
#: logged with every Health): cumulative counts lose nothing at this resolution, and each
#: set is ~60 values.
HEALTH_COUNTERS_S = 5.0


def file_batcher(flush_s: float = FILE_FLUSH_S) -> rr.ChunkBatcherConfig:
    """Return Rerun's batcher settings for a recording file: a tick of ``flush_s`` s,
    :data:`FILE_FLUSH_BYTES` pending at most (rows unlimited; Rerun's default split of
    unsorted chunks stays)."""
    return rr.ChunkBatcherConfig(
        flush_tick=timedelta(seconds=flush_s), flush_num_bytes=FILE_FLUSH_BYTES
    )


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
    "fov": "plots/fov",
    "depth": "plots/vehicle/depth",
    "battery_v": "plots/vehicle/battery_v",
    "mavlink": "mavlink/commands",
    "events_planner": "events/planner",
    "events_vision": "events/vision",
    "status": "vehicle/status",
    "config": "config",
}

_TRUE_COLOR = (40, 160, 255)
_EST_COLOR = (255, 140, 0)
_PLAN_COLOR = (60, 220, 90)
_BOUND_COLOR = (220, 60, 60)
#: Body box drawn for the vehicle (half sizes, m, body frame; about half a BlueROV2)
_BODY_HALF = (0.12, 0.09, 0.07)


def state_entity(name: str, source: str) -> str:
    """Return the entity of state component ``name`` from ``source`` ("true", "estimate")."""
    return f"plots/state/{name}/{source}"


def input_entity(name: str) -> str:
    """Return the entity of input ``name`` (u, w, r): three series, the value sent, then
    the bounds -bar and +bar of the box (9)."""
    return f"plots/inputs/{name}"


def power_entity(target: str) -> str:
    """Return the entity of the power state of ``target`` ("vision", "camera")."""
    return f"plots/power/{target}"


def attitude_entity(name: str) -> str:
    """Return the entity of the vehicle's attitude angle ``name`` (roll, pitch, yaw)."""
    return f"plots/vehicle/attitude/{name}"


def cpu_entity(service: str) -> str:
    """Return the entity of ``service``'s CPU load (% of one core, from its Health)."""
    return f"plots/cpu/{service}"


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

    Left: the 3-D scene in G (target, true and estimated vehicle, camera frustum, plan,
    the true path up to the time cursor) over the camera image with the projected target.
    Right: states against estimates, inputs against their bounds, FOV margins, triggers /
    solve time / power, the vehicle's depth, attitude and battery, CPU per service, text logs.
    """
    states = [
        rrb.TimeSeriesView(origin=f"plots/state/{n}", name=f"{n} true / estimate")
        for n in STATE_NAMES
    ]
    inputs = [
        rrb.TimeSeriesView(origin=f"plots/inputs/{n}", name=f"{n} sent, bounds (9)")
        for n in INPUT_NAMES
    ]
    path_so_far = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                "step",
                start=rrb.TimeRangeBoundary.infinite(),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )
        ]
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    origin="world",
                    name="G: target, vehicle, plan",
                    overrides={ENTITY["path"]: path_so_far},
                ),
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
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin=ENTITY["depth"], name="depth, m"),
                    rrb.TimeSeriesView(origin="plots/vehicle/attitude", name="attitude, rad"),
                    rrb.TimeSeriesView(origin=ENTITY["battery_v"], name="battery, V"),
                    rrb.TimeSeriesView(origin="plots/cpu", name="CPU per service, %"),
                ),
                rrb.Tabs(
                    rrb.TextLogView(origin="mavlink", name="MAVLink commands"),
                    rrb.TextLogView(origin="events", name="planner / vision events"),
                ),
                row_shares=[4, 2, 2, 2, 1],
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="step", expanded=False),
        collapse_panels=True,
    )


def rerun_executable() -> str:
    """Return the ``rerun`` command next to this Python (the venv's) or on PATH."""
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    return shutil.which("rerun") or "rerun"


#: The name of part n >= 1 of a recording ``<stem><suffix>``: ``<stem>.part-NNN<suffix>``.
_PART_NAME = "{stem}.part-{n}{suffix}"


def part_path(rrd: str | Path, n: int) -> Path:
    """Return the file of part ``n`` >= 1 of the recording ``rrd`` (part 0 is ``rrd``
    itself): ``<stem>.part-NNN.rrd`` beside it."""
    path = Path(rrd)
    return path.with_name(_PART_NAME.format(stem=path.stem, n=f"{n:03d}", suffix=path.suffix))


def recording_files(rrd: str | Path) -> list[Path]:
    """Return the files of the recording ``rrd`` that exist: ``rrd`` and its parts
    (:func:`part_path`) in order, as a recorder leaves them while it runs or when killed."""
    path = Path(rrd)
    pattern = _PART_NAME.format(stem=glob.escape(path.stem), n="[0-9]" * 3, suffix=path.suffix)
    return [f for f in (path, *sorted(path.parent.glob(pattern))) if f.is_file()]


def compact_recording(
    rrd: str | Path, parts: Sequence[str | Path] = (), timeout_s: float = 120.0
) -> bool:
    """Compact the recording file ``rrd``, merged with its ``parts`` (the files written
    after it, :func:`part_path`), in place with ``rerun rrd optimize`` (written beside it,
    then renamed over it; the parts removed). Return True when compacted; False, with a
    warning logged, when the tool is missing or fails (the files are then left as they
    were: open them together in the viewer)."""
    path = Path(rrd)
    tmp = path.with_name(path.name + ".optimizing")
    argv = [rerun_executable(), "rrd", "optimize", str(path), *map(str, parts), "-o", str(tmp)]
    try:
        done = subprocess.run(
            argv, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s
        )
        if done.returncode != 0 or not tmp.is_file():
            raise RuntimeError(done.stderr.strip().splitlines()[-1:] or f"exit {done.returncode}")
        os.replace(tmp, path)
        for part in parts:
            Path(part).unlink(missing_ok=True)
        return True
    except (OSError, RuntimeError, subprocess.TimeoutExpired) as exc:
        log.warning("recording %s left uncompacted: %s", path, exc)
        tmp.unlink(missing_ok=True)
        return False


@dataclass
class Streams:
    """The Rerun streams of one recording: ``file`` writes an .rrd with large chunks
    (:func:`file_batcher`), ``live`` streams to a viewer with Rerun's low-latency default.
    Either may be None; both share the application and recording id. ``flush_s``: the
    file's chunk period (s), that of its batcher and of its scalar columns."""

    file: rr.RecordingStream | None = None
    live: rr.RecordingStream | None = None
    flush_s: float = FILE_FLUSH_S
    rrd: str | None = None  # the file's path
    #: the file is written in parts of this many seconds (0: one file); see :meth:`rotate`
    part_s: float = 0.0
    parts: list[str] = field(default_factory=list)  # the parts after the first, in order

    def all(self) -> list[rr.RecordingStream]:
        """Return the streams that exist (file first)."""
        return [s for s in (self.file, self.live) if s is not None]

    def rotate(self) -> str | None:
        """Close the file's current part (its sink writes the part's footer and frees the
        index of its chunks that Rerun's file sink keeps until then: a row per chunk for
        every component of the recording) and go on in the next part; return its path
        (None without a file). The parts are one recording (the same recording id):
        :func:`compact_recording` merges them at a clean close."""
        if self.file is None or self.rrd is None:
            return None
        self.file.flush()
        path = str(part_path(self.rrd, len(self.parts) + 1))
        # No default blueprint for a part: the first file has it (and so the merged one),
        # and Rerun 0.41 keeps ~2.5 MB for good at every set_sinks that sends one (12
        # parts: 127 -> 154 MB with it, 118 -> 119 MB without; docs/telemetry.md).
        self.file.set_sinks(rr.FileSink(path))
        self.parts.append(path)
        return path


def open_stream(
    rrd: str | None,
    connect: str | None,
    *,
    recording_id: str | None = None,
    flush_s: float = FILE_FLUSH_S,
    part_s: float = 0.0,
) -> Streams:
    """Return the streams writing to the file ``rrd`` and/or streaming to ``connect``.

    ``connect`` is a viewer's gRPC URL (``rerun+http://127.0.0.1:9876/proxy``). The
    blueprint is sent with each. Application id "seaservo"; ``recording_id`` lets several
    loggers join one recording (a new one when None, shared by the file and the viewer).
    ``flush_s``: the file's chunk period (:data:`FILE_FLUSH_S`); ``part_s``: the file is
    written in parts of that many seconds (:meth:`Streams.rotate`; 0: one file).
    """
    rid = recording_id or str(uuid.uuid4())
    streams = Streams(flush_s=flush_s, rrd=None if rrd is None else str(rrd), part_s=part_s)
    if rrd is not None:
        streams.file = rr.RecordingStream(
            APPLICATION_ID, recording_id=rid, batcher_config=file_batcher(flush_s)
        )
        streams.file.set_sinks(rr.FileSink(str(rrd)), default_blueprint=blueprint())
    if connect is not None:
        streams.live = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
        streams.live.set_sinks(rr.GrpcSink(connect), default_blueprint=blueprint())
    return streams


class _Columns:
    """Scalar rows of one stream, buffered per entity and sent as columns.

    :meth:`add` keeps (step, wall s, values); :meth:`flush` sends each entity's rows in
    the order of their wall time (then step) with ``send_columns``: one chunk per entity.
    Both timelines stay sorted over the entity's whole history, so that chunks merged
    later (:func:`compact_recording`) are sorted too: a row whose step is behind one
    already logged (a stop request at step -1, a sleep at the step of now after a wake
    for the next step) is shown at that later step; a row whose wall time is before one
    already flushed (it came late) at that time. :meth:`flush_if_due` flushes every
    ``period_s`` s (monotonic). Every row of an entity has the same number of values (one
    series each).
    """

    def __init__(self, rec: rr.RecordingStream, period_s: float) -> None:
        self.rec = rec
        self.period_s = period_s
        self.rows: defaultdict[str, list[tuple[float, ...]]] = defaultdict(list)
        self.last: dict[str, tuple[float, float]] = {}  # entity -> (step, wall) flushed
        self.due = time.monotonic() + period_s

    def add(self, entity: str, k: int, wall: float, values: tuple[float, ...]) -> None:
        """Queue the ``values`` of ``entity`` at step ``k`` and wall time ``wall`` (s)."""
        self.rows[entity].append((k, wall, *values))

    def flush_if_due(self) -> None:
        """Flush when the period has passed since the last flush."""
        if time.monotonic() >= self.due:
            self.flush()

    def flush(self) -> None:
        """Send every queued row, one ``send_columns`` per entity, both timelines sorted."""
        rows, self.rows = self.rows, defaultdict(list)
        self.due = time.monotonic() + self.period_s
        for entity, series in rows.items():
            series.sort(key=lambda r: (r[1], r[0]))
            data = np.asarray(series, dtype=np.float64)
            step0, wall0 = self.last.get(entity, (-np.inf, -np.inf))
            steps = np.maximum.accumulate(np.maximum(data[:, 0], step0))
            walls = np.maximum(data[:, 1], wall0)
            self.last[entity] = (float(steps[-1]), float(walls[-1]))
            n = data.shape[1] - 2
            columns = rr.Scalars.columns(scalars=data[:, 2:].ravel())
            self.rec.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn("step", sequence=steps.astype(np.int64)),
                    rr.TimeColumn("wall", timestamp=walls),
                ],
                columns=columns.partition([n] * len(data)) if n > 1 else columns,
            )


class Telemetry:
    """Logs seaservo messages into one Rerun recording (see the module table).

    ``log(msg)`` dispatches on the message type; ``logged`` counts the messages logged
    per type name. Not thread-safe: call from one thread; :meth:`close` at the end.
    """

    def __init__(self, cfg: Config, streams: Streams) -> None:
        self.cfg = cfg
        self.streams = streams
        self._recs = streams.all()
        self._columns = (
            _Columns(streams.file, streams.flush_s) if streams.file is not None else None
        )
        #: when the file's next part begins (monotonic s), None: one file
        self._next_part = (
            time.monotonic() + streams.part_s
            if streams.file is not None and streams.part_s > 0
            else None
        )
        self.geo = FovGeometry.from_config(cfg)
        self.intr = Intrinsics.from_config(cfg)
        self.mount = np.asarray(cfg.camera.mount_xyz_m, dtype=float)
        self.layout = TargetLayout.from_config(cfg)
        self.bounds = (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar)
        self.wall_offset = time.time() - time.monotonic()
        self.logged: Counter[str] = Counter()
        self._k = 0
        self._wall = 0.0
        self._last_position: list[float] | None = None
        self._cpu_last: dict[str, tuple[float, int]] = {}
        self._counters_at: dict[str, tuple[float, tuple[str, str]]] = {}
        self._static()

    # -- the streams ---------------------------------------------------------------

    def _log(self, entity: str, *parts: Any, static: bool = False) -> None:
        """Log ``parts`` (archetypes) of ``entity`` into every stream."""
        for rec in self._recs:
            rec.log(entity, *parts, static=static)

    def _scalar(self, entity: str, *values: float) -> None:
        """Log the scalar(s) of ``entity`` (one series each) at the current step and wall
        time: queued as a column row for the file, at once to a live viewer."""
        row = tuple(float(v) for v in values)
        if self._columns is not None:
            self._columns.add(entity, self._k, self._wall, row)
        if self.streams.live is not None:
            self.streams.live.log(entity, rr.Scalars(row))

    # -- static scene --------------------------------------------------------------

    def _static(self) -> None:
        """Log the config, the axes of G, the target, x_d, the vehicle body and camera."""
        log = self._log
        log(
            ENTITY["config"],
            rr.TextDocument(msgspec.json.encode(self.cfg).decode(), media_type="text/plain"),
            static=True,
        )
        log("world", rr.ViewCoordinates.FRD, static=True)
        plate = self.layout.plate_half_m
        log(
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
        log(
            "world/target/marker",
            rr.LineStrips3D([np.vstack([border, border[:1]])], colors=[(20, 20, 20)]),
            static=True,
        )
        log(
            "world/x_d",
            rr.Points3D([self.cfg.scenario.x_d[:3]], radii=0.02, labels=["x_d"]),
            static=True,
        )
        log(
            "world/vehicle/body",
            rr.Boxes3D(half_sizes=[_BODY_HALF], colors=[(*_TRUE_COLOR, 60)], labels=["true"]),
            static=True,
        )
        log(
            "world/estimate/body",
            rr.Boxes3D(half_sizes=[_BODY_HALF], colors=[(*_EST_COLOR, 60)], labels=["estimate"]),
            static=True,
        )
        log(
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
            log(
                input_entity(name),
                rr.SeriesLines(
                    colors=[_TRUE_COLOR, _BOUND_COLOR, _BOUND_COLOR],
                    names=[f"{name} sent", f"-{name}_bar", f"+{name}_bar"],
                ),
                static=True,
            )
        log(ENTITY["fov"], rr.SeriesLines(names=list(CONSTRAINT_NAMES)), static=True)
        for name in STATE_NAMES:
            log(
                state_entity(name, "true"),
                rr.SeriesLines(colors=[_TRUE_COLOR], names=["true"]),
                static=True,
            )
            log(
                state_entity(name, "estimate"),
                rr.SeriesPoints(colors=[_EST_COLOR], names=["estimate"], marker_sizes=[2.0]),
                static=True,
            )
        for name in ("d_i", "solve_ms", "J"):
            log(ENTITY[name], rr.SeriesPoints(names=[name], marker_sizes=[2.5]), static=True)
        for name in ATTITUDE_NAMES:
            log(attitude_entity(name), rr.SeriesLines(names=[name]), static=True)

    # -- timelines -----------------------------------------------------------------

    def _at(self, k: int, stamp: float) -> None:
        """Set the timelines: ``step`` = k, ``wall`` = the monotonic ``stamp`` as wall time."""
        self._k = int(k)
        self._wall = stamp + self.wall_offset
        for rec in self._recs:
            rec.set_time("step", sequence=self._k)
            rec.set_time("wall", timestamp=self._wall)

    # -- messages ------------------------------------------------------------------

    def log(self, msg: Message, *, corners_px: Any = None) -> None:
        """Log one message (any seaservo type); count it in ``logged`` by type name (a
        :class:`Commands` as its commands, each a "Command").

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
            case Commands():  # the actuator's few steps a message: each one as it was sent
                for cmd in msg.commands:
                    self.log(cmd)
                return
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
        if self._columns is not None:
            self._columns.flush_if_due()
            if self._next_part is not None and time.monotonic() >= self._next_part:
                self._columns.flush()  # this part's rows in this part
                self.streams.rotate()
                self._next_part = time.monotonic() + self.streams.part_s

    def _projected(self, x: list[float] | FloatArray) -> list[FloatArray]:
        """Return the marker border projected from state ``x`` (px), [] if behind the camera."""
        border = self.layout.corners_G()
        uv, depth = project_points(x, border, self.intr, self.mount)
        if np.any(depth <= 0.0):
            return []
        return [np.vstack([uv, uv[:1]])]

    def truth(self, m: Truth) -> None:
        """True pose in G, the path's newest segment, the state components and the FOV
        margins g_i(x)."""
        x = m.state
        self._at(m.k, m.stamp)
        self._log(
            ENTITY["vehicle"],
            rr.Transform3D(translation=x[:3], mat3x3=rotation_G_from_body(x[3])),
        )
        position = [float(v) for v in x[:3]]
        if self._last_position is not None:
            self._log(
                ENTITY["path"],
                rr.LineStrips3D([[self._last_position, position]], colors=[_TRUE_COLOR]),
            )
        self._last_position = position
        for name, value in zip(STATE_NAMES, x, strict=True):
            self._scalar(state_entity(name, "true"), value)
        self._scalar(ENTITY["fov"], *state_constraints(list(x), self.geo))
        self._log(
            ENTITY["projected_true"],
            rr.LineStrips2D(self._projected(x), colors=[_TRUE_COLOR]),
        )

    def estimate(self, m: Estimate, corners_px: Any = None) -> None:
        """Estimated pose in G and its components, or the reason there is none."""
        self._at(m.k, m.frame_stamp if m.frame_stamp > 0 else m.stamp)
        if not m.ok:
            self._log(
                ENTITY["events_vision"],
                rr.TextLog(f"k={m.k}: no estimate ({m.reason})", level=rr.TextLogLevel.WARN),
            )
            return
        x = m.state
        self._log(
            ENTITY["estimate"],
            rr.Transform3D(translation=x[:3], mat3x3=rotation_G_from_body(x[3])),
        )
        for name, value in zip(STATE_NAMES, x, strict=True):
            self._scalar(state_entity(name, "estimate"), value)
        self._scalar(ENTITY["reproj_px"], m.reproj_px)
        self._log(ENTITY["projected_est"], rr.LineStrips2D(self._projected(x), colors=[_EST_COLOR]))
        if corners_px is not None and len(corners_px):
            self._log(
                ENTITY["corners"],
                rr.Points2D(np.asarray(corners_px, dtype=float), radii=3.0, colors=[_EST_COLOR]),
            )

    def plan(self, m: Plan) -> None:
        """The predicted trajectory, d_i at the trigger instant, solve time and cost."""
        self._at(m.k_start, m.stamp)
        strips = [[s[:3] for s in m.states]] if m.states else []
        self._log(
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
        self._scalar(ENTITY["d_i"], m.d_i)
        self._scalar(ENTITY["solve_ms"], m.solve_ms)
        self._scalar(ENTITY["J"], m.J)
        level = rr.TextLogLevel.INFO if m.status == "optimal" else rr.TextLogLevel.WARN
        self._log(
            ENTITY["events_planner"],
            rr.TextLog(
                f"plan {m.plan_id} at k={m.k_start} (measured k={m.k}): d_i={m.d_i}, "
                f"{m.status}, J={m.J:.4g}, {m.solve_ms:.2f} ms",
                level=level,
            ),
        )

    def command(self, m: Command) -> None:
        """The velocity the actuator sent over MAVLink at step k, with the box (9)."""
        self._at(m.k, m.stamp)
        for name, value, bound in zip(INPUT_NAMES, (m.u, m.w, m.r), self.bounds, strict=True):
            self._scalar(input_entity(name), value, -bound, bound)
        level = rr.TextLogLevel.WARN if m.neutral else rr.TextLogLevel.INFO
        self._log(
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
        self._scalar(power_entity(m.target), 1.0 if m.state == "awake" else 0.0)

    def frame(self, m: Frame) -> None:
        """The camera image, compressed (JPEG), at its exposure step and time."""
        data, media = jpeg_of(m)
        self._at(m.k, m.camera_stamp)
        self._log(ENTITY["image"], rr.EncodedImage(contents=data, media_type=media))

    def health(self, m: Health) -> None:
        """A service's health: state and alarms; its counters at most every
        :data:`HEALTH_COUNTERS_S` s (at once when the state or the alarms change); its CPU
        load (% of one core) since its previous Health, from the counter ``cpu_ms``
        (process CPU, ms).

        The counters are two components, ``counter_names`` (sorted) and ``counter_values``,
        not one component per counter: Rerun's file sink keeps, for the footer it writes at
        close, one row per chunk written in an index column of every component of the
        recording (~25 B per index column and chunk; three columns per component), so the
        ~110 counter names of the services made the recorder grow ~3 MB a minute instead
        of ~0.8 (docs/telemetry.md, "A 30-minute mission")."""
        self._at(m.k, m.stamp)
        alarms = ", ".join(m.alarms) or "-"
        parts: list[Any] = [rr.AnyValues(state=m.state, alarms=alarms)]
        shown = self._counters_at.get(m.service)
        if (
            shown is None
            or m.stamp - shown[0] >= HEALTH_COUNTERS_S
            or shown[1] != (m.state, alarms)
        ):
            self._counters_at[m.service] = (m.stamp, (m.state, alarms))
            names = sorted(m.counters)
            parts.append(
                rr.AnyValues(
                    counter_names=names, counter_values=[int(m.counters[n]) for n in names]
                )
            )
        self._log(f"health/{m.service}", *parts)
        cpu = m.counters.get("cpu_ms")
        if cpu is None:
            return
        last = self._cpu_last.get(m.service)
        self._cpu_last[m.service] = (m.stamp, cpu)
        if last is not None and m.stamp > last[0] and cpu >= last[1]:
            self._scalar(cpu_entity(m.service), 0.1 * (cpu - last[1]) / (m.stamp - last[0]))

    def status(self, m: VehicleStatus) -> None:
        """The vehicle's status as the actuator sees it over MAVLink: its flags, depth (m),
        attitude (rad) and battery voltage (V, when the vehicle reports it)."""
        self._at(m.k, m.stamp)
        self._log(
            ENTITY["status"],
            rr.AnyValues(
                armed=m.armed,
                mode=m.mode,
                link_ok=m.link_ok,
                depth=m.depth,
                heartbeat_age_s=m.heartbeat_age_s,
            ),
        )
        self._scalar(ENTITY["depth"], m.depth)
        for name, angle in zip(ATTITUDE_NAMES, m.attitude, strict=True):
            self._scalar(attitude_entity(name), angle)
        if m.battery_v >= 0.0:
            self._scalar(ENTITY["battery_v"], m.battery_v)

    def close(self, *, compact: bool = True) -> None:
        """Send the queued columns, flush everything logged so far to the sinks and
        disconnect them; then, with ``compact``, compact the file
        (:func:`compact_recording`)."""
        if self._columns is not None:
            self._columns.flush()
        for rec in self._recs:
            rec.flush()
            rec.disconnect()
        if compact and self.streams.rrd is not None and Path(self.streams.rrd).is_file():
            compact_recording(self.streams.rrd, self.streams.parts)
