"""The recorder process: every seaservo topic from Zenoh into one Rerun recording.

Owns the recorder's loop (:class:`RecorderService`). It subscribes to truth, frames (the
frame vision processed at each wake, JPEG; simplant's raw frames when the camera goes over
Zenoh), estimates, power commands (planner -> vision and vision -> camera), plans,
commands, vehicle status and every service's health; with ``recorder.camera_stream`` it
also reads the camera stream itself and logs its keyframes, at most ``recorder.camera_hz``
per second (the pilot's live view on the topside). Zenoh's thread only hands each decoded
message to an :class:`common.bus.Inbox` (frames to a small one of their own, so that a
burst of images cannot crowd out the control messages or the memory); the loop logs them
through :class:`services.recorder.telemetry.Telemetry` to ``--rrd`` and/or a live viewer
(``--connect``). It counts, per message type, what it received and what it logged, and
what its inboxes dropped; the counts go out in its Health and, at exit, into
``--stats`` (JSON, default ``<rrd>.stats.json``). SIGINT / SIGTERM: drain what is queued,
flush the recording, write the stats, exit 0.

It declares the liveliness token ``seaservo/<id>/alive/recorder`` and creates the
``--ready`` file only once subscribed, so a launcher that waits for either before step 0
loses nothing. (In the embedded loopback mesh the recorder, like any process that is not
one of the four services, listens nowhere: only the services it dials see its token, not
another such process, hence the file.)
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2

from common import keys
from common.bus import Bus, Inbox, open_session
from common.clock import StepClock, now, process_cpu_ms
from common.config import Config, ConfigError, load_config
from common.messages import (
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
from services.recorder.telemetry import Telemetry, open_stream

__all__ = ["SERVICE", "RecorderService", "main"]

log = logging.getLogger("seaservo.recorder")

SERVICE = "recorder"
#: Longest wait on the inboxes (s), so that a stop request is seen soon.
_WAIT_S = 0.05


class RecorderService:
    """Subscribes to every topic of ``cfg.bus.vehicle_id`` and logs it into ``telemetry``."""

    def __init__(
        self, cfg: Config, bus: Bus, telemetry: Telemetry, stop: threading.Event | None = None
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.telemetry = telemetry
        self.stop = stop or threading.Event()
        self.received: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.inbox: Inbox[Message] = Inbox(
            maxsize=keys.inbox_depth("simplant", "truth", "recorder")
        )
        self.frames: Inbox[Frame] = Inbox(maxsize=keys.inbox_depth("vision", "frame", "recorder"))
        self._last_health = 0.0
        vid = cfg.bus.vehicle_id
        small: list[tuple[str, type[Message]]] = [
            (keys.truth_key(vid), Truth),
            (keys.estimate_key(vid), Estimate),
            (keys.camera_key(vid), PowerCommand),
            (keys.plan_key(vid), Plan),
            (keys.power_key(vid), PowerCommand),
            (keys.command_key(vid), Commands),
            (keys.status_key(vid), VehicleStatus),
            (keys.health_pattern(vid), Health),
        ]
        for key, cls in small:
            bus.subscribe(key, cls, self._on_message)
        bus.subscribe(keys.frame_key(vid), Frame, self._on_frame)  # raw frames (unit tests)
        bus.subscribe(keys.wake_frame_key(vid), Frame, self._on_frame)  # vision's, per wake
        self._live: threading.Thread | None = None
        if cfg.recorder.camera_stream:
            self._live = threading.Thread(target=self._live_camera, name="live-camera", daemon=True)
            self._live.start()

    def _live_camera(self) -> None:
        """Log the camera stream ``recorder.camera_stream`` at ``recorder.camera_hz``:
        its keyframes only (own thread until ``stop``)."""
        from common.video import StreamSettings, StreamSource

        cfg = self.cfg
        src = StreamSource(
            cfg.recorder.camera_stream,
            StreamSettings.from_config(cfg.stream),
            cfg.camera.width,
            cfg.camera.height,
        )
        clock = StepClock(cfg.scenario.t0, cfg.scenario.dt) if cfg.scenario.t0 >= 0 else None
        last_seq = -1
        try:
            while not self.stop.wait(1.0 / cfg.recorder.camera_hz):
                frame = src.latest_keyframe()
                if frame is None or frame.seq == last_seq:
                    continue
                last_seq = frame.seq
                ok, buf = cv2.imencode(".jpg", frame.image, [int(cv2.IMWRITE_JPEG_QUALITY), 70])
                if not ok:
                    continue
                h, w = frame.image.shape
                k = -1 if clock is None else max(-1, clock.step_at(frame.capture))
                self._on_frame(
                    Frame(stamp=now(), k=k, seq=frame.seq, camera_stamp=frame.capture,
                          width=w, height=h, encoding="jpeg", data=buf.tobytes())
                )  # fmt: skip
                with self._lock:
                    self.received["live_frames"] += 1
        finally:
            src.close()

    def _on_message(self, msg: Message) -> None:
        with self._lock:
            if isinstance(msg, Commands):  # counted as its commands, as they are logged
                self.received["Command"] += len(msg.commands)
            else:
                self.received[type(msg).__name__] += 1
        self.inbox.put(msg)

    def _on_frame(self, msg: Frame) -> None:
        with self._lock:
            self.received["Frame"] += 1
        self.frames.put(msg)

    def stats(self) -> dict[str, Any]:
        """Return {"received", "logged", "dropped"}: counts per message type name."""
        with self._lock:
            received = dict(self.received)
        return {
            "received": received,
            "logged": dict(self.telemetry.logged),
            "dropped": {"messages": self.inbox.dropped, "frames": self.frames.dropped},
        }

    def _health(self) -> None:
        t = now()
        if t - self._last_health < self.cfg.services.health_period_s:
            return
        self._last_health = t
        s = self.stats()
        counters = {f"received.{k}": v for k, v in s["received"].items()}
        counters |= {f"logged.{k}": v for k, v in s["logged"].items()}
        counters |= {f"dropped.{k}": v for k, v in s["dropped"].items()}
        counters |= self.bus.counters()
        counters["cpu_ms"] = process_cpu_ms()
        self.bus.publish(
            keys.health_key(self.cfg.bus.vehicle_id, SERVICE),
            Health(stamp=t, k=-1, service=SERVICE, state="ok", counters=counters),
        )

    def step(self, timeout: float = _WAIT_S) -> int:
        """Log what is queued now (waiting up to ``timeout`` s for something); return how much."""
        items: list[Message] = list(self.inbox.drain())
        frame = self.frames.get(timeout=0.0 if items else timeout)
        if frame is not None:
            items.append(frame)
        for msg in items:
            try:
                self.telemetry.log(msg)
            except Exception:  # a bad message must not stop the recording
                log.exception("cannot log %s", type(msg).__name__)
        return len(items)

    def run(self) -> int:
        """Log until ``stop`` is set, then drain what is queued; return the exit code (0)."""
        while not self.stop.is_set():
            self.step()
            self._health()
        while self.step(timeout=0.0):
            pass
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.recorder --config F [--rrd PATH] [--connect URL]``; exit code."""
    parser = argparse.ArgumentParser(prog="python -m services.recorder", description=__doc__)
    parser.add_argument("--config", help="TOML config merged over the defaults")
    parser.add_argument("--rrd", help="write the recording to this .rrd file")
    parser.add_argument(
        "--connect", help="stream to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy"
    )
    parser.add_argument(
        "--stats", help="JSON file of the counts at exit (default <rrd>.stats.json)"
    )
    parser.add_argument(
        "--ready", help="file created once subscribed (for a launcher that cannot see the token)"
    )
    parser.add_argument("--recording-id", help="Rerun recording id (default: a new one)")
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s recorder %(levelname)s %(message)s"
    )
    if args.rrd is None and args.connect is None:
        print("recorder: nothing to do: give --rrd and/or --connect", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"recorder: configuration refused: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.rrd is not None:
        Path(args.rrd).parent.mkdir(parents=True, exist_ok=True)
    streams = open_stream(
        args.rrd, args.connect, recording_id=args.recording_id, part_s=cfg.recorder.part_s
    )
    telemetry = Telemetry(cfg, streams)
    try:
        bus = open_session(cfg, SERVICE, alive=False)
    except Exception as exc:
        print(f"recorder: cannot open the bus: {exc}", file=sys.stderr)
        telemetry.close()
        return 1
    service: RecorderService | None = None
    try:
        service = RecorderService(cfg, bus, telemetry, stop)
        bus.declare_alive()
        if args.ready:
            Path(args.ready).touch()
        return service.run()
    finally:
        bus.close()
        if service is not None:
            service.step(timeout=0.0)
        telemetry.close()
        stats_path = args.stats or (f"{args.rrd}.stats.json" if args.rrd else None)
        if stats_path is not None and service is not None:
            Path(stats_path).write_text(json.dumps(service.stats(), indent=2))
