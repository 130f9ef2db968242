"""A recorded mission video reproduces the live estimates; the frame sources share one
interface; the closed-loop measurer sees only rendered frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import default_config
from seaservo.cli import main
from seaservo.loop.frames import SimulatedSource
from seaservo.loop.vision import VisionMeasurer
from services.simplant.camera import UnderwaterCamera
from services.vision.estimator import PoseEstimate, PoseEstimator
from services.vision.sources import (
    VideoFileSource,
    VideoWriter,
    open_source,
    read_states_csv,
)

CFG = default_config()


def test_recorded_video_reproduces_the_live_estimates(tmp_path: Path) -> None:
    video = tmp_path / "mission.mkv"
    assert main(["video", "--out", str(video), "--frames", "12", "--seed", "4"]) == 0
    states = read_states_csv(video.with_name(video.name + ".states.csv"))
    assert states.shape == (12, 4) and np.allclose(states[0], CFG.scenario.x_in)
    est = PoseEstimator(CFG)
    live_src = SimulatedSource(UnderwaterCamera(CFG, 4), states, CFG.scenario.dt)
    live = [est.estimate(f.image) for f in live_src]
    with VideoFileSource(video) as src:
        replay = [est.estimate(f.image) for f in src]
    assert len(replay) == len(live) == 12
    for a, b in zip(live, replay, strict=True):
        assert isinstance(a, PoseEstimate) and isinstance(b, PoseEstimate)
        assert np.array_equal(a.x, b.x)  # FFV1 is lossless: bit-identical estimates


def test_lossy_recording_stays_close_to_the_live_estimates(tmp_path: Path) -> None:
    cam = UnderwaterCamera(CFG, 1)
    est = PoseEstimator(CFG)
    states = [[-1.0 + 0.05 * k, 0.1, 0.0, 0.05] for k in range(5)]
    video = tmp_path / "m.avi"
    with VideoWriter(video, 10.0, (640, 480), codec="mjpg") as rec:
        for k, x in enumerate(states):
            rec.write(cam.render(x, k))
    with open_source(f"file:{video}", CFG) as src:
        for k, frame in enumerate(src):
            a = est.estimate(cam.render(states[k], k))
            b = est.estimate(frame.image)
            assert isinstance(a, PoseEstimate) and isinstance(b, PoseEstimate)
            assert np.allclose(a.x, b.x, atol=0.01)


def test_bad_sources_are_refused_clearly(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        VideoFileSource(tmp_path / "missing.mkv")
    with pytest.raises(ValueError, match="unknown frame source"):
        open_source("webcam", CFG)
    bad = tmp_path / "t.csv"
    bad.write_text("k,chi,y\n0,1,2\n")
    with pytest.raises(ValueError, match="needs columns"):
        read_states_csv(bad)
    assert main(["video", "--out", str(tmp_path / "x.mkv"), "--trajectory", str(bad)]) == 2


def test_vision_measurer_counts_frames_and_errors() -> None:
    m = VisionMeasurer(CFG, seed=2)
    x = np.asarray(CFG.scenario.x_in)
    first = m.measure(x, None, 0)
    assert first.state is not None and np.allclose(first.state, x, atol=0.02)
    away = m.measure(np.array([-0.8, 0.0, 0.0, 1.0]), None, 1)
    assert away.state is None and away.reason == "no_target"
    assert m.frames == 2 and m.failures == {"no_target": 1}
    summary = m.error_summary()
    assert summary["position_m"]["median"] < 0.02


def test_target_command_writes_png_with_dpi_and_svg(tmp_path: Path) -> None:
    assert main(["target", "--out", str(tmp_path), "--dpi", "150"]) == 0
    png = (tmp_path / "target.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and b"pHYs" in png[:64]
    ppm = int.from_bytes(png[png.index(b"pHYs") + 4 : png.index(b"pHYs") + 8], "big")
    assert ppm == round(150 / 0.0254)
    svg = (tmp_path / "target.svg").read_text()
    assert 'width="333.3333mm"' in svg and svg.count("<rect") > 10
