"""Accuracy and speed of the vision pipeline on rendered frames (issue 3).

For random poses that see the whole marker (4 px margin), uniform in range within a
band, |bearing| <= 40 deg around the target, |elevation| <= 23 deg, heading within
+-23 deg of the line of sight and |psi| < 45 deg:

- accuracy per water (default, clear, murky) and range band (0.4-1.5, 1.5-2.5 m, and
  2.5-3.5 m to see where the layout stops): detection rate (frames with an accepted
  estimate, no prediction given), position error |p_est - p| median / p95 (cm), yaw error
  median / p95 (deg), the rejection reasons, and the error against range in 0.2 m bins;
- speed per 640x480 frame (wall ms, median / p95): render, estimate on the full frame
  (no prediction), estimate with the ROI of a predicted state (truth + 2 cm / 1 deg
  noise) and how often the ROI sufficed.

``python -m bench.bench_vision [--n 500] [--threads T]`` (default: one OpenCV thread, as
the vision service runs); ``run()`` is what
``python -m bench`` calls. Benchmarks are not tests: nothing here asserts.
"""

from __future__ import annotations

import argparse
import itertools
import math
import platform
import time
from typing import Any

import cv2
import numpy as np

from common.config import Config, default_config
from common.optics import wrap_angle
from services.simplant.camera import UnderwaterCamera, random_poses_in_view
from services.vision.estimator import (
    NoEstimate,
    PoseEstimate,
    PoseEstimator,
    use_one_opencv_thread,
)

#: Water presets relative to the defaults (docs/vision.md).
WATERS: dict[str, dict[str, Any]] = {
    "default": {},
    "clear": {
        "water__attenuation_rgb_per_m": [0.20, 0.04, 0.06],
        "water__blur_sigma_per_m": 0.15,
        "water__noise_sigma": 2.0,
        "water__snow_per_frame": 5,
    },
    "murky": {
        "water__attenuation_rgb_per_m": [1.25, 0.25, 0.40],
        "water__blur_sigma_per_m": 0.6,
        "water__noise_sigma": 3.5,
        "water__snow_per_frame": 80,
        "water__light_falloff": 0.5,
    },
}
BANDS: tuple[tuple[float, float], ...] = ((0.4, 1.5), (1.5, 2.5), (2.5, 3.5))


def _stats(values: list[float], scale: float) -> dict[str, float]:
    if not values:
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    a = np.asarray(values) * scale
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def accuracy(cfg: Config, n: int, lo: float, hi: float, seed: int) -> dict[str, Any]:
    """Return the accuracy figures of ``n`` frames at range lo..hi m (no prediction)."""
    cam = UnderwaterCamera(cfg, seed)
    est = PoseEstimator(cfg)
    poses = random_poses_in_view(cam, n, lo, hi, seed)
    pos: list[float] = []
    yaw: list[float] = []
    ranges: list[float] = []
    reasons: dict[str, int] = {}
    for k, x in enumerate(poses):
        r = est.estimate(cam.render(x, k))
        if isinstance(r, NoEstimate):
            reasons[r.reason.value] = reasons.get(r.reason.value, 0) + 1
            continue
        pos.append(float(np.linalg.norm(r.x[:3] - np.asarray(x[:3]))))
        yaw.append(abs(wrap_angle(r.state[3] - x[3])))
        ranges.append(float(np.linalg.norm(x[:3])))
    bins = []
    edges = [*np.arange(lo, hi - 1e-9, 0.2).tolist(), hi]
    rng_arr, pos_arr, yaw_arr = np.asarray(ranges), np.asarray(pos), np.asarray(yaw)
    for a, b in itertools.pairwise(edges):
        sel = (rng_arr >= a) & (rng_arr < b)
        if sel.any():
            bins.append(
                {
                    "range_m": [round(float(a), 2), round(float(b), 2)],
                    "n": int(sel.sum()),
                    "pos_cm_median": float(np.median(pos_arr[sel]) * 100),
                    "pos_cm_p95": float(np.percentile(pos_arr[sel], 95) * 100),
                    "yaw_deg_median": float(np.degrees(np.median(yaw_arr[sel]))),
                    "yaw_deg_p95": float(np.degrees(np.percentile(yaw_arr[sel], 95))),
                }
            )
    return {
        "frames": n,
        "detection_rate": len(pos) / n,
        "position_cm": _stats(pos, 100.0),
        "yaw_deg": _stats(yaw, 180.0 / math.pi),
        "flips_over_5deg": int(sum(1 for v in yaw if v > math.radians(5))),
        "rejected": reasons,
        "by_range": bins,
    }


def speed(cfg: Config, n: int, seed: int) -> dict[str, Any]:
    """Return wall-time medians / p95 (ms) of render, full-frame and ROI estimation."""
    cam = UnderwaterCamera(cfg, seed)
    est = PoseEstimator(cfg)
    poses = random_poses_in_view(cam, n, 0.4, 2.5, seed)
    rng = np.random.default_rng(seed)
    t_render, t_full, t_roi = [], [], []
    roi_hits = found = 0
    for k, x in enumerate(poses):
        t0 = time.perf_counter()
        frame = cam.render(x, k)
        t1 = time.perf_counter()
        est.estimate(frame)
        t2 = time.perf_counter()
        pred = np.asarray(x) + rng.normal(0.0, 1.0, 4) * [0.02, 0.02, 0.02, math.radians(1)]
        r = est.estimate(frame, pred)
        t3 = time.perf_counter()
        t_render.append(t1 - t0)
        t_full.append(t2 - t1)
        t_roi.append(t3 - t2)
        if isinstance(r, PoseEstimate):
            found += 1
            roi_hits += int(r.roi_used)
    return {
        "frames": n,
        "render_ms": _stats(t_render, 1e3),
        "estimate_full_ms": _stats(t_full, 1e3),
        "estimate_roi_ms": _stats(t_roi, 1e3),
        "roi_sufficed": roi_hits / max(found, 1),
    }


def run(n: int = 500, threads: int | None = None) -> dict[str, Any]:
    """Run the whole benchmark and return its figures (see the module docstring)."""
    if threads is None:
        use_one_opencv_thread()  # what the vision service and VisionMeasurer run with
    else:
        cv2.setNumThreads(threads)
    out: dict[str, Any] = {
        "platform": platform.platform(),
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "accuracy": {},
    }
    for water, over in WATERS.items():
        cfg = default_config(**over)
        for i, (lo, hi) in enumerate(BANDS):
            frames = n if (water == "default" and i == 0) else max(100, n // 2)
            out["accuracy"][f"{water} {lo}-{hi} m"] = accuracy(cfg, frames, lo, hi, 100 + i)
    out["speed"] = speed(default_config(), n, 7)
    return out


def report(res: dict[str, Any]) -> str:
    """Return the figures as a plain-text table."""
    lines = [f"OpenCV {res['opencv']}, {res['opencv_threads']} thread(s), {res.get('platform')}"]
    lines.append(
        f"{'case':<24}{'frames':>7}{'detect':>8}{'pos med':>9}{'p95':>7}{'yaw med':>9}"
        f"{'p95':>7}  rejected"
    )
    for name, a in res["accuracy"].items():
        p, y = a["position_cm"], a["yaw_deg"]
        lines.append(
            f"{name:<24}{a['frames']:>7}{100 * a['detection_rate']:>7.1f}%"
            f"{p['median']:>7.2f}cm{p['p95']:>6.2f}{y['median']:>7.2f}deg{y['p95']:>6.2f}"
            f"  {a['rejected']}"
        )
    lines.append("error against range (default water): range m | n | pos cm med/p95 | yaw deg")
    for name, a in res["accuracy"].items():
        if not name.startswith("default"):
            continue
        for b in a["by_range"]:
            lines.append(
                f"  {b['range_m'][0]:.1f}-{b['range_m'][1]:.1f} | {b['n']:>4} | "
                f"{b['pos_cm_median']:.2f} / {b['pos_cm_p95']:.2f} | "
                f"{b['yaw_deg_median']:.2f} / {b['yaw_deg_p95']:.2f}"
            )
    s = res["speed"]
    for key in ("render_ms", "estimate_full_ms", "estimate_roi_ms"):
        lines.append(f"{key:<18} median {s[key]['median']:.2f}  p95 {s[key]['p95']:.2f}")
    lines.append(f"ROI sufficed in {100 * s['roi_sufficed']:.1f}% of the found targets")
    return "\n".join(lines)


def main() -> None:
    """Command line: run and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500, help="frames of the main case")
    ap.add_argument("--threads", type=int, help="cv2.setNumThreads (default: 1, as the service)")
    args = ap.parse_args()
    print(report(run(args.n, args.threads)))


if __name__ == "__main__":
    main()
