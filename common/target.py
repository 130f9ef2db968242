"""The fiducial layout of the visual target, shared by the renderer, the estimator and print.

Owns: the geometry of the one square marker (its corners in the target frame G and in
OpenCV's marker frame M, see common/optics.py), its module grid (black / white cells,
from OpenCV's ArUco dictionaries), and the reflectance textures the simulated camera
warps into its images. The marker's black outer border spans [-y_T, y_T] x [-z_T, z_T]
in the plane chi = 0 (the extent used by the constraints (8a)-(8b)); a white plate
extends ``margin_modules`` modules beyond it (the quiet zone a detector needs).

OpenCV is imported only where a grid is built, never at import time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from common.config import Config

__all__ = ["PlanarTarget", "TargetLayout", "aruco_dictionary"]

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]


def aruco_dictionary(name: str) -> Any:
    """Return OpenCV's predefined ArUco / AprilTag dictionary called ``name``."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


class PlanarTarget(Protocol):
    """What the simulated camera draws: a flat printed layout in the plane chi = 0 of G
    (the target, or a calibration board), as a reflectance texture at any resolution."""

    @property
    def module_m(self) -> float:
        """Side of the finest printed cell, m (picks the texture resolution)."""
        ...

    def corners_G(self) -> FloatArray:
        """Return the corners (4, 3) in G (m) that must be in view for it to be seen."""
        ...

    def plate_corners_G(self) -> FloatArray:
        """Return the corners (4, 3) in G (m) of the printed area, in the texture's order
        (top-left, top-right, bottom-right, bottom-left as seen by the viewer)."""
        ...

    def texture(self, texels_per_module: int) -> tuple[U8Array, FloatArray]:
        """Return ``(texture, plane_to_yz)``: uint8 reflectance, texel (col, row, 1) ->
        (y, z, 1) in G (m)."""
        ...


@dataclass(frozen=True)
class TargetLayout:
    """One square marker on a white plate in the plane chi = 0 of G.

    Attributes: ``dictionary`` (OpenCV name), ``marker_id``, ``half_size_m`` (y_T = z_T,
    half the outer side of the black border, m), ``bits`` (data bits per side),
    ``margin_modules`` (white plate beyond the border, in modules).
    """

    dictionary: str
    marker_id: int
    half_size_m: float
    bits: int
    margin_modules: float

    @classmethod
    def from_config(cls, cfg: Config) -> TargetLayout:
        """Return the layout described by ``cfg.target``."""
        from common.config import MARKER_DICTIONARIES

        _, bits = MARKER_DICTIONARIES[cfg.target.dictionary]
        return cls(
            dictionary=cfg.target.dictionary,
            marker_id=cfg.target.marker_id,
            half_size_m=cfg.target.y_T,
            bits=bits,
            margin_modules=cfg.target.margin_modules,
        )

    @property
    def modules(self) -> int:
        """Modules per side of the marker, border included (bits + 2)."""
        return self.bits + 2

    @property
    def module_m(self) -> float:
        """Side of one module, m."""
        return 2.0 * self.half_size_m / self.modules

    @property
    def plate_half_m(self) -> float:
        """Half side of the white plate, m."""
        return self.half_size_m + self.margin_modules * self.module_m

    def corners_G(self) -> FloatArray:
        """Return the marker's outer corners (4, 3) in G, m, in ArUco order.

        Order as seen by the viewer: top-left, top-right, bottom-right, bottom-left
        (left = -y, top = -z); the order OpenCV's detector returns and IPPE_SQUARE expects.
        """
        h = self.half_size_m
        return np.array([[0.0, -h, -h], [0.0, h, -h], [0.0, h, h], [0.0, -h, h]])

    def corners_M(self) -> FloatArray:
        """Return the same corners (4, 3) in the marker frame M (x right, y up), m."""
        h = self.half_size_m
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def plate_corners_G(self) -> FloatArray:
        """Return the white plate's corners (4, 3) in G, m, in the same order."""
        h = self.plate_half_m
        return np.array([[0.0, -h, -h], [0.0, h, -h], [0.0, h, h], [0.0, -h, h]])

    def module_grid(self) -> npt.NDArray[np.bool_]:
        """Return the marker's cells (modules x modules), True where black, border included.

        Row 0 is the top (-z), column 0 the left (-y) as seen by the viewer.
        """
        import cv2

        img = cv2.aruco.generateImageMarker(
            aruco_dictionary(self.dictionary), self.marker_id, self.modules, borderBits=1
        )
        grid: npt.NDArray[np.bool_] = np.asarray(img) < 128
        return grid

    def texture(self, texels_per_module: int) -> tuple[U8Array, FloatArray]:
        """Return ``(texture, plane_to_yz)`` of the plate at ``texels_per_module``.

        ``texture`` is a uint8 reflectance image (0 black ink, 255 white plate) whose cell
        edges fall exactly on texel edges, so it is the exact box-filtered image of the
        layout at that resolution. ``plate_to_yz`` (3x3) maps homogeneous texel
        coordinates (col, row, 1), OpenCV convention (integer = texel centre), to
        (y, z, 1) in G (m).
        """
        n = int(texels_per_module)
        if n < 1:
            raise ValueError("texels_per_module must be >= 1")
        margin = round(self.margin_modules * n)
        cells = np.where(self.module_grid(), 0, 255).astype(np.uint8)
        marker = np.kron(cells, np.ones((n, n), dtype=np.uint8))
        tex = np.pad(marker, margin, constant_values=255)
        s = self.module_m / n
        origin = -self.half_size_m - margin * s + 0.5 * s
        plane_to_yz = np.array([[s, 0.0, origin], [0.0, s, origin], [0.0, 0.0, 1.0]])
        return np.ascontiguousarray(tex), plane_to_yz
