"""The vision service: frames in, pose estimates out, only while the planner wants one.

Owns: the power state of the camera pipeline. Asleep, it neither grabs nor processes a
frame (frames that still arrive are dropped and counted). Woken by the planner
(``PowerCommand(awake, wake_id)`` on ``planner/power``) it starts the camera, estimates
the pose from each fresh frame of that wake, and publishes an ``Estimate`` for each
(ok, or not ok with the reason); after the first ok estimate it stops the camera and idles
until the planner's next command. The estimator is ``services.vision.estimator``.

Frame sources (``vision.source``):

- a camera stream (``rtsp://...``, ``rtp://HOST:PORT``, ``sdp:PATH``): H.264 as a
  BlueROV2 sends it, one persistent connection for the whole run
  (``common.video``). Asleep, only the compressed packets since the last
  keyframe are kept, nothing is decoded; at a wake the newest frame is decoded from them.
  A lost stream is reconnected with a backoff; a wake while it is down is answered at once
  with ``Estimate(ok=False, reason="camera_unavailable")`` and an alarm in Health;
- ``"sim"``: frames published by simplant on ``simplant/frame`` while vision asks for them
  on ``vision/camera`` (unit tests);
- ``"device:N"`` or ``"file:PATH"``: read through OpenCV while awake
  (``services.vision.sources``).

At each wake the frame an estimate came from is published, JPEG-compressed, on
``vision/frame`` (``vision.wake_frames``): what the pilot and the recorder see of the
camera. Health counts the CPU the process spent asleep and awake (``cpu_ms.*``,
``wall_ms.*``) and the stream's counters (``stream.*``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from argparse import Namespace
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from common import keys
from common.bus import Bus, Inbox
from common.clock import StepClock, now, process_cpu_ms
from common.config import Config
from common.messages import CAMERA_UNAVAILABLE, Estimate, Frame, Health, PowerCommand
from common.service_main import StopEvent, serve
from common.video import StreamSettings, StreamSource, is_stream_spec
from services.vision.estimator import (
    PoseEstimate,
    PoseEstimator,
    estimate_message,
    use_one_opencv_thread,
)

__all__ = ["VisionService", "frame_image", "main"]

log = logging.getLogger("seaservo.vision")

SERVICE = "vision"
_SLICE_S = 0.1
#: Longest wait while asleep (s): the next Health (``services.health_period_s``, 2 s) comes
#: first, and a stop wakes the wait at once when the stop event is a StopEvent (the
#: service's); this bounds it for a plain Event. At 1 s it woke the sleeping service twice
#: between two Health messages.
_ASLEEP_WAIT_MAX_S = 2.0


def frame_image(frame: Frame) -> npt.NDArray[np.uint8] | None:
    """Return the image of a Frame message as a uint8 array (H, W[, 3]), or None when its
    size does not match its encoding (a corrupt frame)."""
    data = np.frombuffer(frame.data, dtype=np.uint8)
    if frame.encoding == "gray8" and data.size == frame.width * frame.height:
        return data.reshape(frame.height, frame.width)
    if frame.encoding == "bgr8" and data.size == frame.width * frame.height * 3:
        return data.reshape(frame.height, frame.width, 3)
    if frame.encoding in ("jpeg", "png"):
        import cv2

        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return None if img is None else np.asarray(img, dtype=np.uint8)
    return None


class VisionService:
    """The vision process's loop around one PoseEstimator (built once)."""

    def __init__(self, cfg: Config, bus: Bus, stop: threading.Event | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.vid = cfg.bus.vehicle_id
        self.stop = stop or threading.Event()
        self.estimator = PoseEstimator(cfg)
        self.counters: dict[str, int] = {
            "wakes": 0,
            "frames_processed": 0,
            "frames_while_asleep": 0,
            "frames_stale": 0,
            "frames_corrupt": 0,
            "frames_damaged": 0,  # stream frames decoded from a lost or corrupt packet
            "estimates_ok": 0,
            "estimates_failed": 0,
        }
        self.awake = False
        self.wake_id = 0
        self.predicted: list[float] | None = None
        self.done = False  # an ok estimate of this wake was sent
        self.power: Inbox[PowerCommand] = Inbox(
            maxsize=keys.inbox_depth("planner", "power", "vision")
        )
        self.frames: Inbox[Frame] = Inbox(
            maxsize=keys.inbox_depth("simplant", "frame", "vision")
        )  # only the newest frames matter
        self.source_kind = cfg.vision.source
        self._source: Any = None
        sc = cfg.scenario
        self._clock = StepClock(sc.t0, sc.dt) if sc.t0 >= 0 else None
        self.stream: StreamSource | None = None
        self._stream_seq = 0  # the newest stream packet an estimate was made from
        if is_stream_spec(self.source_kind):
            self.stream = StreamSource(
                self.source_kind,
                StreamSettings.from_config(cfg.stream),
                cfg.camera.width,
                cfg.camera.height,
            )
            self.counters["camera_unavailable"] = 0
        self._publish_frames = cfg.vision.wake_frames and self.source_kind != "sim"
        self._frame_sent_in_wake = False
        #: the wake frame kept for after the wake (image, estimate): its JPEG encode and
        #: publication wait until the planner's asleep command, off the latency path
        self._pending_frame: tuple[Any, Estimate] | None = None
        self.counters["wake_frames"] = 0
        #: where the time of the current wake goes (ms, Estimate.timing_ms)
        self._timing: dict[str, float] = {}
        #: when to decode the stream's kept packets ahead of the next wake (monotonic s)
        self._predecode_at: float | None = None
        self._predecoding = False
        if self.stream is not None:
            self.counters["predecodes"] = 0
        # CPU accounting per power state (ms): process CPU (all threads) and wall time
        self._acct_state = "asleep"
        self._acct_cpu = time.process_time()
        self._acct_wall = now()
        self._acct = {f"{w}_ms.{s}": 0.0 for w in ("cpu", "wall") for s in ("asleep", "awake")}
        bus.subscribe(keys.power_key(self.vid), PowerCommand, self._on_power)
        if self.source_kind == "sim":
            bus.subscribe(keys.frame_key(self.vid), Frame, self._on_frame)
        self._last_health = 0.0
        if isinstance(self.stop, StopEvent):  # a stop ends the long wait while asleep
            self.stop.on_set(self.power.wake)
            self.stop.on_set(self.frames.wake)

    # -- callbacks (Zenoh's thread: never block) --------------------------------------
    def _on_power(self, msg: PowerCommand) -> None:
        if msg.target == SERVICE:
            self.power.put(msg)

    def _on_frame(self, msg: Frame) -> None:
        if not self.awake or self.done:
            self.counters["frames_while_asleep"] += 1
            return
        self.frames.put(msg)

    # -- camera control ---------------------------------------------------------------
    def _camera(self, on: bool, k: int) -> None:
        """Start or stop the frame source (simplant's camera, or the OpenCV capture); a
        stream stays connected (it is only not decoded while asleep)."""
        if self.stream is not None:
            return
        if self.source_kind == "sim":
            self.bus.publish(
                keys.camera_key(self.vid),
                PowerCommand(
                    stamp=now(),
                    k=max(-1, k),
                    target="camera",
                    state="awake" if on else "asleep",
                    wake_id=self.wake_id if on else 0,
                ),
            )
        elif on and self._source is None:
            from services.vision.sources import open_source

            self._source = open_source(self.source_kind, self.cfg)
        elif not on and self._source is not None:
            self._source.close()
            self._source = None

    def _apply_power(self, cmd: PowerCommand) -> None:
        t = now()
        if cmd.state == "awake":
            self._timing = {
                "power_rx": max(0.0, 1e3 * (t - cmd.stamp)),
                "frame_wait": 0.0,
                "decode": 0.0,
            }
            self._predecode_at = None
            self._flush_wake_frame()  # the last wake's, if no asleep command came between
            self.awake, self.done = True, False
            self._frame_sent_in_wake = False
            self.wake_id = cmd.wake_id
            self.predicted = list(cmd.predicted) if cmd.predicted else None
            self.counters["wakes"] += 1
            self.frames.drain()  # frames of an earlier wake are not fresh
            self._camera(True, cmd.k)
        else:
            if self.awake and not self.done:
                self._camera(False, cmd.k)
            self.awake = False
            self.frames.drain()
            self._flush_wake_frame()
            if self.stream is not None and (cmd.until_k < 0 or cmd.until_k > cmd.k + 1):
                # not woken again at the next step: the receiver keeps the datagrams raw
                # from now on instead of depacketizing each for a second after the last ask
                self.stream.rest()
            lead = self.cfg.vision.predecode_lead_s
            clock = self._clock
            if self.stream is not None and clock is not None and lead > 0 and cmd.until_k >= 0:
                self._predecode_at = clock.time_of(cmd.until_k) - lead

    # -- estimation -------------------------------------------------------------------
    def process(self, image: Any, k: int, frame_stamp: float) -> Estimate:
        """Estimate the pose in ``image`` (frame of step ``k``, taken at ``frame_stamp``
        monotonic s) and return the Estimate message for the current wake."""
        self.counters["frames_processed"] += 1
        result = self.estimator.estimate(image, self.predicted)
        self.counters[
            "estimates_ok" if isinstance(result, PoseEstimate) else "estimates_failed"
        ] += 1
        timing = {
            **self._timing,
            "detect": result.detect_ms,
            "pose": max(0.0, result.elapsed_ms - result.detect_ms),
        }
        return estimate_message(
            result,
            stamp=now(),
            k=k,
            wake_id=self.wake_id,
            frame_stamp=frame_stamp,
            timing_ms=timing,
        )

    def _handle_frame(self, frame: Frame) -> None:
        if frame.wake_id != self.wake_id:
            self.counters["frames_stale"] += 1
            return
        image = frame_image(frame)
        if image is None:
            self.counters["frames_corrupt"] += 1
            est = Estimate(
                stamp=now(),
                k=frame.k,
                ok=False,
                wake_id=self.wake_id,
                frame_stamp=frame.camera_stamp,
                reason="corrupt_frame",
            )
        else:
            est = self.process(image, frame.k, frame.camera_stamp)
        self._publish_estimate(est)

    def _publish_estimate(self, est: Estimate, image: Any = None) -> None:
        self.bus.publish(keys.estimate_key(self.vid), est)
        if image is not None and self._publish_frames and (est.ok or not self._frame_sent_in_wake):
            self._pending_frame = (image, est)  # encoded once the planner is done with it
            self._frame_sent_in_wake = True
        if est.ok:
            self.done = True
            self._camera(False, est.k)

    def _flush_wake_frame(self) -> None:
        """Publish the kept wake frame, if any (at the asleep command, or before the next
        wake if none came): its JPEG encode never competes with the planner's solve."""
        pending, self._pending_frame = self._pending_frame, None
        if pending is not None:
            self._publish_wake_frame(*pending)

    def _publish_wake_frame(self, image: Any, est: Estimate) -> None:
        """Publish ``image`` (the frame ``est`` came from) as JPEG on ``vision/frame``."""
        ok, buf = cv2.imencode(
            ".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), self.cfg.vision.wake_frame_quality]
        )
        if not ok:
            return
        h, w = image.shape[:2]
        try:
            self.bus.publish(
                keys.wake_frame_key(self.vid),
                Frame(
                    stamp=now(),
                    k=est.k,
                    seq=self.counters["wake_frames"],
                    camera_stamp=est.frame_stamp,
                    wake_id=self.wake_id,
                    width=w,
                    height=h,
                    encoding="jpeg",
                    data=buf.tobytes(),
                ),
            )
        except ValueError as exc:  # a frame too large for the message: say so, go on
            log.warning("wake frame not published: %s", exc)
            return
        self.counters["wake_frames"] += 1

    def _step_of(self, t: float) -> int:
        """Return the mission step at monotonic time ``t`` (-1 without a mission clock)."""
        return -1 if self._clock is None else max(-1, self._clock.step_at(t))

    def _read_stream_frame(self) -> None:
        """Decode the newest frame of the stream and estimate from it; answer at once
        when the stream is down (no estimate can come for this wake)."""
        src = self.stream
        assert src is not None
        problem = src.problem_now()
        if problem:
            self.counters["camera_unavailable"] += 1
            self._publish_estimate(
                Estimate(
                    stamp=now(),
                    k=self._step_of(now()),
                    ok=False,
                    wake_id=self.wake_id,
                    frame_stamp=now(),
                    reason=CAMERA_UNAVAILABLE,
                )
            )
            self.done = True  # nothing more for this wake; the planner retries
            return
        t0 = now()
        frame = src.latest()
        t1 = now()
        self._timing["decode"] = self._timing.get("decode", 0.0) + 1e3 * (t1 - t0)
        if frame is None or frame.seq <= self._stream_seq:
            src.wait_packet(self._stream_seq, _SLICE_S)  # the next frame (or a keyframe)
            self._timing["frame_wait"] = self._timing.get("frame_wait", 0.0) + 1e3 * (now() - t1)
            return
        self._stream_seq = frame.seq
        if frame.damaged:  # concealed by the decoder: wait for an undamaged frame
            self.counters["frames_damaged"] += 1
            return
        self._publish_estimate(
            self.process(frame.image, self._step_of(frame.capture), frame.capture), frame.image
        )

    def _read_device_frame(self) -> None:
        """Grab and process one frame from an OpenCV source (device or file)."""
        frame = self._source.read() if self._source is not None else None
        if frame is None:
            est = Estimate(
                stamp=now(),
                k=-1,
                ok=False,
                wake_id=self.wake_id,
                frame_stamp=now(),
                reason="no_frame",
            )
            self._publish_estimate(est)
            self.stop.wait(0.05)
            return
        t = now()
        self._publish_estimate(self.process(frame.image, self._step_of(t), t), frame.image)

    # -- loop -------------------------------------------------------------------------
    def _all_counters(self) -> dict[str, int]:
        """Return the counters Health carries: the service's, what its inboxes dropped
        (``power_dropped``; ``frames_dropped``: older frames replaced by newer ones, by
        design) and the bus's (``bus.*``)."""
        counters = dict(self.counters)
        counters["power_dropped"] = self.power.dropped
        counters["frames_dropped"] = self.frames.dropped
        self._account()
        counters.update({k: round(v) for k, v in self._acct.items()})
        if self.stream is not None:
            counters.update({f"stream.{k}": v for k, v in self.stream.counters.items()})
            counters["stream.connected"] = int(self.stream.connected)
        counters.update({f"bus.{k}": v for k, v in self.bus.counters().items()})
        counters["cpu_ms"] = process_cpu_ms()
        return counters

    def _alarms(self) -> list[str]:
        """Return the active alarms: a camera stream that is down."""
        if self.stream is not None:
            problem = self.stream.problem_now()
            if problem:
                return [problem]
        return []

    def _account(self) -> None:
        """Add the CPU and wall time since the last call to the power state of then
        (``cpu_ms.asleep``, ``cpu_ms.awake``, ``wall_ms.*``)."""
        cpu, wall = time.process_time(), now()
        self._acct[f"cpu_ms.{self._acct_state}"] += 1e3 * (cpu - self._acct_cpu)
        self._acct[f"wall_ms.{self._acct_state}"] += 1e3 * (wall - self._acct_wall)
        self._acct_cpu, self._acct_wall = cpu, wall
        awake = (self.awake and not self.done) or self._predecoding
        self._acct_state = "awake" if awake else "asleep"

    def _predecode(self) -> None:
        """Decode the stream's kept packets ahead of the wake that ``_predecode_at`` expects
        (the CPU counts as awake): the wake then decodes only what came since."""
        self._predecode_at = None
        if self.stream is None or self.awake:
            return
        self._predecoding = True
        self._account()
        try:
            self.stream.latest()
            self.counters["predecodes"] += 1
        finally:
            self._predecoding = False
            self._account()

    def _health(self) -> None:
        t = now()
        if t - self._last_health < self.cfg.services.health_period_s:
            return
        self._last_health = t
        alarms = self._alarms()
        state = "awake" if self.awake and not self.done else "asleep"
        self.bus.publish(
            keys.health_key(self.vid, SERVICE),
            Health(
                stamp=t,
                k=-1,
                service=SERVICE,
                state="degraded" if alarms else state,
                counters=self._all_counters(),
                alarms=alarms,
            ),
        )

    def run(self) -> int:
        """Serve wakes until ``stop`` is set; return the exit code (0)."""
        try:
            while not self.stop.is_set():
                self._account()
                for cmd in self.power.drain():
                    self._apply_power(cmd)
                if self.awake and not self.done:
                    if self.source_kind == "sim":
                        t_get = now()
                        frame = self.frames.get(timeout=_SLICE_S)
                        self._timing["frame_wait"] = self._timing.get("frame_wait", 0.0) + 1e3 * (
                            now() - t_get
                        )
                        if frame is not None and len(self.power) == 0:
                            self._handle_frame(frame)
                    elif self.stream is not None:
                        self._read_stream_frame()
                    else:
                        self._read_device_frame()
                else:
                    # Asleep: block until a command or the next Health (one wake-up per
                    # health period, not per slice: each wake-up of an idle process costs
                    # ~0.3 ms of CPU on the machine of docs/performance.md).
                    # (+1 ms: wake just after the Health is due, not just before it)
                    due = self._last_health + self.cfg.services.health_period_s - now()
                    if self._pending_frame is not None:  # no asleep command came: send it now
                        due = min(due, _SLICE_S)
                    if self._predecode_at is not None:
                        due = min(due, self._predecode_at - now())
                    waited = self.power.get(timeout=min(max(due, 0.0), _ASLEEP_WAIT_MAX_S) + 1e-3)
                    if waited is not None:
                        self._apply_power(waited)
                    else:
                        self._flush_wake_frame()
                        if self._predecode_at is not None and now() >= self._predecode_at:
                            self._predecode()
                self._health()
        finally:
            if self.awake and not self.done:
                self._camera(False, -1)
            if self.stream is not None:
                self.stream.close()
            with contextlib.suppress(Exception):
                self._flush_wake_frame()
            self.last_health_final()
        return 0

    def last_health_final(self) -> None:
        """Publish a final Health (state "stopped") with the counters."""
        try:
            self.bus.publish(
                keys.health_key(self.vid, SERVICE),
                Health(
                    stamp=now(),
                    k=-1,
                    service=SERVICE,
                    state="stopped",
                    counters=self._all_counters(),
                ),
            )
        except Exception as exc:  # closing down: a lost message is no reason to crash
            log.debug("final health not sent: %s", exc)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.vision --config F``: run the vision service; exit code."""

    def make(cfg: Config, bus: Bus, stop: StopEvent, _args: Namespace) -> Callable[[], int]:
        use_one_opencv_thread()  # docs/performance.md: less CPU per frame, same wall time
        return VisionService(cfg, bus, stop).run  # the estimator is built here

    return serve(SERVICE, __doc__, make, argv)
