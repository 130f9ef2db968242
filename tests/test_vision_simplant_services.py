"""The vision and simplant processes keep their contracts with fake peers on loopback.

vision: asleep it asks for no frames; a wake turns the camera on with that wake's id, the
first fresh frame gives an ok estimate of the rendered pose, and then the camera goes off;
frames of another wake are not used; malformed payloads on its keys are dropped.
simplant: frames only while the camera is asked for, stamped with the wake they answer;
truth at every step; malformed payloads on the camera key are dropped.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest

from common import keys
from common.bus import Inbox, open_session
from common.clock import now
from common.config import build_config
from common.messages import Estimate, Frame, Health, Message, PowerCommand, Truth
from seaservo.procs import (
    ZENOH_CAMERA,
    ProcessGroup,
    ServiceSpec,
    nested,
    peer_port_overrides,
    write_toml,
)
from services.simplant.camera import UnderwaterCamera

M = TypeVar("M", bound=Message)
TIMEOUT_S = 10.0


def next_message(inbox: Inbox[M], timeout: float = TIMEOUT_S) -> M:
    msg = inbox.get(timeout=timeout)
    if msg is None:
        pytest.fail(f"no message within {timeout} s")
    return msg


def frame_msg(image: np.ndarray, wake_id: int, k: int = 0) -> Frame:
    h, w = image.shape[:2]
    return Frame(
        stamp=now(), k=k, seq=k, camera_stamp=now(), wake_id=wake_id, width=w, height=h,
        encoding="bgr8", data=image.tobytes(),
    )  # fmt: skip


def test_vision_estimates_once_per_wake_and_survives_bad_payloads(tmp_path: Path) -> None:
    table = nested({**peer_port_overrides(), **ZENOH_CAMERA, "services.health_period_s": 0.3})
    cfg = build_config(table)
    cfg_file = write_toml(tmp_path / "v.toml", table)
    vid = cfg.bus.vehicle_id
    planner = open_session(cfg, "planner")
    simplant = open_session(cfg, "simplant")
    camera_cmds: Inbox[PowerCommand] = Inbox(maxsize=100)
    estimates: Inbox[Estimate] = Inbox(maxsize=100)
    health: Inbox[Health] = Inbox(maxsize=100)
    simplant.subscribe(keys.camera_key(vid), PowerCommand, camera_cmds.put)
    planner.subscribe(keys.estimate_key(vid), Estimate, estimates.put)
    planner.subscribe(keys.health_key(vid, "vision"), Health, health.put)
    x = np.array(cfg.scenario.x_in)
    image = UnderwaterCamera(cfg, seed=1).render(x, 0)
    try:
        with ProcessGroup([ServiceSpec("vision")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(planner, timeout=30.0)
            # Asleep: a frame is not processed, no camera request is made.
            simplant.publish(keys.frame_key(vid), frame_msg(image, wake_id=0))
            assert camera_cmds.get(timeout=0.5) is None
            # A wake, with the planner's prediction.
            wake = PowerCommand(stamp=now(), k=0, target="vision", state="awake", wake_id=7,
                                predicted=[float(v) for v in x])  # fmt: skip
            planner.publish(keys.power_key(vid), wake)
            on = next_message(camera_cmds)
            assert on.state == "awake" and on.wake_id == 7
            # The routes exist now: malformed payloads on both of vision's keys.
            planner.session.put(keys.power_key(vid), b"\xc1 not msgpack")
            simplant.session.put(keys.frame_key(vid), b"\x93\x01\x02")
            # A frame of another wake is not used; the fresh one is.
            simplant.publish(keys.frame_key(vid), frame_msg(image, wake_id=6, k=1))
            simplant.publish(keys.frame_key(vid), frame_msg(image, wake_id=7, k=2))
            est = next_message(estimates)
            assert est.ok and est.wake_id == 7 and est.k == 2, est
            assert np.linalg.norm(np.array(est.state[:3]) - x[:3]) < 0.02
            assert abs(est.state[3] - x[3]) < 0.02
            off = next_message(camera_cmds)
            assert off.state == "asleep"
            # A frame with no target in it gets a "not ok" answer with the reason, never a
            # crash (a frame whose size does not match its header is refused by the bus).
            planner.publish(keys.power_key(vid), PowerCommand(
                stamp=now(), k=3, target="vision", state="awake", wake_id=8))  # fmt: skip
            assert next_message(camera_cmds).wake_id == 8
            blank = np.full_like(image, 40)
            simplant.publish(keys.frame_key(vid), frame_msg(blank, wake_id=8, k=3))
            est2 = next_message(estimates)
            assert not est2.ok and est2.reason in ("blank_frame", "no_target"), est2
            planner.publish(keys.power_key(vid), PowerCommand(
                stamp=now(), k=4, target="vision", state="asleep", wake_id=8))  # fmt: skip
            deadline = time.monotonic() + TIMEOUT_S
            counters: dict[str, int] = {}
            while time.monotonic() < deadline:
                h = next_message(health)
                counters = h.counters
                if counters.get("bus.rejected", 0) >= 2 and h.state == "asleep":
                    break
            assert counters.get("bus.rejected", 0) >= 2, counters
            assert counters["frames_processed"] == 2  # the fresh frame and the blank one
            assert counters["frames_stale"] == 1
            results = group.stop()
            assert results["vision"].returncode == 0
    finally:
        planner.close()
        simplant.close()


def test_simplant_renders_only_while_asked_and_steps_the_world(tmp_path: Path) -> None:
    table = nested({**peer_port_overrides(), **ZENOH_CAMERA, "services.health_period_s": 0.3,
                    "scenario.t0": time.monotonic() + 3.0})  # fmt: skip
    cfg = build_config(table)
    cfg_file = write_toml(tmp_path / "s.toml", table)
    vid = cfg.bus.vehicle_id
    vision = open_session(cfg, "vision")
    frames: Inbox[Frame] = Inbox(maxsize=200)
    truth: Inbox[Truth] = Inbox(maxsize=200)
    health: Inbox[Health] = Inbox(maxsize=100)
    vision.subscribe(keys.frame_key(vid), Frame, frames.put)
    vision.subscribe(keys.truth_key(vid), Truth, truth.put)
    vision.subscribe(keys.health_key(vid, "simplant"), Health, health.put)
    try:
        with ProcessGroup([ServiceSpec("simplant")], config=cfg_file, log_dir=tmp_path) as group:
            group.wait_alive(vision, timeout=30.0)
            assert frames.get(timeout=1.0) is None  # nobody asked
            vision.publish(keys.camera_key(vid), PowerCommand(
                stamp=now(), k=0, target="camera", state="awake", wake_id=3))  # fmt: skip
            f = next_message(frames)
            assert f.wake_id == 3 and (f.width, f.height) == (640, 480)
            vision.session.put(keys.camera_key(vid), b"\xff\xfe garbage")  # route exists now
            assert f.encoding == "gray8" and len(f.data) == 640 * 480  # simplant.frame_encoding
            vision.publish(keys.camera_key(vid), PowerCommand(
                stamp=now(), k=0, target="camera", state="asleep", wake_id=0))  # fmt: skip
            time.sleep(0.5)
            frames.drain()
            assert frames.get(timeout=1.0) is None  # off again
            # the world steps once per dt after t0, with no command: x stays near x_in
            first = next_message(truth)
            second = next_message(truth)
            assert second.k == first.k + 1
            assert abs(second.stamp - first.stamp - cfg.scenario.dt) < 0.1
            moved = np.linalg.norm(np.array(second.state) - np.array(cfg.scenario.x_in))
            assert moved < 0.05  # only the current moves it
            deadline = time.monotonic() + TIMEOUT_S
            h = next_message(health)
            while h.counters.get("bus.rejected", 0) < 1 and time.monotonic() < deadline:
                h = next_message(health)
            assert h.counters.get("bus.rejected", 0) >= 1, h.counters
            assert h.counters["frames_rendered"] >= 1
            assert group.stop()["simplant"].returncode == 0
    finally:
        vision.close()
