"""Camera calibration from a ChArUco board: the board, the views, OpenCV's calibration, the file.

Owns :class:`CharucoBoard` (the printable board as a flat print the simulated camera can
draw, :class:`common.target.PlanarTarget`), :func:`board_corners` (ChArUco corners of one
image), :func:`select_views` (keeps views that show enough corners and differ from the ones
kept), :func:`calibrate` (``cv2.calibrateCamera`` on them: K, the radial-tangential
distortion, the RMS reprojection error) and :func:`write_calibration`, which writes what
vision loads (``camera.calibration_file``: OpenCV's ``camera_matrix`` and
``distortion_coefficients``, as OpenCV's own calibration samples do).

Calibrate the camera in water, behind its flat port: refraction at the port lengthens the
focal length by about the water's index (1.33) and adds radial distortion, which a
calibration in air does not see (docs/vision.md). Pure code: no I/O except
:func:`write_calibration`.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from common.target import aruco_dictionary

__all__ = [
    "CalibrationResult",
    "CharucoBoard",
    "board_corners",
    "calibrate",
    "select_views",
    "write_calibration",
]

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

#: Modules per side of an ArUco marker by dictionary (bits + the black border).
_MODULES = {"DICT_4X4_50": 6, "DICT_4X4_100": 6, "DICT_5X5_50": 7, "DICT_6X6_50": 8}


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board of ``squares`` (columns, rows) chessboard squares of ``square_m``
    with ArUco markers of ``marker_m`` (``dictionary``) in the white squares, on a white
    margin of ``margin_m``; in the plane chi = 0 of G, centred, for the simulated camera."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_4X4_50"
    margin_m: float = 0.02
    _board: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.dictionary not in _MODULES:
            raise ValueError(f"board dictionary {self.dictionary!r}: use one of {sorted(_MODULES)}")
        if min(self.squares) < 3 or not 0 < self.marker_m < self.square_m:
            raise ValueError("a ChArUco board needs >= 3 x 3 squares and 0 < marker < square")
        board = cv2.aruco.CharucoBoard(
            self.squares, self.square_m, self.marker_m, aruco_dictionary(self.dictionary)
        )
        object.__setattr__(self, "_board", board)

    @property
    def cv(self) -> Any:
        """The OpenCV ``cv2.aruco.CharucoBoard``."""
        return self._board

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the chessboard, m."""
        return (self.squares[0] * self.square_m, self.squares[1] * self.square_m)

    @property
    def module_m(self) -> float:
        """Side of one marker module (the finest printed cell), m."""
        return self.marker_m / _MODULES[self.dictionary]

    def corners_G(self) -> FloatArray:
        """Return the chessboard's outer corners (4, 3) in G, m (top-left first)."""
        w, h = self.size_m
        return np.array(
            [[0.0, -w / 2, -h / 2], [0.0, w / 2, -h / 2], [0.0, w / 2, h / 2], [0.0, -w / 2, h / 2]]
        )

    def plate_corners_G(self) -> FloatArray:
        """Return the printed area's corners (4, 3) in G, m: the board and its margin."""
        w, h = self.size_m
        a, b = w / 2 + self.margin_m, h / 2 + self.margin_m
        return np.array([[0.0, -a, -b], [0.0, a, -b], [0.0, a, b], [0.0, -a, b]])

    def image(self, px_per_m: float) -> U8Array:
        """Return the board with its margin as a grey image at ``px_per_m`` (0 black)."""
        w, h = self.size_m
        size = (round(w * px_per_m), round(h * px_per_m))
        board = np.asarray(self.cv.generateImage(size, marginSize=0, borderBits=1), np.uint8)
        m = round(self.margin_m * px_per_m)
        return np.pad(board, m, constant_values=255)

    def texture(self, texels_per_module: int) -> tuple[U8Array, FloatArray]:
        """Return ``(texture, plane_to_yz)`` of the board at ``texels_per_module``."""
        s = self.module_m / int(texels_per_module)
        tex = self.image(1.0 / s)
        h_px, w_px = tex.shape
        oy, oz = -w_px * s / 2 + 0.5 * s, -h_px * s / 2 + 0.5 * s
        return np.ascontiguousarray(tex), np.array([[s, 0, oy], [0, s, oz], [0, 0, 1.0]])


def board_corners(board: CharucoBoard, image: U8Array) -> tuple[FloatArray, FloatArray] | None:
    """Return (object points (n, 3) m, image points (n, 2) px) of the ChArUco corners found
    in ``image`` (grey or BGR uint8), or None when fewer than 6 are found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detector = cv2.aruco.CharucoDetector(board.cv)
    corners, ids, _mc, _mi = detector.detectBoard(grey)
    if ids is None or len(ids) < 6:
        return None
    obj, img = board.cv.matchImagePoints(corners, ids)
    if obj is None or len(obj) < 6:
        return None
    return (np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(img, np.float64).reshape(-1, 2))


def select_views(
    board: CharucoBoard,
    images: Iterable[U8Array],
    *,
    min_corners: int = 12,
    min_shift_px: float = 20.0,
    max_views: int = 60,
) -> tuple[list[tuple[FloatArray, FloatArray]], tuple[int, int] | None, int]:
    """Return (the views kept, the image size (w, h), the images looked at).

    A view is kept when it shows at least ``min_corners`` corners and its corners moved by
    at least ``min_shift_px`` (mean) from every view kept, so that a still camera does not
    fill the set with one pose; at most ``max_views``.
    """
    views: list[tuple[FloatArray, FloatArray]] = []
    size: tuple[int, int] | None = None
    seen = 0
    for image in images:
        seen += 1
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise ValueError(f"image {seen} is {w}x{h}, the first was {size[0]}x{size[1]}")
        found = board_corners(board, image)
        if found is None or len(found[0]) < min_corners:
            continue
        if any(_shift(found, v) < min_shift_px for v in views):
            continue
        views.append(found)
        if len(views) >= max_views:
            break
    return views, size, seen


def _shift(a: tuple[FloatArray, FloatArray], b: tuple[FloatArray, FloatArray]) -> float:
    """Return the mean image distance (px) between the corners two views share (inf if
    they share fewer than 4)."""
    ka = {tuple(p): q for p, q in zip(map(tuple, a[0]), a[1], strict=True)}
    shared = [
        (ka[tuple(p)], q) for p, q in zip(map(tuple, b[0]), b[1], strict=True) if tuple(p) in ka
    ]
    if len(shared) < 4:
        return float("inf")
    return float(np.mean([np.linalg.norm(p - q) for p, q in shared]))


@dataclass(frozen=True)
class CalibrationResult:
    """What ``cv2.calibrateCamera`` found: ``K`` (3x3, px), ``dist`` (k1, k2, p1, p2, k3),
    ``rms_px`` the RMS reprojection error over all corners, ``per_view_px`` per view,
    ``size`` (w, h) and ``views`` / ``corners`` used."""

    K: FloatArray
    dist: FloatArray
    rms_px: float
    per_view_px: list[float]
    size: tuple[int, int]
    views: int
    corners: int


def calibrate(
    views: list[tuple[FloatArray, FloatArray]], size: tuple[int, int]
) -> CalibrationResult:
    """Return the calibration of ``views`` (object / image points) of ``size`` (w, h).

    Raises ValueError with fewer than 6 views (too few poses to separate focal length,
    distortion and pose).
    """
    if len(views) < 6:
        raise ValueError(
            f"{len(views)} usable views of the board; calibration needs at least 6 (10-30 "
            "recommended), from different distances and angles, the board filling the corners"
        )
    obj = [v[0].astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v[1].astype(np.float32).reshape(-1, 1, 2) for v in views]
    K0, d0 = np.eye(3), np.zeros(5)  # initial guesses; OpenCV estimates both
    rms, K, dist, _rvecs, _tvecs, _si, _se, per_view = cv2.calibrateCameraExtended(
        obj, img, size, K0, d0
    )
    return CalibrationResult(
        K=np.asarray(K, np.float64),
        dist=np.asarray(dist, np.float64).reshape(-1)[:5],
        rms_px=float(rms),
        per_view_px=[float(v) for v in np.asarray(per_view).reshape(-1)],
        size=size,
        views=len(views),
        corners=sum(len(v[0]) for v in views),
    )


def write_calibration(path: str | Path, result: CalibrationResult, board: CharucoBoard) -> Path:
    """Write ``result`` as an OpenCV calibration file (YAML / XML / JSON by the suffix) that
    ``camera.calibration_file`` loads; return its path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("calibration_time", dt.datetime.now(dt.UTC).isoformat(timespec="seconds"))
        fs.write("image_width", result.size[0])
        fs.write("image_height", result.size[1])
        fs.write("camera_matrix", result.K)
        fs.write("distortion_coefficients", result.dist.reshape(1, -1))
        fs.write("avg_reprojection_error", result.rms_px)
        fs.write("nr_of_frames", result.views)
        fs.write(
            "board",
            f"ChArUco {board.squares[0]}x{board.squares[1]} squares of {board.square_m} m, "
            f"markers {board.marker_m} m {board.dictionary}",
        )
    finally:
        fs.release()
    return p
