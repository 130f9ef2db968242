"""``seaservo calibrate`` recovers a lens from underwater views of a ChArUco board rendered
through that lens, and writes the file vision loads."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.config import default_config
from common.optics import load_calibration
from seaservo.calibration import CharucoBoard, board_corners
from seaservo.cli import main
from services.simplant.camera import UnderwaterCamera
from tests._camera_support import write_calibration

DIST = np.array([[-0.28, 0.09, 0.0006, -0.0004, -0.015]])


@pytest.fixture(scope="module")
def board_views(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A folder of 30 rendered views of the default board through a known lens, from
    0.35-0.7 m, turned and tilted up to ~25 deg, over the whole frame."""
    d = tmp_path_factory.mktemp("calib")
    lens = write_calibration(d / "true.yaml", dist=DIST)
    cfg = default_config(camera__calibration_file=str(lens), camera__a_deg=60.0, camera__b_deg=46.0)
    board = CharucoBoard()
    cam = UnderwaterCamera(cfg, seed=4, layout=board)
    rng = np.random.default_rng(21)
    images = d / "views"
    images.mkdir()
    n = 0
    while n < 30:
        rng_d = rng.uniform(0.35, 0.7)
        x = [-rng_d, rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(-0.6, 0.6)]
        att = (float(rng.uniform(-0.4, 0.4)), float(rng.uniform(-0.4, 0.4)))
        # ChArUco corners are found in partial views too: the board may leave the frame,
        # which is how a calibration reaches the frame's corners
        centre, depth = cam.marker_corners_px(x, attitude=att)
        if np.any(depth <= 0.1) or not cam.intrinsics.contains(centre.mean(axis=0), 40.0):
            continue
        cv2.imwrite(str(images / f"view{n:02d}.png"), cam.render(x, n, attitude=att))
        n += 1
    return images, lens


def test_calibrate_recovers_the_lens_from_rendered_underwater_views(
    board_views: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    images, lens = board_views
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "--images", str(images), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert "RMS reprojection error" in report and "camera.a_deg <=" in report
    got, truth = load_calibration(out, 640, 480), load_calibration(lens, 640, 480)
    print(report, got)
    for name in ("fx", "fy", "cx", "cy"):
        assert math.isclose(getattr(got, name), getattr(truth, name), abs_tol=2.0), name

    # the lens as a whole: where it images points across the frame; the frame's corners,
    # which few views reach, are the least constrained (as in any real calibration)
    def lens_error(x0: float, x1: float, y0: float, y1: float) -> float:
        grid = np.stack(np.meshgrid(np.linspace(x0, x1, 12), np.linspace(y0, y1, 9)), -1)
        pts = grid.reshape(-1, 2)
        return float(np.abs(got.distort(truth.undistort(pts)) - pts).max())

    assert lens_error(64, 576, 48, 432) < 0.5  # the central 80 %
    assert lens_error(0, 639, 0, 479) < 3.0
    rms = float(report.split("RMS reprojection error ")[1].split(" px")[0])
    assert rms < 0.5
    # the file is what vision loads, with angles of view the lens really has
    cfg = default_config(camera__calibration_file=str(out), camera__a_deg=60.0, camera__b_deg=46.0)
    assert cfg.camera.calibration_file == str(out)


def test_the_printable_board_is_at_true_scale_and_detectable(tmp_path: Path) -> None:
    png = tmp_path / "board.png"
    assert main(["calibrate", "--print-board", str(png), "--dpi", "200"]) == 0
    data = png.read_bytes()
    assert b"pHYs" in data[:100]  # the DPI travels with the file
    image = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    board = CharucoBoard()
    px_per_m = 200 / 0.0254
    assert abs(image.shape[1] - (0.28 + 0.04) * px_per_m) <= 2  # 7 x 40 mm + 2 x 20 mm
    found = board_corners(board, image)
    assert found is not None and len(found[0]) == 6 * 4  # every inner corner


def test_calibrate_says_what_is_wrong_with_bad_input(
    tmp_path: Path, board_views: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["calibrate", "--images", str(empty)]) == 2
    assert "no images" in capsys.readouterr().err
    few = tmp_path / "few"
    few.mkdir()
    images, _ = board_views
    for f in sorted(images.iterdir())[:3]:
        (few / f.name).write_bytes(f.read_bytes())
    assert main(["calibrate", "--images", str(few), "--out", str(tmp_path / "c.yaml")]) == 1
    assert "at least 6" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()
    assert main(["calibrate", "--squares", "7by5", "--images", str(images)]) == 2
    assert main(["calibrate"]) == 2


def test_calibrate_from_a_video_and_from_a_live_stream(
    board_views: tuple[Path, Path], tmp_path: Path
) -> None:
    import threading
    import time

    from seaservo.procs import free_udp_port
    from services.simplant.stream import CameraStreamer
    from services.vision.sources import VideoWriter

    images, lens = board_views
    frames = [cv2.imread(str(f)) for f in sorted(images.iterdir())]
    truth = load_calibration(lens, 640, 480)
    video = tmp_path / "board.mkv"
    with VideoWriter(video, 10.0, (640, 480)) as rec:
        for f in frames:
            rec.write(f)
    out = tmp_path / "from_video.yaml"
    assert main(["calibrate", "--video", str(video), "--every", "0.1", "--out", str(out)]) == 0
    assert abs(load_calibration(out, 640, 480).fx - truth.fx) < 2.0
    # the same views streamed as H.264 over RTP, as the vehicle's camera would send them
    port = free_udp_port()
    st = CameraStreamer(640, 480, 10.0, gop=10, preset="ultrafast", crf=18,
                        rtp_to=[f"127.0.0.1:{port}"])  # fmt: skip
    stop = threading.Event()

    def send() -> None:
        i = 0
        while not stop.wait(0.1):
            grey = cv2.cvtColor(frames[(i // 4) % len(frames)], cv2.COLOR_BGR2GRAY)
            st.push(grey, time.monotonic())  # each view for 0.4 s
            i += 1

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    out = tmp_path / "from_stream.yaml"
    try:
        code = main(["calibrate", "--source", f"rtp://127.0.0.1:{port}", "--every", "0.3",
                     "--duration", "14", "--out", str(out)])  # fmt: skip
    finally:
        stop.set()
        sender.join()
        st.close()
    assert code == 0
    got = load_calibration(out, 640, 480)
    assert abs(got.fx - truth.fx) < 3.0 and abs(got.cx - truth.cx) < 3.0
