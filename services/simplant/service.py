"""The simplant service: the simulated world as a process.

Owns, in one real-time loop on the mission clock (``scenario.t0``, ``scenario.dt``):

- the vehicle: an ArduSub-like MAVLink 2 endpoint (``services.simplant.vehicle``) that the
  actuator commands exactly as it would a real autopilot;
- the plant (6): stepped at every step boundary with the mean of the velocity the vehicle
  actually applied (first-order thrust response, sampled ``simplant.substeps`` times per
  step), plus sway and current (``services.simplant.plant``);
- the camera, rendered at the current true state at ``simplant.camera_fps``: with
  ``simplant.camera_output = "stream"`` all the time, H.264 over RTP to UDP ports and / or
  an RTSP server, as a BlueROV2's camera streams (``services.simplant.stream``); with
  ``"zenoh"``, raw frames on ``simplant/frame`` only while vision asks
  (``vision/camera``), stamped with the wake they answer (unit tests);
- ground truth on ``simplant/truth`` once per step, for tests and telemetry only (no other
  service may use it for control).
"""

from __future__ import annotations

import logging
import threading
from argparse import Namespace
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from common import keys
from common.bus import Bus, Inbox
from common.clock import StepClock, now, process_cpu_ms
from common.config import Config
from common.messages import Frame, Health, PowerCommand, Truth
from common.model import nominal_step
from common.service_main import StopEvent, serve
from services.simplant.camera import UnderwaterCamera
from services.simplant.plant import Plant
from services.simplant.stream import CameraStreamer
from services.simplant.vehicle import ArduSubVehicle

__all__ = ["SimplantService", "main"]

log = logging.getLogger("seaservo.simplant")
SERVICE = "simplant"


class SimplantService:
    """The simulated vehicle, camera and world, on the mission clock."""

    def __init__(self, cfg: Config, bus: Bus, stop: threading.Event | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.vid = cfg.bus.vehicle_id
        self.stop = stop or threading.Event()
        self.dt = cfg.scenario.dt
        self.plant = Plant(cfg)
        self.camera = UnderwaterCamera(cfg, seed=cfg.scenario.seed)
        self.streamer: CameraStreamer | None = None
        sp = cfg.simplant
        if sp.camera_output == "stream":
            self.streamer = CameraStreamer(
                cfg.camera.width,
                cfg.camera.height,
                sp.camera_fps,
                gop=sp.stream_gop,
                preset=sp.stream_preset,
                crf=sp.stream_crf,
                rtp_to=sp.stream_rtp,
                rtsp=sp.stream_rtsp,
            )
        self.vehicle = ArduSubVehicle(cfg.vehicle, thrust_tau_s=cfg.limits.thrust_tau_s)
        self.requests: Inbox[PowerCommand] = Inbox(
            maxsize=keys.inbox_depth("vision", "camera", "simplant")
        )
        bus.subscribe(keys.camera_key(self.vid), PowerCommand, self.requests.put)
        self.camera_on = False
        self.wake_id = 0
        self.seq = 0
        self.k = 0  # the step in progress
        self.counters: dict[str, int] = {"steps": 0, "frames_rendered": 0, "camera_requests": 0}
        self.counters["frames_occluded"] = 0
        self._v_sum = np.zeros(3)
        self._v_n = 0
        self._last_health = 0.0

    def _camera_request(self, req: PowerCommand) -> None:
        if req.target != "camera":
            return
        self.counters["camera_requests"] += 1
        self.camera_on = req.state == "awake"
        if self.camera_on:
            self.wake_id = req.wake_id

    def _state_now(self, t: float, clock: StepClock) -> np.ndarray:
        """Return the true state at ``t`` (m, rad, in G): the last step's state advanced
        over the part of the step already gone by the velocity applied now and by the
        disturbance (current and sway) drifting as it did over the last step, so that a
        frame taken within a step shows the vehicle where the current has moved it by then
        (the step's close applies this step's own disturbance, which differs from the
        last one's by the current's rate bound and the sway's change)."""
        elapsed = max(0.0, min(self.dt, t - clock.time_of(self.k)))
        V = self.vehicle.body_velocity(t)
        x = np.asarray(nominal_step(self.plant.state, V, elapsed), dtype=float)
        last = self.plant.last
        if last is not None:
            x = x + (elapsed / self.dt) * np.asarray(last.omega, dtype=float)
        return x

    def attitude(self, t: float) -> tuple[float, float]:
        """Return (roll, pitch) (rad, FRD) of the vehicle at ``t``: what its motion tilts
        it by (``simplant.pitch_per_surge``, ``roll_per_yaw_rate``; 0 for a level vehicle)."""
        u, _w, r = self.vehicle.body_velocity(t)
        sp = self.cfg.simplant
        return (sp.roll_per_yaw_rate * r, sp.pitch_per_surge * u)

    def _render(self, t: float, clock: StepClock) -> None:
        x = self._state_now(t, clock)
        visible = not self.cfg.simplant.occluded(t - clock.t0)
        if not visible:
            self.counters["frames_occluded"] += 1
        image = self.camera.render(x, self.seq, target_visible=visible, attitude=self.attitude(t))
        self.counters["frames_rendered"] += 1
        if self.streamer is not None:
            grey = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
            self.streamer.push(grey, t)
            self.seq += 1
            return
        encoding = self.cfg.simplant.frame_encoding
        if encoding == "gray8":
            image = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        h, w = image.shape[:2]
        self.bus.publish(
            keys.frame_key(self.vid),
            Frame(
                stamp=now(),
                k=max(-1, self.k),
                seq=self.seq,
                camera_stamp=t,
                wake_id=self.wake_id,
                width=w,
                height=h,
                encoding=encoding,
                data=image.tobytes(),
            ),
        )
        self.seq += 1

    def _step(self, t: float) -> None:
        """Close step ``k``: apply the mean applied velocity to the plant, publish truth."""
        V = self._v_sum / self._v_n if self._v_n else np.zeros(3)
        mean = self.cfg.simplant.current_mean_at(self.k * self.dt)
        if mean is not None:
            self.plant.current_mean = mean
        x = self.plant.step(V)
        self._v_sum[:] = 0.0
        self._v_n = 0
        self.k += 1
        self.counters["steps"] += 1
        dist = self.plant.last
        self.vehicle.set_state(x.tolist(), t)
        self.bus.publish(
            keys.truth_key(self.vid),
            Truth(
                stamp=t,
                k=self.k,
                state=[float(v) for v in x],
                sway=float(dist.v) if dist else 0.0,
                current=[
                    float(v) for v in self.plant.current_velocity(dist.delta_c if dist else 0.0)
                ],
            ),
        )

    def _health(self, t: float) -> None:
        if t - self._last_health < self.cfg.services.health_period_s:
            return
        self._last_health = t
        counters = dict(self.counters)
        counters.update({f"vehicle.{k}": int(v) for k, v in self.vehicle.counters.items()})
        counters["vehicle.armed"] = int(self.vehicle.armed)
        counters["requests_dropped"] = self.requests.dropped
        if self.streamer is not None:
            counters.update({f"stream.{k}": v for k, v in self.streamer.counters.items()})
            if self.streamer.rtsp is not None:
                counters["stream.rtsp_playing"] = self.streamer.rtsp.playing
        counters.update({f"bus.{k}": v for k, v in self.bus.counters().items()})
        counters["cpu_ms"] = process_cpu_ms()
        self.bus.publish(
            keys.health_key(self.vid, SERVICE),
            Health(stamp=t, k=max(-1, self.k), service=SERVICE, state="ok", counters=counters),
        )

    def run(self, clock: StepClock) -> int:
        """Run the world until ``stop`` is set; return the exit code (0).

        Before ``clock.t0`` the plant holds x_in (the mission has not started); the vehicle
        endpoint already answers heartbeats, arming and mode changes.
        """
        sub_dt = self.dt / self.cfg.simplant.substeps
        frame_dt = 1.0 / self.cfg.simplant.camera_fps
        self.vehicle.set_state(self.plant.state.tolist(), now())
        next_sub = clock.t0
        next_frame = 0.0
        # A restarted world starts at the step in progress (from x_in), not at step 0:
        # it does not replay the steps it missed.
        self.k = max(0, clock.step_now())
        streaming = self.streamer is not None
        while not self.stop.is_set():
            t = now()
            camera = streaming or self.camera_on
            wake = min(next_sub, next_frame if camera else next_sub)
            self.vehicle.poll(t, timeout_s=max(0.0, min(0.02, wake - t)))
            for req in self.requests.drain():
                self._camera_request(req)
            t = now()
            if t >= next_sub:
                if t >= clock.t0:
                    self._v_sum += np.asarray(self.vehicle.body_velocity(t), dtype=float)
                    self._v_n += 1
                    while t >= clock.time_of(self.k + 1):
                        self._step(t)
                next_sub = max(next_sub + sub_dt, t - sub_dt)
            if (
                (streaming or self.camera_on)
                and t >= next_frame
                and (streaming or t >= clock.t0 - 1.0)
            ):
                self._render(t, clock)
                # a steady frame rate (as a camera's), not one that slips with each render
                next_frame = max(next_frame + frame_dt, t) if streaming else t + frame_dt
            self._health(t)
        self.vehicle.close()
        if self.streamer is not None:
            self.streamer.close()
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.simplant --config F``: run the simulated world; exit code."""

    def make(cfg: Config, bus: Bus, stop: StopEvent, _args: Namespace) -> Callable[[], int]:
        service = SimplantService(cfg, bus, stop)
        t0 = cfg.scenario.t0 if cfg.scenario.t0 >= 0 else now()
        return lambda: service.run(StepClock(t0, cfg.scenario.dt))

    return serve(SERVICE, __doc__, make, argv)
