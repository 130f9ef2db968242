"""``seaservo calibrate``: the camera's intrinsics and lens distortion from a ChArUco board."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

HELP = (
    "Calibrate the camera from views of a ChArUco board (an image folder, a video or a live "
    "stream) and write the OpenCV calibration file vision loads (camera.calibration_file). "
    "Calibrate in water, behind the camera's flat port. --print-board writes the board to "
    "print at true scale."
)

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo calibrate``."""
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--images", help="a folder of board images (png, jpg, bmp, tif)")
    src.add_argument("--video", help="a video file of the board")
    src.add_argument(
        "--source", help="a live camera: rtsp://..., rtp://HOST:PORT, sdp:PATH or device:N"
    )
    parser.add_argument(
        "--out", default="camera.yaml", help="calibration file to write (default: %(default)s)"
    )
    parser.add_argument(
        "--squares", default="7x5", help="board squares COLSxROWS (default: %(default)s)"
    )
    parser.add_argument(
        "--square-mm", type=float, default=40.0, help="square side, mm (default: %(default)s)"
    )
    parser.add_argument(
        "--marker-mm", type=float, default=30.0, help="marker side, mm (default: %(default)s)"
    )
    parser.add_argument(
        "--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default: %(default)s)"
    )
    parser.add_argument(
        "--every",
        type=float,
        default=0.5,
        help="s between frames taken from a video or a stream (default: %(default)s)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=120.0,
        help="longest time to watch a live source, s (default: %(default)s)",
    )
    parser.add_argument(
        "--max-views", type=int, default=40, help="views to use at most (default: %(default)s)"
    )
    parser.add_argument("--print-board", metavar="PNG", help="write the printable board instead")
    parser.add_argument(
        "--dpi", type=int, default=300, help="resolution of --print-board (default: %(default)s)"
    )


def _fail(text: str, code: int = 2) -> int:
    print(f"seaservo calibrate: {text}", file=sys.stderr)
    return code


def _folder(path: Path) -> Iterator[np.ndarray]:
    import cv2

    files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"no images ({', '.join(_IMAGE_SUFFIXES)}) in {path}")
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if image is None:
            print(f"seaservo calibrate: skipped unreadable {f}", file=sys.stderr)
            continue
        yield image


def _video(path: Path, every_s: float) -> Iterator[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise ValueError(f"cannot open video {path}")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 15.0
    step = max(1, round(every_s * fps))
    i = 0
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                return
            if i % step == 0:
                yield cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            i += 1
    finally:
        cap.release()


def _live(
    spec: str, every_s: float, duration_s: float, width: int, height: int
) -> Iterator[np.ndarray]:
    from common.video import StreamSettings, StreamSource, is_stream_spec
    from services.vision.sources import open_source

    deadline = time.monotonic() + duration_s
    if is_stream_spec(spec):
        src = StreamSource(spec, StreamSettings(), width, height)
        try:
            while time.monotonic() < deadline:
                frame = src.latest()
                if frame is not None:
                    yield frame.image
                time.sleep(every_s)
        finally:
            src.close()
        return
    from common.config import default_config

    capture = open_source(spec, default_config())
    try:
        while time.monotonic() < deadline:
            f = capture.read()
            if f is None:
                return
            yield f.image[:, :, 1] if f.image.ndim == 3 else f.image
            time.sleep(every_s)
    finally:
        capture.close()


def run(args: argparse.Namespace) -> int:
    """Print the board, or calibrate and write ``--out``; return the exit code (0 written,
    1 too few usable views, 2 bad input)."""
    from common.config import default_config
    from common.optics import calibrated_fov_deg, load_calibration
    from seaservo.calibration import CharucoBoard, calibrate, select_views, write_calibration
    from seaservo.commands.target import _png_with_dpi

    try:
        cols, rows = (int(v) for v in args.squares.lower().split("x"))
        board = CharucoBoard(
            (cols, rows), args.square_mm / 1e3, args.marker_mm / 1e3, args.dictionary
        )
    except (ValueError, AttributeError) as exc:
        return _fail(f"bad board: {exc}")
    if args.print_board:
        import cv2

        ok, png = cv2.imencode(".png", board.image(args.dpi / 0.0254))
        if not ok:
            return _fail("PNG encoding failed", 1)
        out = Path(args.print_board)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(_png_with_dpi(png.tobytes(), args.dpi))
        w, h = board.size_m
        print(f"wrote {out}: {cols}x{rows} squares of {args.square_mm:g} mm ({w * 1e3:.0f} x"
              f" {h * 1e3:.0f} mm board) at {args.dpi} dpi; print at 100 % and check a square"
              " with a ruler")  # fmt: skip
        return 0
    cam = default_config().camera
    try:
        if args.images:
            images = _folder(Path(args.images))
        elif args.video:
            images = _video(Path(args.video), args.every)
        elif args.source:
            images = _live(args.source, args.every, args.duration, cam.width, cam.height)
        else:
            return _fail("give --images DIR, --video FILE or --source SPEC (or --print-board)")
        views, size, seen = select_views(board, images, max_views=args.max_views)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    if size is None:
        return _fail("no image came from the source")
    try:
        result = calibrate(views, size)
    except ValueError as exc:
        return _fail(f"{exc} (looked at {seen} images)", 1)
    path = write_calibration(args.out, result, board)
    intr = load_calibration(path, *size)
    a, b = calibrated_fov_deg(intr)
    k1, k2, p1, p2, k3 = (list(result.dist) + [0.0] * 5)[:5]
    print(
        f"calibrated {size[0]}x{size[1]} from {result.views} views ({result.corners} corners) of"
        f" {seen} images: fx {result.K[0, 0]:.1f} fy {result.K[1, 1]:.1f} cx {result.K[0, 2]:.1f}"
        f" cy {result.K[1, 2]:.1f} px, k1 {k1:.4f} k2 {k2:.4f} p1 {p1:.5f} p2 {p2:.5f}"
        f" k3 {k3:.4f}; RMS reprojection error {result.rms_px:.3f} px; wrote {path}\n"
        f"the lens sees {a:.2f} x {b:.2f} deg whole: set camera.a_deg <= {a:.2f} and"
        f' camera.b_deg <= {b:.2f} with camera.calibration_file = "{path}"'
    )
    if result.rms_px > 1.0:
        print("seaservo calibrate: RMS above 1 px: check the print scale, focus and motion blur",
              file=sys.stderr)  # fmt: skip
    return 0
