"""The vision process on a camera stream: one connection for the whole run, an immediate
answer while the camera is down, the frame of each wake for the pilot, CPU per power state."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from common import keys
from common.bus import Bus, Inbox, open_session
from common.clock import now
from common.config import Config, build_config
from common.messages import CAMERA_UNAVAILABLE, Estimate, Frame, Health, PowerCommand
from seaservo.procs import (
    ProcessGroup,
    ServiceSpec,
    free_udp_port,
    nested,
    peer_port_overrides,
    write_toml,
)
from tests._bus_support import first_match
from tests._camera_support import Sender, streamer


def wake(wake_id: int) -> PowerCommand:
    return PowerCommand(stamp=now(), k=0, target="vision", state="awake", wake_id=wake_id)


def planner_side(cfg: Config) -> tuple[Bus, Inbox[Estimate], Inbox[Health], Inbox[Frame]]:
    """Open the planner's session and return it with inboxes of vision's estimates, Health
    and wake frames (the caller closes the session)."""
    vid = cfg.bus.vehicle_id
    planner = open_session(cfg, "planner")
    estimates: Inbox[Estimate] = Inbox(maxsize=100)
    health: Inbox[Health] = Inbox(maxsize=100)
    frames: Inbox[Frame] = Inbox(maxsize=10)
    planner.subscribe(keys.estimate_key(vid), Estimate, estimates.put)
    planner.subscribe(keys.health_key(vid, "vision"), Health, health.put)
    planner.subscribe(keys.wake_frame_key(vid), Frame, frames.put)
    return planner, estimates, health, frames


def test_vision_on_a_stream_answers_at_once_while_the_camera_is_down_then_estimates(
    tmp_path: Path,
) -> None:
    port = free_udp_port()
    overrides = {
        **peer_port_overrides(),
        "vision.source": f"rtp://127.0.0.1:{port}",
        "stream.timeout_s": 1.0,
        "services.health_period_s": 0.3,
    }
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "v.toml", nested(overrides))
    vid = cfg.bus.vehicle_id
    planner, estimates, health, frames = planner_side(cfg)
    sender: Sender | None = None
    try:
        with ProcessGroup([ServiceSpec("vision")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(planner, timeout=30.0)
            # no camera yet: the wake is answered at once, and Health says why
            t0 = now()
            planner.publish(keys.power_key(vid), wake(1))
            est = first_match(estimates, lambda e: e.wake_id == 1, timeout=5.0)
            assert est is not None and not est.ok and est.reason == CAMERA_UNAVAILABLE
            assert est.stamp - t0 < 1.0
            h = first_match(health, lambda m: bool(m.alarms), timeout=5.0)
            assert h is not None and "camera stream" in h.alarms[0], h
            assert h.state == "degraded"
            # the camera starts streaming (as BlueOS's would): the next wake estimates
            sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
            ok = None
            for wid in range(2, 40):
                planner.publish(keys.power_key(vid), wake(wid))
                ok = first_match(estimates, lambda e, w=wid: e.wake_id == w, timeout=2.0)
                if ok is not None and ok.ok:
                    break
                time.sleep(0.3)
            assert ok is not None and ok.ok, ok
            assert np.linalg.norm(np.array(ok.state[:3]) - [-0.9, 0.1, 0.05]) < 0.01
            assert ok.frame_stamp <= ok.stamp
            # the frame it came from, for the pilot: JPEG of the camera's size
            f = first_match(frames, lambda m: m.wake_id == ok.wake_id, timeout=2.0)
            assert f is not None and f.encoding == "jpeg"
            img = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert img.shape == (480, 640)
            # asleep again: the stream stays connected, vision decodes nothing more
            planner.publish(keys.power_key(vid), PowerCommand(
                stamp=now(), k=0, target="vision", state="asleep", wake_id=0))  # fmt: skip
            time.sleep(1.0)
            health.drain()
            h1 = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            time.sleep(1.5)
            health.drain()
            h2 = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            assert h1 is not None and h2 is not None
            assert h2.counters["stream.connected"] == 1 and h2.counters["stream.connects"] == 1
            assert h2.counters["stream.decoded_frames"] == h1.counters["stream.decoded_frames"]
            # the port is still read (datagrams kept raw), nothing is depacketized
            assert h2.counters["stream.datagrams"] > h1.counters["stream.datagrams"]
            assert h2.counters["stream.packets"] == h1.counters["stream.packets"]
            assert h2.counters["camera_unavailable"] >= 1 and h2.counters["wake_frames"] >= 1
            for c in ("cpu_ms.asleep", "cpu_ms.awake", "wall_ms.asleep", "wall_ms.awake"):
                assert c in h2.counters
            assert group.stop()["vision"].returncode == 0
    finally:
        if sender is not None:
            sender.close()
        planner.close()


def test_vision_decodes_the_kept_packets_before_the_next_wake_so_the_wake_decodes_few(
    tmp_path: Path,
) -> None:
    port = free_udp_port()
    t0 = now() + 2.0  # the mission clock: step k starts at t0 + 0.15 k
    overrides = {
        **peer_port_overrides(),
        "vision.source": f"rtp://127.0.0.1:{port}",
        "scenario.t0": t0,
        "vision.predecode_lead_s": 0.1,
        "services.health_period_s": 0.05,
    }
    cfg = build_config(None, overrides)
    cfg_file = write_toml(tmp_path / "v.toml", nested(overrides))
    vid = cfg.bus.vehicle_id
    planner, estimates, health, frames = planner_side(cfg)
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
    try:
        with ProcessGroup([ServiceSpec("vision")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(planner, timeout=30.0)
            ok = None
            for wid in range(1, 40):  # until the stream's first keyframe decodes
                planner.publish(keys.power_key(vid), wake(wid))
                ok = first_match(estimates, lambda e, w=wid: e.wake_id == w, timeout=2.0)
                if ok is not None and ok.ok:
                    break
                time.sleep(0.3)
            assert ok is not None and ok.ok, ok
            assert {"power_rx", "frame_wait", "decode", "detect", "pose"} <= set(ok.timing_ms)
            assert all(v >= 0 for v in ok.timing_ms.values())
            # asleep until a step 1.2 s ahead: vision decodes the group 0.1 s before it
            k_next = int((now() + 1.2 - t0) / 0.15) + 1
            t_wake = t0 + 0.15 * k_next - 0.06
            planner.publish(keys.power_key(vid), PowerCommand(
                stamp=now(), k=0, target="vision", state="asleep", wake_id=wid,
                until_k=k_next))  # fmt: skip
            # the wake frame was kept off the latency path and goes out at the asleep command
            f = first_match(frames, lambda m: m.wake_id == wid, timeout=2.0)
            assert f is not None and f.encoding == "jpeg"
            # asleep for more than a step, the receiver rests at once: it keeps the
            # datagrams raw, with no pass that depacketizes (it did each frame for 1 s)
            time.sleep(0.25)
            health.drain()
            h_rest = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            time.sleep(max(0.0, t_wake - 0.2 - now()))
            health.drain()
            h_late = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            assert h_rest is not None and h_late is not None
            assert h_late.stamp - h_rest.stamp > 0.5
            assert h_late.counters["stream.awake_passes"] == h_rest.counters["stream.awake_passes"]
            time.sleep(max(0.0, t_wake - 0.02 - now()))
            health.drain()
            h = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            assert h is not None and h.counters["predecodes"] == 1, h
            decoded_before = h.counters["stream.decoded_frames"]
            planner.publish(keys.power_key(vid), wake(wid + 1))
            est = first_match(estimates, lambda e: e.wake_id == wid + 1, timeout=2.0)
            assert est is not None and est.ok, est
            health.drain()
            h2 = first_match(health, lambda m: m.state == "asleep", timeout=3.0)
            assert h2 is not None
            # the wake decoded the packets since the pre-decode (a frame or two at 15 fps)
            assert h2.counters["stream.decoded_frames"] - decoded_before <= 3, (h, h2)
            assert group.stop()["vision"].returncode == 0
    finally:
        sender.close()
        planner.close()
