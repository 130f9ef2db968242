"""The whole distributed mission: four processes over Zenoh and MAVLink on loopback, the
camera streamed as a BlueROV2 streams it (H.264 over RTP from simplant to vision).

Slow by nature (a real-time mission): one self-triggered run of 45 s mission time, whose
recording Rerun's own command line checks.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from common.config import default_config
from seaservo.demo import run_distributed
from seaservo.loop.mission import run_mission
from seaservo.loop.vision import VisionMeasurer
from seaservo.procs import free_tcp_ports
from seaservo.report import build_summary
from services.recorder.telemetry import Telemetry, open_stream, rerun_executable

DURATION = 45.0


@pytest.fixture(scope="module")
def mission_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("distributed")


@pytest.fixture(scope="module")
def mission(mission_dir: Path) -> dict:
    return run_distributed({}, mission_dir, "selftriggered", duration_s=DURATION, startup_s=8.0)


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
    # Position: the distributed vehicle settles where the one-process loop does.
    assert abs(mission["settled_position_error"] - sim["settled_position_error"]) <= 0.01
    # Heading: held against the current (surge ~0.03 m/s), a lateral error of a few mm is
    # corrected by yawing (1 mm/s sideways at 0.035 rad), so the distributed heading moves
    # by a few 0.01 rad with its measurements' lateral noise (docs/performance.md); the
    # one-process loop, measuring at step starts without lag, hardly turns.
    assert mission["settled_yaw_error"] <= 0.05, mission["settled_yaw_error"]
    # The distributed vehicle lags its commands (limits.thrust_tau_s), its frames are
    # 0.07 s old and its steps jitter; the one-process loop has none of it. During the
    # approach the certified rule re-solves at every uncertified trigger, so those
    # differences show in the solves: 39 and 41 against the loop's 32 in two runs.
    assert abs(mission["solves"] - sim["solves"]) <= 0.35 * sim["solves"]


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


def _rerun_rrd(*argv: str) -> str:
    """Run ``rerun rrd ARGV``; return its stdout and stderr, failing the test on a non-zero
    exit or on any line that warns or errs (Rerun's log levels, its ``⚠️`` advice)."""
    done = subprocess.run(
        [rerun_executable(), "rrd", *argv],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    text = done.stdout + done.stderr
    assert done.returncode == 0, text
    bad = [ln for ln in text.splitlines() if any(w in ln for w in (" WARN ", " ERROR ", "\u26a0"))]
    assert not bad, bad
    return text


def test_the_recording_passes_rerun_verify_and_stats_sorted_compact_and_small(
    mission: dict, mission_dir: Path, tmp_path: Path
) -> None:
    """Rerun's own tools on the mission's recording (the file ``seaservo demo`` writes):
    it verifies, every timeline of every chunk is sorted, ``rrd stats`` sees no excess
    chunks to optimize, and it grows by at most 1.5 MB per mission minute (wake frames
    included) over the recording of the static scene and blueprint alone."""
    rrd = mission_dir / "recording.rrd"
    assert "verified without error" in _rerun_rrd("verify", str(rrd))
    stats = _rerun_rrd("stats", str(rrd))
    assert "every timeline on every chunk is sorted" in stats
    assert "UNSORTED" not in stats and "may be unoptimized" not in stats
    empty = tmp_path / "empty.rrd"
    Telemetry(default_config(), open_stream(str(empty), None)).close()
    per_minute = (rrd.stat().st_size - empty.stat().st_size) / (DURATION / 60.0)
    print(f"recording: {rrd.stat().st_size} B, {per_minute / 1e6:.2f} MB per mission minute")
    assert mission["recorder"]["logged"]["Frame"] >= 0.9 * mission["wakes"]
    assert per_minute <= 1.5e6
