"""The closed loop through the camera: the planner sees only what vision makes of frames."""

from __future__ import annotations

import json
from pathlib import Path

from common.config import default_config
from seaservo.cli import main
from seaservo.loop.mission import run_mission
from seaservo.loop.vision import VisionMeasurer
from seaservo.report import build_summary


def test_selftriggered_loop_through_vision_converges_with_one_frame_per_trigger() -> None:
    cfg = default_config()
    st_m = VisionMeasurer(cfg, seed=cfg.scenario.seed)
    st = build_summary(run_mission(cfg, "selftriggered", measurer=st_m, duration_s=45.0))
    per_m = VisionMeasurer(cfg, seed=cfg.scenario.seed)
    per = build_summary(run_mission(cfg, "periodic", measurer=per_m, duration_s=45.0))
    assert st["converged"] and per["converged"]
    assert st["max_state_violation"] == 0.0 and per["max_state_violation"] == 0.0
    # one frame per trigger, plus one per failed measurement (retried at the next step)
    assert st["vision_frames"] == st["solves"] + st["failed_measurements"]
    assert st["vision_frames"] <= 0.4 * per["vision_frames"]
    assert st["estimate_error"]["median"] < 0.01
    assert st["estimate_error"]["yaw_median"] < 0.0087  # 0.5 deg


def test_sim_command_with_vision_reports_frames_and_estimate_error(tmp_path: Path) -> None:
    rc = main(["sim", "--vision", "--out", str(tmp_path), "--duration", "20"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["vision_frames"] >= summary["solves"] > 0
    assert set(summary["estimate_error"]) >= {"median", "p95"}
    assert rc in (0, 1)  # 20 s may be too short to settle; the files are what is checked
