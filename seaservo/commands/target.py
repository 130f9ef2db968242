"""``seaservo target``: write the fiducial target at true scale (PNG with DPI, and SVG)."""

from __future__ import annotations

import argparse
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

HELP = "Write the printable target (PNG at true scale with DPI metadata, and SVG)."

#: Space below the plate for the caption and the 50 mm scale bar, m.
_CAPTION_M = 0.03
_SCALE_BAR_M = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo target``."""
    from seaservo.commands._common import add_config_arguments

    add_config_arguments(parser)
    parser.add_argument("--out", default="runs/target", help="output directory")
    parser.add_argument("--dpi", type=int, help="PNG resolution (default: target.print_dpi)")


def _png_with_dpi(png: bytes, dpi: int) -> bytes:
    """Return ``png`` with a pHYs chunk (pixels per metre) inserted after IHDR."""
    ppm = round(dpi / 0.0254)
    data = struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", len(data)) + b"pHYs" + data
    chunk += struct.pack(">I", zlib.crc32(b"pHYs" + data) & 0xFFFFFFFF)
    ihdr_end = 8 + 4 + 4 + 13 + 4  # signature, IHDR length, type, data, CRC
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def _caption(layout_name: str, marker_id: int, side_mm: float, plate_mm: float) -> str:
    return (
        f"seaservo target {layout_name} id {marker_id}: black square {side_mm:.1f} mm, "
        f"plate {plate_mm:.1f} mm. Print at 100 %; bar = {_SCALE_BAR_M * 1e3:.0f} mm"
    )


def run(args: argparse.Namespace) -> int:
    """Write ``target.png`` and ``target.svg`` into ``--out``; return 0."""
    import cv2

    from common.target import TargetLayout
    from seaservo.commands._common import config_from_args

    cfg = config_from_args(args)
    layout = TargetLayout.from_config(cfg)
    dpi = int(args.dpi or cfg.target.print_dpi)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    grid = layout.module_grid()
    plate = 2.0 * layout.plate_half_m
    ppm = dpi / 0.0254
    width_px = round(plate * ppm)
    height_px = round((plate + _CAPTION_M) * ppm)
    img = np.full((height_px, width_px), 255, dtype=np.uint8)
    origin = layout.margin_modules * layout.module_m  # marker's top-left inside the plate, m
    for r, c in zip(*np.nonzero(grid), strict=True):
        # Cell edges rounded to the nearest pixel: at most half a pixel (0.04 mm at 300 dpi).
        x0 = round((origin + c * layout.module_m) * ppm)
        x1 = round((origin + (c + 1) * layout.module_m) * ppm)
        y0 = round((origin + r * layout.module_m) * ppm)
        y1 = round((origin + (r + 1) * layout.module_m) * ppm)
        img[y0:y1, x0:x1] = 0
    cv2.rectangle(img, (0, 0), (width_px - 1, round(plate * ppm) - 1), 160, 1)  # cut line
    side_mm = 2e3 * layout.half_size_m
    text = _caption(layout.dictionary, layout.marker_id, side_mm, plate * 1e3)
    bar_y = round((plate + 0.008) * ppm)
    bar_x0 = round(0.005 * ppm)
    cv2.rectangle(
        img,
        (bar_x0, bar_y),
        (bar_x0 + round(_SCALE_BAR_M * ppm), bar_y + max(2, dpi // 100)),
        0,
        -1,
    )
    scale = max(0.3, dpi / 600.0)
    cv2.putText(
        img,
        text,
        (bar_x0, round((plate + 0.022) * ppm)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale * 0.5,
        0,
        max(1, dpi // 300),
        cv2.LINE_AA,
    )
    ok, png = cv2.imencode(".png", img)
    if not ok:
        print("seaservo target: PNG encoding failed", file=sys.stderr)
        return 1
    (out / "target.png").write_bytes(_png_with_dpi(png.tobytes(), dpi))

    mm = 1e3
    rects = []
    for r, c in zip(*np.nonzero(grid), strict=True):
        x = (origin + c * layout.module_m) * mm
        y = (origin + r * layout.module_m) * mm
        s = layout.module_m * mm
        rects.append(f'<rect x="{x:.4f}" y="{y:.4f}" width="{s:.4f}" height="{s:.4f}"/>')
    W, H = plate * mm, (plate + _CAPTION_M) * mm
    svg = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{W:.4f}mm" height="{H:.4f}mm" '
        f'viewBox="0 0 {W:.4f} {H:.4f}">\n'
        f'<rect x="0" y="0" width="{W:.4f}" height="{H:.4f}" fill="white"/>\n'
        f'<rect x="0" y="0" width="{plate * mm:.4f}" height="{plate * mm:.4f}" fill="none" '
        'stroke="#a0a0a0" stroke-width="0.1"/>\n'
        f'<g fill="black" shape-rendering="crispEdges">\n' + "\n".join(rects) + "\n</g>\n"
        f'<rect x="5" y="{plate * mm + 8:.4f}" width="{_SCALE_BAR_M * mm:.1f}" height="1"/>\n'
        f'<text x="5" y="{plate * mm + 22:.4f}" font-family="sans-serif" font-size="3">'
        f"{text}</text>\n</svg>\n"
    )
    (out / "target.svg").write_text(svg, encoding="utf-8")
    print(f"wrote {out}/target.png ({width_px}x{height_px} px at {dpi} dpi) and target.svg")
    print(text)
    return 0
