"""The simulated underwater camera: renders the target as seen from the true state.

Owns: the image formation of the simulated plant's camera, a 640x480 pinhole (common/optics.py)
looking at the target layout (common/target.py) through water whose look is set by the
``[water]`` config section. Pure code, no I/O, no Zenoh.

Image formation, per frame (all in OpenCV's BGR order, 8 bit):

1. background: the veiling light of the water, ``back_c`` (fractions of full scale),
   times the uneven light map L(u, v) (a radial falloff around a hotspot);
2. the white plate and its black marker, warped from a pre-rendered reflectance texture by
   the plane's homography (``cv2.warpPerspective`` into the target's bounding box only).
   The texture is picked from a pyramid so that one texel is 1-2 image pixels: its cells
   are exact box-filtered images of the layout, so the rendered edges carry the correct
   sub-pixel coverage rather than a sampling staircase. With a calibrated lens
   (``camera.calibration_file``) every pixel of the box is first mapped to its ideal
   (undistorted) position, once per camera, and the texture sampled there by
   ``cv2.remap``: the image carries the lens distortion the estimator must undo. The
   vehicle's roll and pitch (``attitude``) enter the homography;
3. colour attenuation and backscatter with the range d of the target centre:
   ``(black + (white - black) refl) exp(-att_c d) + back_c (1 - exp(-att_c d))``, times L;
4. blur: a Gaussian of ``blur_sigma_px + blur_sigma_per_m d`` px over the target's box;
5. marine snow: bright particles from pre-rendered canvases, cropped at a random offset;
6. sensor noise: Gaussian (``noise_sigma`` levels) from a pre-generated pool, cropped at
   a random offset and added with saturation.

Every random choice of frame k comes from a generator seeded by (seed, k), so a frame
depends only on (config, seed, state, k), whatever was rendered before.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from common.optics import (
    LEVEL,
    Attitude,
    Intrinsics,
    Vector,
    project_points,
    target_plane_homography,
)
from common.target import PlanarTarget, TargetLayout

if TYPE_CHECKING:
    from common.config import Config

__all__ = ["UnderwaterCamera", "random_poses_in_view"]

U8Array = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]

#: Finest texture level: texels per marker module (a 0.2 m marker of 6 modules: 0.26 mm).
_MAX_TEXELS_PER_MODULE = 128
#: Extra rows and columns of the noise pool beyond the frame (random crop offsets).
_NOISE_PAD = 96
#: Number of pre-rendered marine snow canvases (each twice the frame in both directions).
_SNOW_CANVASES = 3


class UnderwaterCamera:
    """Renders BGR uint8 frames (height, width, 3) of the target from a vehicle state.

    ``cfg`` gives the camera (intrinsics, lens, mounting), the target layout and the
    water; ``seed`` makes the noise and the marine snow reproducible; ``layout`` draws
    another flat print than the configured target (e.g. a calibration board).
    """

    def __init__(self, cfg: Config, seed: int = 0, layout: PlanarTarget | None = None) -> None:
        self.cfg = cfg
        self.seed = int(seed) & 0xFFFFFFFF
        self.intrinsics = Intrinsics.from_config(cfg)
        #: ideal (undistorted) position of every image pixel, (H, W, 2) float32; only
        #: with a distorting lens
        self._ideal_px: npt.NDArray[np.float32] | None = None
        if self.intrinsics.distorted:
            intr = self.intrinsics
            grid = np.mgrid[0 : intr.height, 0 : intr.width][::-1].reshape(2, -1).T
            ideal = intr.undistort(grid.astype(np.float64))
            self._ideal_px = ideal.reshape(intr.height, intr.width, 2).astype(np.float32)
        self.layout: PlanarTarget = layout or TargetLayout.from_config(cfg)
        self.mount = tuple(float(v) for v in cfg.camera.mount_xyz_m)
        water = cfg.water
        # BGR order of the per-channel water parameters (the config gives r, g, b).
        self._att = np.array(water.attenuation_rgb_per_m[::-1], dtype=float)
        self._back = np.array(water.backscatter_rgb[::-1], dtype=float)
        self._white, self._black = float(water.white), float(water.black)
        self._textures: dict[int, tuple[U8Array, FloatArray]] = {}
        W, H = self.intrinsics.width, self.intrinsics.height
        self._light = self._light_map(W, H, water.light_falloff, water.light_centre)
        light3 = np.repeat(self._light[:, :, None], 3, axis=2)
        self._light_u8: U8Array = np.clip(light3 * 255.0 + 0.5, 0, 255).astype(np.uint8)
        self._background: U8Array = np.clip(
            light3 * self._back[None, None, :] * 255.0 + 0.5, 0, 255
        ).astype(np.uint8)
        pool_rng = np.random.default_rng([self.seed, 0x5EA])
        noise = pool_rng.normal(0.0, water.noise_sigma, size=(H + _NOISE_PAD, W + _NOISE_PAD, 3))
        self._noise_pos: U8Array = np.clip(np.rint(noise), 0, 255).astype(np.uint8)
        self._noise_neg: U8Array = np.clip(np.rint(-noise), 0, 255).astype(np.uint8)
        self._snow = [
            self._snow_canvas(pool_rng, W, H, water.snow_per_frame, water.snow_radius_px)
            for _ in range(_SNOW_CANVASES if water.snow_per_frame > 0 else 0)
        ]

    # -- pre-computed pieces ---------------------------------------------------------------

    @staticmethod
    def _light_map(W: int, H: int, falloff: float, centre: Sequence[float]) -> FloatArray:
        """Return the uneven light map (H, W) in (0, 1]: 1 at the hotspot, 1 - falloff at
        the farthest corner, quadratic in the distance between."""
        cx, cy = centre[0] * (W - 1), centre[1] * (H - 1)
        u = np.arange(W, dtype=float)[None, :] - cx
        v = np.arange(H, dtype=float)[:, None] - cy
        r2 = u * u + v * v
        r2max = max((px - cx) ** 2 + (py - cy) ** 2 for px in (0, W - 1) for py in (0, H - 1))
        light: FloatArray = 1.0 - falloff * r2 / max(r2max, 1.0)
        return light

    def _snow_canvas(
        self, rng: np.random.Generator, W: int, H: int, per_frame: int, radius: float
    ) -> U8Array:
        """Return a (2H, 2W, 3) canvas of blurred bright particles, ~4 per_frame of them."""
        canvas = np.zeros((2 * H, 2 * W), dtype=np.uint8)
        n = 4 * per_frame
        peak = self.cfg.water.snow_brightness * 255.0
        xs = rng.uniform(0, 2 * W, n)
        ys = rng.uniform(0, 2 * H, n)
        rs = rng.gamma(2.0, radius / 2.0, n) + 0.5
        levels = rng.uniform(0.3, 1.0, n) * peak
        for x, y, r, level in zip(xs, ys, rs, levels, strict=True):
            cv2.circle(
                canvas,
                (int(x * 16), int(y * 16)),
                int(r * 16),
                int(level),
                thickness=-1,
                lineType=cv2.LINE_AA,
                shift=4,
            )
        canvas = np.asarray(cv2.GaussianBlur(canvas, (0, 0), 0.8), dtype=np.uint8)
        tint = np.array([1.0, 1.0, 0.9])  # BGR: particles lit by the lamp, a little blue-green
        return np.clip(canvas[:, :, None] * tint[None, None, :], 0, 255).astype(np.uint8)

    def texture(self, texels_per_module: int) -> tuple[U8Array, FloatArray]:
        """Return the cached plate texture and its texel -> (y, z) map at a pyramid level."""
        if texels_per_module not in self._textures:
            self._textures[texels_per_module] = self.layout.texture(texels_per_module)
        return self._textures[texels_per_module]

    # -- geometry ----------------------------------------------------------------------------

    def marker_corners_px(
        self, x: Vector, attitude: Attitude = LEVEL
    ) -> tuple[FloatArray, FloatArray]:
        """Return the marker's outer corners (4, 2) in image pixels (through the lens) and
        their depths (4,), m."""
        uv, depth = project_points(
            x, self.layout.corners_G(), self.intrinsics, self.mount, attitude
        )
        return self.intrinsics.distort(uv), depth

    def sees_whole_target(
        self, x: Vector, margin_px: float = 0.0, attitude: Attitude = LEVEL
    ) -> bool:
        """Return True if all four marker corners are in front and inside the image."""
        uv, depth = self.marker_corners_px(x, attitude)
        return bool(np.all(depth > 0.0)) and self.intrinsics.contains(uv, margin_px)

    def blur_sigma_px(self, range_m: float) -> float:
        """Return the Gaussian blur (px) applied at ``range_m`` (m)."""
        return self.cfg.water.blur_sigma_px + self.cfg.water.blur_sigma_per_m * range_m

    # -- rendering ---------------------------------------------------------------------------

    def render(
        self,
        x: Vector,
        frame_index: int = 0,
        target_visible: bool = True,
        attitude: Attitude = LEVEL,
    ) -> U8Array:
        """Return the BGR uint8 frame (height, width, 3) seen from state ``x``.

        ``x`` = [chi, y, z, psi] in G (m, rad); ``attitude`` the vehicle's (roll, pitch)
        (rad, FRD); ``frame_index`` selects the noise and snow of this frame (same index,
        same state, same seed: the same image). With ``target_visible`` False the target is
        not drawn (an occlusion): water only.
        """
        rng = np.random.default_rng([self.seed, int(frame_index) & 0xFFFFFFFF])
        frame = self._background.copy()
        if target_visible:
            self._draw_target(frame, x, attitude)
        H, W = frame.shape[:2]
        if self._snow:
            canvas = self._snow[int(rng.integers(len(self._snow)))]
            oy, ox = int(rng.integers(H)), int(rng.integers(W))
            cv2.add(frame, canvas[oy : oy + H, ox : ox + W], dst=frame)
        if self.cfg.water.noise_sigma > 0:
            oy, ox = int(rng.integers(_NOISE_PAD)), int(rng.integers(_NOISE_PAD))
            cv2.add(frame, self._noise_pos[oy : oy + H, ox : ox + W], dst=frame)
            oy, ox = int(rng.integers(_NOISE_PAD)), int(rng.integers(_NOISE_PAD))
            cv2.subtract(frame, self._noise_neg[oy : oy + H, ox : ox + W], dst=frame)
        return frame

    def _plate_outline_px(self, x: Vector, attitude: Attitude) -> tuple[FloatArray, FloatArray]:
        """Return the plate's outline in image pixels (through the lens: its corners, or
        16 points per edge with distortion, which bends the edges) and the corners' depths."""
        intr = self.intrinsics
        corners = self.layout.plate_corners_G()
        uv, depth = project_points(x, corners, intr, self.mount, attitude)
        if self._ideal_px is None:
            return uv, depth
        t = np.linspace(0.0, 1.0, 16, endpoint=False)[:, None]
        edges = [a + t * (b - a) for a, b in zip(uv, np.roll(uv, -1, axis=0), strict=True)]
        return intr.distort(np.vstack(edges)), depth

    def _draw_target(self, frame: U8Array, x: Vector, attitude: Attitude = LEVEL) -> None:
        """Warp, colour, light and blur the plate into ``frame`` (in place), if in view."""
        intr = self.intrinsics
        if float(x[0]) >= 0.0:
            return  # at or behind the target plane: the face is not visible
        plate_uv, plate_depth = self._plate_outline_px(x, attitude)
        if np.any(plate_depth <= 0.02):
            return  # part of the plate behind the camera: not drawn (cannot be seen whole)
        range_m = float(
            np.linalg.norm(np.asarray(x[:3], dtype=float) + np.asarray(self.mount, dtype=float))
        )
        sigma = self.blur_sigma_px(range_m)
        pad = math.ceil(3.0 * sigma) + 2
        W, H = intr.width, intr.height
        x0 = max(math.floor(plate_uv[:, 0].min()) - pad, 0)
        y0 = max(math.floor(plate_uv[:, 1].min()) - pad, 0)
        x1 = min(math.ceil(plate_uv[:, 0].max()) + pad + 1, W)
        y1 = min(math.ceil(plate_uv[:, 1].max()) + pad + 1, H)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        # Pyramid level: the coarsest texture whose texel is no larger than ~2 pixels.
        footprint = float(plate_depth.min()) / max(intr.fx, intr.fy)
        ratio = self.layout.module_m / footprint
        level = 1 << max(0, min(7, math.floor(math.log2(max(ratio, 1.0)))))
        level = min(level, _MAX_TEXELS_PER_MODULE)
        tex, plane_to_yz = self.texture(level)
        Hmat = target_plane_homography(x, intr, plane_to_yz, self.mount, attitude)
        size = (x1 - x0, y1 - y0)
        if self._ideal_px is not None:
            self._composite_distorted(frame, tex, Hmat, (x0, y0, x1, y1), range_m, sigma)
            return
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        refl = cv2.warpPerspective(
            tex, shift @ Hmat, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        mask = np.zeros((size[1], size[0]), dtype=np.uint8)
        quad = np.rint((plate_uv - [x0, y0]) * 16.0).astype(np.int32)
        cv2.fillConvexPoly(mask, quad, 255, lineType=cv2.LINE_AA, shift=4)
        alpha = mask.astype(np.float32) * (1.0 / 255.0)
        self._blend(
            frame, np.asarray(refl, dtype=np.uint8), alpha, (x0, y0, x1, y1), range_m, sigma
        )

    def _composite_distorted(
        self,
        frame: U8Array,
        tex: U8Array,
        Hmat: FloatArray,
        box: tuple[int, int, int, int],
        range_m: float,
        sigma: float,
    ) -> None:
        """Sample the texture at the ideal position of every pixel of ``box`` (through the
        lens) and blend it in; the plate's coverage comes from the same remap."""
        assert self._ideal_px is not None
        x0, y0, x1, y1 = box
        ideal = self._ideal_px[y0:y1, x0:x1].reshape(-1, 2).astype(np.float64)
        Hinv = np.linalg.inv(Hmat)
        h = np.column_stack((ideal, np.ones(len(ideal)))) @ Hinv.T
        w = np.where(np.abs(h[:, 2]) < 1e-12, 1e-12, h[:, 2])
        mapx = (h[:, 0] / w).astype(np.float32).reshape(y1 - y0, x1 - x0)
        mapy = (h[:, 1] / w).astype(np.float32).reshape(y1 - y0, x1 - x0)
        refl = cv2.remap(tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cover = cv2.remap(
            np.full(tex.shape, 255, dtype=np.uint8),
            mapx,
            mapy,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        alpha = cover.astype(np.float32) * (1.0 / 255.0)
        self._blend(frame, np.asarray(refl, dtype=np.uint8), alpha, box, range_m, sigma)

    def _blend(
        self,
        frame: U8Array,
        refl: U8Array,
        alpha: npt.NDArray[np.float32],
        box: tuple[int, int, int, int],
        range_m: float,
        sigma: float,
    ) -> None:
        """Colour the reflectance ``refl`` of ``box`` for the water at ``range_m``, light
        it, blend it over the frame with ``alpha`` and blur it (in place)."""
        x0, y0, x1, y1 = box
        # Attenuation and backscatter at the centre's range, per channel: value = A refl + B.
        trans = np.exp(-self._att * range_m)
        A = 255.0 * (self._white - self._black) * trans / 255.0
        B = 255.0 * (self._black * trans + self._back * (1.0 - trans))
        colour = cv2.transform(refl[:, :, None], np.column_stack((A, B)))
        colour = cv2.multiply(colour, self._light_u8[y0:y1, x0:x1], scale=1.0 / 255.0)
        roi = frame[y0:y1, x0:x1]
        blended = cv2.blendLinear(colour, roi, alpha, 1.0 - alpha)
        if sigma > 0.05:
            blended = cv2.GaussianBlur(blended, (0, 0), sigma)
        roi[...] = blended


def random_poses_in_view(
    cam: UnderwaterCamera, n: int, lo: float, hi: float, seed: int
) -> list[list[float]]:
    """Return ``n`` random states [chi, y, z, psi] in G (m, rad) at range ``lo``..``hi`` m
    around the target, |psi| < 45 deg, from which ``cam`` sees the whole marker with a 4 px
    margin (for accuracy benchmarks and tests)."""
    rng = np.random.default_rng(seed)
    out: list[list[float]] = []
    while len(out) < n:
        d, az, el = rng.uniform(lo, hi), rng.uniform(-0.7, 0.7), rng.uniform(-0.4, 0.4)
        p = [-d * math.cos(el) * math.cos(az), d * math.cos(el) * math.sin(az), d * math.sin(el)]
        psi = math.atan2(p[1], -p[0]) + rng.uniform(-0.4, 0.4)
        x = [*p, psi]
        if abs(psi) < math.radians(45) and cam.sees_whole_target(x, 4.0):
            out.append(x)
    return out
