"""Telemetry in Rerun: the recording of a run has one row per message, read back with
Rerun's own reader, for the one-process loop and for the distributed system (recorder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import default_config
from seaservo.demo import run_distributed
from seaservo.loop.mission import run_mission
from seaservo.loop.telemetry import SimTelemetry
from seaservo.rrd import entity_rows, mission_from_recording, read_config, write_plots
from services.recorder.telemetry import (
    ENTITY,
    Telemetry,
    input_entity,
    open_stream,
    power_entity,
    state_entity,
)

SIM_DURATION = 6.0
DIST_DURATION = 15.0


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    rrd = tmp_path_factory.mktemp("sim") / "recording.rrd"
    cfg = default_config()
    tel = SimTelemetry(cfg, Telemetry(cfg, open_stream(str(rrd), None)))
    try:
        result = run_mission(
            cfg,
            "selftriggered",
            on_step=tel.on_step,
            duration_s=SIM_DURATION,
        )
    finally:
        tel.close()
    return rrd, result


def test_sim_recording_has_one_row_per_message(sim_run: tuple[Path, object]) -> None:
    rrd, result = sim_run
    rows = entity_rows(rrd)
    steps, plans = result.steps, len(result.plans)  # type: ignore[attr-defined]
    assert plans >= 2
    assert rows[ENTITY["vehicle"]] == steps + 1  # truth at k = 0..steps
    assert rows[state_entity("psi", "true")] == steps + 1
    assert rows[ENTITY["fov"]] == steps + 1  # the 7 margins in one row
    assert rows[ENTITY["plan"]] == plans  # one predicted trajectory per trigger
    assert rows[ENTITY["d_i"]] == plans
    assert rows[ENTITY["solve_ms"]] == plans
    assert rows[input_entity("r")] == steps  # one command per step, with the box (9)
    assert rows[ENTITY["mavlink"]] == steps
    assert rows[ENTITY["estimate"]] == len(result.measured)  # type: ignore[attr-defined]
    assert rows[power_entity("vision")] == 2 * plans  # awake, then asleep, at each trigger


def test_sim_recording_gives_back_the_mission(sim_run: tuple[Path, object], tmp_path: Path) -> None:
    rrd, result = sim_run
    back = mission_from_recording(rrd)
    assert read_config(rrd).scenario.x_in == default_config().scenario.x_in
    np.testing.assert_allclose(back.states, result.states, atol=1e-12)  # type: ignore[attr-defined]
    np.testing.assert_allclose(back.controls, result.controls, atol=1e-12)  # type: ignore[attr-defined]
    assert back.triggered.tolist() == result.triggered.tolist()  # type: ignore[attr-defined]
    assert [p.d_i for p in back.plans] == [p.d_i for p in result.plans]  # type: ignore[attr-defined]
    files = write_plots([rrd, rrd], tmp_path)
    assert all(f.stat().st_size > 0 for f in files)


def test_sim_recording_carries_a_blueprint(sim_run: tuple[Path, object]) -> None:
    from rerun.chunk import RrdReader

    rrd, _ = sim_run
    assert len(RrdReader(str(rrd)).blueprints()) == 1


@pytest.fixture(scope="module")
def distributed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A short periodic mission: vision awake at every step, a frame of each wake."""
    out = tmp_path_factory.mktemp("distributed")
    summary = run_distributed({}, out, "periodic", duration_s=DIST_DURATION, startup_s=8.0)
    return out / "recording.rrd", summary


def test_recorder_drops_nothing_and_logs_one_row_per_message(
    distributed: tuple[Path, dict],
) -> None:
    rrd, summary = distributed
    stats = summary["recorder"]
    received, logged = stats["received"], stats["logged"]
    assert stats["dropped"] == {"messages": 0, "frames": 0}
    assert received == logged
    rows = entity_rows(rrd)
    assert rows[ENTITY["plan"]] == received["Plan"] >= summary["solves"] > 0
    assert rows[ENTITY["d_i"]] == received["Plan"]
    assert rows[ENTITY["mavlink"]] == received["Command"] >= summary["commands_sent"]
    assert rows[input_entity("u")] == received["Command"]
    assert rows[ENTITY["vehicle"]] == received["Truth"] >= summary["truth_steps"]
    assert rows[ENTITY["image"]] == received["Frame"] > 0
    # the frame of each wake (vision/frame, JPEG): one per ok estimate, and the first one
    # of a wake that gave none; frames travel with congestion control DROP: Zenoh may drop
    # one on a busy link
    assert 0.9 * summary["estimates_ok"] <= received["Frame"] <= summary["estimates"]
    # one row per ok estimate: a frame may legitimately give none (e.g. "poor_fit")
    assert rows[ENTITY["estimate"]] == summary["estimates_ok"] >= 0.9 * summary["estimates"]
    power_rows = rows[power_entity("vision")] + rows.get(power_entity("camera"), 0)
    assert power_rows == received["PowerCommand"]
    assert rows[power_entity("vision")] >= 2 * summary["wakes"] - 1  # awake, asleep
    assert summary["cpu_s"]["recorder"] > 0.0
    assert summary["exit_codes"]["recorder"] == 0


def test_distributed_recording_gives_back_the_summary(distributed: tuple[Path, dict]) -> None:
    from seaservo.report import build_summary

    rrd, summary = distributed
    back = build_summary(mission_from_recording(rrd, steps=summary["steps"]))
    assert back["policy"] == "periodic"
    assert back["solves"] == summary["solves"]
    assert back["triggers"] == summary["triggers"]


def test_recorder_shows_the_pilot_the_live_camera_at_a_low_rate(tmp_path: Path) -> None:
    """``recorder.camera_stream``: the topside recorder reads the camera stream itself and
    logs only its keyframes (1 s GOP), at most ``recorder.camera_hz``."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from seaservo.procs import free_udp_port, nested, peer_port_overrides, write_toml
    from tests._camera_support import Sender, streamer

    port = free_udp_port()
    overrides = {
        **peer_port_overrides(),
        "recorder.camera_stream": f"rtp://127.0.0.1:{port}",
        "recorder.camera_hz": 4.0,
    }
    cfg_file = write_toml(tmp_path / "r.toml", nested(overrides))
    rrd = tmp_path / "live.rrd"
    sender = Sender(streamer(rtp_to=[f"127.0.0.1:{port}"])).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "--config", str(cfg_file), "--rrd", str(rrd)],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    t0 = time.monotonic()
    try:
        time.sleep(9.0)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20.0) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sender.close()
    stats = json.loads(Path(f"{rrd}.stats.json").read_text())
    ran_s = time.monotonic() - t0
    live = stats["received"].get("live_frames", 0)
    # keyframes at 1 per s (the GOP) once the recorder has started (a few seconds on a
    # loaded machine), although 4 per s were allowed: keyframes only, never more than one
    # per second it ran
    assert 3 <= live <= ran_s + 1, (ran_s, stats)
    assert stats["logged"]["Frame"] == live
    assert entity_rows(rrd)[ENTITY["image"]] == live
