"""The whole distributed mission: four processes over Zenoh and MAVLink on loopback, the
camera streamed as a BlueROV2 streams it (H.264 over RTP from simplant to vision).

Slow by nature (a real-time mission): one self-triggered run of 45 s mission time.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import default_config
from common.procs import free_tcp_ports
from seaservo.demo import run_distributed
from seaservo.loop.mission import run_mission
from seaservo.loop.vision import VisionMeasurer
from seaservo.report import build_summary

DURATION = 45.0


@pytest.fixture(scope="module")
def mission(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out: Path = tmp_path_factory.mktemp("distributed")
    return run_distributed({}, out, "selftriggered", duration_s=DURATION, startup_s=8.0)


def test_distributed_mission_converges_without_violation(mission: dict) -> None:
    assert mission["converged"], mission["settled_error"]
    assert mission["max_state_violation"] == 0.0
    assert mission["max_input_violation"] == 0.0
    assert mission["truth_steps"] >= mission["steps"] - 1  # simplant stepped the whole time
    assert all(code == 0 for code in mission["exit_codes"].values()), mission["exit_codes"]


def test_vision_slept_between_wakes_while_the_camera_streamed(mission: dict) -> None:
    cam = mission["camera"]
    assert cam["transport"] == "rtp-h264" and cam["stream_losses"] == 0, cam
    # the camera streamed all the time (15 fps), vision processed a frame only per wake
    assert mission["frames_rendered"] >= 0.9 * 15.0 * DURATION
    assert mission["vision_frames"] == mission["estimates"]  # every frame processed answered
    assert mission["vision_frames"] <= 0.4 * mission["steps"]
    # asleep it only kept the compressed packets: its CPU per second asleep is a small
    # fraction of its CPU per second awake (decoding and detecting)
    assert cam["asleep_to_awake_cpu_rate"] <= 0.10, cam
    assert cam["decoded_frames"] >= mission["vision_frames"]
    assert cam["wake_to_estimate_ms"]["median"] <= 60.0, cam
    # every estimate came from the newest frame at its wake: never an old one
    assert cam["frame_age_at_wake_ms"]["max"] <= 1e3 * (2 / 15.0 + 0.07) + 50.0, cam


def test_actuator_drove_the_vehicle_over_mavlink(mission: dict) -> None:
    assert mission["mavlink_commands"] >= mission["steps"] * 0.9
    assert mission["commands_sent"] >= mission["steps"] * 0.95


def test_distributed_run_agrees_with_the_one_process_loop(mission: dict) -> None:
    cfg = default_config()
    sim = build_summary(
        run_mission(
            cfg,
            "selftriggered",
            measurer=VisionMeasurer(cfg, seed=cfg.scenario.seed),
            duration_s=DURATION,
        )
    )
    assert abs(mission["final_error"] - sim["final_error"]) <= 0.02
    assert abs(mission["solves"] - sim["solves"]) <= 0.1 * sim["solves"]


def test_manual_control_mode_flies_the_reference_mission(tmp_path: Path) -> None:
    """MANUAL mode with MANUAL_CONTROL sticks (the mode a vehicle without DVL needs), as
    the vehicle's GCS (ArduSub takes MANUAL_CONTROL only from its GCS ids), the camera read
    over RTSP as from BlueOS's camera manager on the vehicle."""
    (port,) = free_tcp_ports(1)
    table = {
        "mavlink": {"command_mode": "manual_control", "identity": "gcs"},
        "simplant": {"stream_rtp": [], "stream_rtsp": f"127.0.0.1:{port}/video0"},
        "vision": {"source": f"rtsp://127.0.0.1:{port}/video0"},
    }
    s = run_distributed(table, tmp_path, "selftriggered", duration_s=30.0, startup_s=8.0)
    assert s["max_state_violation"] == 0.0 and s["max_input_violation"] == 0.0
    assert s["settled_error"] <= 0.1, s["settled_error"]
    assert s["mavlink_commands"] >= s["steps"] * 0.9
    assert s["camera"]["transport"] == "rtsp" and s["camera"]["stream_losses"] == 0, s["camera"]
    assert s["vision_frames"] == s["estimates"] <= 0.5 * s["steps"]
