"""Position-based pose estimation: one camera frame in, the paper's state (chi, y, z, psi) out.

Owns: the checks on an incoming frame, marker detection (OpenCV ArUco / AprilTag
dictionaries), sub-pixel corner refinement, the pose by IPPE (``cv2.solvePnPGeneric``,
``SOLVEPNP_IPPE_SQUARE``) refined on the paper's 4-DOF model (roll = pitch = 0), the choice
between the two planar solutions (ratio test, then the predicted state), the covariance
from the projection Jacobian (``cv2.projectPoints``), the quality gates of ``[vision]`` and
the region-of-interest search around a predicted pose. Pure code: no I/O, no Zenoh; bad
input gives a :class:`NoEstimate` with a :class:`Reason`, never an exception.

Geometry (frames, signs, pixel convention) comes only from common/optics.py; the layout
from common/target.py. The state is in G (m, m, m, rad) with psi in (-pi, pi], positive
turning to port, and |psi| < pi/2 (a pose looking away from the target is refused).

Corner refinement ``"edges"`` (the default) fits a straight line to each of the marker's
four outer edges, from the centroid of the intensity gradient across the edge at ~1 sample
per pixel (the gradient centroid of a symmetrically blurred edge is the edge itself), and
intersects adjacent lines; OpenCV's own refinements are kept as options for comparison
(docs/vision.md has the figures).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from common.messages import Estimate
from common.optics import (
    R_GM,
    Intrinsics,
    Vector,
    camera_pose,
    project_points,
    project_points_with_jacobian,
    state_from_camera_pose,
    wrap_angle,
)
from common.target import TargetLayout, aruco_dictionary

if TYPE_CHECKING:
    from common.config import Config

__all__ = [
    "NoEstimate",
    "PoseEstimate",
    "PoseEstimator",
    "Reason",
    "estimate_message",
    "use_one_opencv_thread",
]

FloatArray = npt.NDArray[np.float64]


class Reason(StrEnum):
    """Why a frame gave no estimate (the value is the wire string)."""

    NO_FRAME = "no_frame"  # None instead of an image
    WRONG_TYPE = "wrong_type"  # not a numpy array
    WRONG_DTYPE = "wrong_dtype"  # not uint8
    WRONG_SIZE = "wrong_size"  # not (height, width[, 1|3|4]) of the configured camera
    BLANK_FRAME = "blank_frame"  # (nearly) uniform image: lens cap, dead sensor, dropped frame
    NO_TARGET = "no_target"  # no marker of the configured id and no candidate quad
    PARTIAL_TARGET = "partial_target"  # marker cut by the image border, or occluded
    PNP_FAILED = "pnp_failed"  # solvePnP returned no solution
    AMBIGUOUS = "ambiguous"  # two planar solutions fit alike and no prediction decides
    POOR_FIT = "poor_fit"  # reprojection error above vision.max_reproj_px
    OUT_OF_RANGE = "out_of_range"  # farther than vision.max_range_m
    IMPLAUSIBLE_POSE = "implausible_pose"  # chi >= 0 or |psi| >= pi/2


@dataclass(frozen=True)
class NoEstimate:
    """No estimate from this frame: ``reason`` and a human-readable ``detail``."""

    reason: Reason
    detail: str = ""
    roi_used: bool = False
    elapsed_ms: float = 0.0
    detect_ms: float = 0.0


@dataclass(frozen=True)
class PoseEstimate:
    """One accepted estimate of the vehicle state from a frame.

    ``state`` = (chi, y, z, psi) in G (m, rad), psi in (-pi, pi]; ``cov`` the 4x4
    covariance (m^2, rad^2) from the projection Jacobian; ``reproj_px`` the RMS
    reprojection error of the corners (px); ``n_corners`` the corners used; ``range_m``
    the distance camera - target centre (m); ``roi_used`` True if found in the region of
    interest of the predicted pose; ``ambiguity_ratio`` the error ratio best / other of the
    two planar solutions (near 1: ambiguous); ``used_prediction`` True if the predicted
    state chose between them; ``corners_px`` the refined corners (4 x (u, v)) in pixels;
    ``elapsed_ms`` the estimator's wall time, ``detect_ms`` the part of it until the
    corners were found and refined (the rest is the pose fit and covariance).
    """

    state: tuple[float, float, float, float]
    cov: tuple[tuple[float, ...], ...]
    reproj_px: float
    n_corners: int
    range_m: float
    roi_used: bool
    ambiguity_ratio: float
    used_prediction: bool
    corners_px: tuple[tuple[float, float], ...] = field(default=())
    elapsed_ms: float = 0.0
    detect_ms: float = 0.0

    @property
    def x(self) -> FloatArray:
        """The state as a numpy array [chi, y, z, psi] (m, rad)."""
        return np.array(self.state, dtype=float)

    @property
    def covariance(self) -> FloatArray:
        """The covariance as a 4x4 numpy array (m^2, rad^2)."""
        return np.array(self.cov, dtype=float)


@dataclass
class _Candidate:
    """One pose hypothesis: state, its RMS residual (px), the pose (R_CG, t) and, for the
    4-DOF fit, the projection Jacobian (8, 4) at the state."""

    state: FloatArray
    rms: float
    R_CG: FloatArray
    t: FloatArray
    J4: FloatArray | None = None


def estimate_message(
    result: PoseEstimate | NoEstimate,
    *,
    stamp: float,
    k: int,
    wake_id: int,
    frame_stamp: float,
    timing_ms: dict[str, float] | None = None,
) -> Estimate:
    """Return the wire :class:`common.messages.Estimate` of ``result`` (the state in G, m
    and rad, its covariance, the fit; or the reason there is none): measured from the frame
    of step ``k`` exposed at ``frame_stamp`` for the wake ``wake_id``, built at ``stamp``
    (s, the sender's clock), with ``timing_ms`` (where vision's time went, ms; see
    :class:`common.messages.Estimate`). The one place the vision service and the
    one-process loop turn an estimate into the message."""
    timing = {name: round(max(0.0, ms), 3) for name, ms in (timing_ms or {}).items()}
    if isinstance(result, PoseEstimate):
        return Estimate(
            stamp=stamp,
            k=k,
            ok=True,
            wake_id=wake_id,
            frame_stamp=frame_stamp,
            state=[float(v) for v in result.x],
            covariance=[float(v) for v in np.asarray(result.covariance).ravel()],
            reproj_px=float(result.reproj_px),
            n_corners=int(result.n_corners),
            range_m=float(result.range_m),
            timing_ms=timing,
        )
    return Estimate(
        stamp=stamp,
        k=k,
        ok=False,
        wake_id=wake_id,
        frame_stamp=frame_stamp,
        reason=str(result.reason.value),
        timing_ms=timing,
    )


def detector_parameters(refine: str, window_px: int | None = None) -> Any:
    """Return the ArUco DetectorParameters of the estimator: OpenCV's corner refinement for
    ``refine`` (``vision.refine``; none for "edges", ours), and the adaptive threshold's
    windows 3, 13 and 23 px, or the one window ``window_px``."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {
        "edges": cv2.aruco.CORNER_REFINE_NONE,
        "none": cv2.aruco.CORNER_REFINE_NONE,
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
        "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    }[refine]
    # One marker is expected: the white plate's outline (a quad 2 modules outside the
    # marker) must not count as "too close" a candidate, or OpenCV drops the marker.
    params.minMarkerDistanceRate = 0.02
    params.adaptiveThreshWinSizeMin = 3 if window_px is None else window_px
    params.adaptiveThreshWinSizeMax = 23 if window_px is None else window_px
    params.adaptiveThreshWinSizeStep = 10
    params.minMarkerPerimeterRate = 0.03
    params.maxMarkerPerimeterRate = 4.0
    params.perspectiveRemovePixelPerCell = 6
    params.detectInvertedMarker = False
    params.minDistanceToBorder = 1
    return params


def use_one_opencv_thread() -> None:
    """Run OpenCV's functions on the calling thread only (process-wide setting).

    A 640x480 frame is too small for OpenCV's thread pool to pay: on the 2-core machine
    of docs/performance.md the default pool (2 threads) spent ~8.4 ms of CPU per frame
    of the closed loop (render + detection + pose) against ~6.0 ms with one thread, at
    the same wall time. The vision process and the one-process vision loop call this.
    """
    cv2.setNumThreads(1)


class PoseEstimator:
    """Turns frames into :class:`PoseEstimate` or :class:`NoEstimate` (never raises).

    ``cfg`` gives the camera (intrinsics, mounting), the target layout and ``[vision]``.
    Keep one per process: it holds the OpenCV detectors.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.vis = cfg.vision
        self.intrinsics = Intrinsics.from_config(cfg)
        self.layout = TargetLayout.from_config(cfg)
        self.mount = tuple(float(v) for v in cfg.camera.mount_xyz_m)
        self.K = self.intrinsics.K
        self._obj_M = self.layout.corners_M().astype(np.float64)
        self._obj_G = self.layout.corners_G()
        self._open_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        dictionary = aruco_dictionary(self.layout.dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary, detector_parameters(self.vis.refine))
        #: the same detector with one threshold window (vision.fast_threshold_window_px),
        #: tried first; None when 0 (off)
        self._fast_detector: Any = None
        if self.vis.fast_threshold_window_px > 0:
            fast = detector_parameters(self.vis.refine, self.vis.fast_threshold_window_px)
            self._fast_detector = cv2.aruco.ArucoDetector(dictionary, fast)
        #: when the current estimate's corners were found (perf_counter s; :meth:`_accept`)
        self._t_detected: float | None = None

    # -- public ------------------------------------------------------------------------------

    def estimate(self, frame: Any, predicted: Vector | None = None) -> PoseEstimate | NoEstimate:
        """Return the pose estimate of ``frame``, or a :class:`NoEstimate` with its reason.

        ``frame``: uint8 image (height, width) grey or (height, width, 3) BGR (4: BGRA) of
        the configured camera. ``predicted``: optional predicted state [chi, y, z, psi] in
        G (m, rad), used to search a region of interest first and to choose between the
        two planar solutions.
        """
        start = time.perf_counter()
        self._t_detected = None
        try:
            result = self._estimate(frame, predicted)
        except cv2.error as exc:  # a corrupt frame that OpenCV refuses
            result = NoEstimate(Reason.WRONG_SIZE, f"OpenCV refused the frame: {exc.err}")
        end = time.perf_counter()
        elapsed = 1e3 * (end - start)
        detect = 1e3 * ((self._t_detected or end) - start)
        if isinstance(result, NoEstimate):
            return NoEstimate(result.reason, result.detail, result.roi_used, elapsed, detect)
        return PoseEstimate(**{**result.__dict__, "elapsed_ms": elapsed, "detect_ms": detect})

    # -- steps -------------------------------------------------------------------------------

    def _check_frame(self, frame: Any) -> NoEstimate | None:
        """Return why ``frame`` cannot be used, or None if it is a usable image."""
        intr = self.intrinsics
        if frame is None:
            return NoEstimate(Reason.NO_FRAME, "no frame")
        if not isinstance(frame, np.ndarray):
            return NoEstimate(Reason.WRONG_TYPE, f"expected a numpy array, got {type(frame)}")
        if frame.dtype != np.uint8:
            return NoEstimate(Reason.WRONG_DTYPE, f"expected uint8, got {frame.dtype}")
        shape_ok = frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] in (1, 3, 4))
        if not shape_ok or frame.shape[:2] != (intr.height, intr.width):
            return NoEstimate(
                Reason.WRONG_SIZE,
                f"expected ({intr.height}, {intr.width}[, 3]), got {tuple(frame.shape)}",
            )
        small = frame[::8, ::8]
        if int(small.max()) - int(small.min()) < 8:
            return NoEstimate(Reason.BLANK_FRAME, "the frame is (nearly) uniform")
        return None

    @staticmethod
    def _grey(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """Return the contiguous grey uint8 version of a (region of a) checked frame."""
        if image.ndim == 2:
            return np.ascontiguousarray(image)
        if image.shape[2] == 1:
            return np.ascontiguousarray(image[:, :, 0])
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return np.asarray(cv2.cvtColor(np.ascontiguousarray(image), code), dtype=np.uint8)

    def _estimate(self, frame: Any, predicted: Vector | None) -> PoseEstimate | NoEstimate:
        refused = self._check_frame(frame)
        if refused is not None:
            return refused
        pred = None
        if predicted is not None:
            p = np.asarray(predicted, dtype=float).reshape(-1)
            if p.shape == (4,) and np.all(np.isfinite(p)):
                pred = p
        roi = self._roi(pred) if pred is not None else None
        if roi is not None:
            # Region of interest around the predicted target: detect and refine there.
            x0, y0, x1, y1 = roi
            grey_roi = self._grey(frame[y0:y1, x0:x1])
            corners, _ = self._detect(grey_roi)
            if corners is not None:
                offset = np.array([x0, y0], dtype=float)
                if self.intrinsics.distorted:
                    refined = self._refine_ideal(grey_roi, corners + offset, offset)
                else:
                    refined = self._refine(grey_roi, corners) + offset
                return self._accept(refined, pred, True)
        grey = self._grey(frame)
        corners, n_candidates = self._detect(grey)
        roi_tried = roi is not None
        if corners is None:
            if n_candidates > 0:
                return NoEstimate(
                    Reason.PARTIAL_TARGET,
                    f"{n_candidates} marker-like quad(s) found but none decoded as id "
                    f"{self.layout.marker_id} (occluded or damaged target)",
                    roi_tried,
                )
            if pred is not None and not self._predicted_in_view(pred):
                return NoEstimate(
                    Reason.PARTIAL_TARGET,
                    "no marker found; the predicted pose puts the target across the border",
                    roi_tried,
                )
            return NoEstimate(Reason.NO_TARGET, "no marker in the frame", roi_tried)
        if self.intrinsics.distorted:
            return self._accept(self._refine_ideal(grey, corners, np.zeros(2)), pred, False)
        return self._accept(self._refine(grey, corners), pred, False)

    def _refine_ideal(
        self, grey: npt.NDArray[np.uint8], corners_img: FloatArray, offset: FloatArray
    ) -> FloatArray:
        """Return the corners (4, 2) in ideal (undistorted) full-frame pixels, refined
        through the lens: ``corners_img`` are the detector's full-frame image pixels,
        ``grey`` the image (or region of interest) whose pixel (0, 0) is the frame's
        ``offset``. Edge fits run where the edges are straight, sampling through the lens."""
        intr = self.intrinsics
        ideal = intr.undistort(corners_img)
        if self.vis.refine != "edges":
            return ideal  # OpenCV refined them in the image; only the lens is undone
        refined = ideal
        for half_window, step, density in ((12.0, 1.0, 0.5), (4.0, 0.5, 1.0)):
            better = refine_corners_by_edges(
                grey,
                refined,
                half_window,
                step,
                density,
                to_image=lambda p: intr.distort(p) - offset,
            )
            if better is None:
                return refined
            refined = better
        return refined

    def _accept(
        self, corners: FloatArray, pred: FloatArray | None, roi_used: bool
    ) -> PoseEstimate | NoEstimate:
        """Return the pose of refined full-frame ``corners`` (ideal pixels), or why it is
        refused."""
        self._t_detected = time.perf_counter()  # detection and refinement end here
        if not self.intrinsics.contains(self.intrinsics.distort(corners), self.vis.edge_margin_px):
            return NoEstimate(
                Reason.PARTIAL_TARGET, "a marker corner is at the image border", roi_used
            )
        return self._pose(corners, pred, roi_used)

    def _predicted_in_view(self, pred: FloatArray) -> bool:
        """Return True if the predicted state sees the whole marker (with the edge margin)."""
        uv, depth = project_points(pred, self._obj_G, self.intrinsics, self.mount)
        return bool(np.all(depth > 0)) and self.intrinsics.contains(
            self.intrinsics.distort(uv), self.vis.edge_margin_px
        )

    def _roi(self, pred: FloatArray) -> tuple[int, int, int, int] | None:
        """Return the region of interest (x0, y0, x1, y1) around the predicted plate, or None."""
        uv, depth = project_points(pred, self.layout.plate_corners_G(), self.intrinsics, self.mount)
        if np.any(depth <= 0.02) or not np.all(np.isfinite(uv)):
            return None
        uv = self.intrinsics.distort(uv)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        size = hi - lo
        grow = self.vis.roi_margin * size + 4.0
        lo, hi = lo - grow, hi + grow
        centre = 0.5 * (lo + hi)
        half = np.maximum(0.5 * (hi - lo), 0.5 * self.vis.roi_min_px)
        W, H = self.intrinsics.width, self.intrinsics.height
        x0, y0 = max(int(centre[0] - half[0]), 0), max(int(centre[1] - half[1]), 0)
        x1, y1 = min(int(centre[0] + half[0]) + 1, W), min(int(centre[1] + half[1]) + 1, H)
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        if (x1 - x0) * (y1 - y0) > 0.6 * W * H:
            return None  # as large as the frame: no gain
        return x0, y0, x1, y1

    def _detect(self, grey: npt.NDArray[np.uint8]) -> tuple[FloatArray | None, int]:
        """Return the configured marker's corners (4, 2) in ``grey`` and the number of
        undecoded candidate quads (0 when the marker was found).

        A bright particle (marine snow) on the black border breaks the border's contour,
        so detection runs on a 3x3 median of the image and, if that finds nothing, once
        more on a 5x5 morphological opening (which removes bright specks up to ~5 px).
        Only the detector's coarse corners come from these filtered images. On the median,
        one adaptive-threshold window (``vision.fast_threshold_window_px``) is tried before
        the detector's three: a third of their cost where it finds the marker.
        """
        blurred = np.asarray(cv2.medianBlur(grey, 3), dtype=np.uint8)
        if self._fast_detector is not None:
            corners, _ = self._detect_in(blurred, self._fast_detector)
            if corners is not None:
                return corners, 0
        corners, rejected = self._detect_in(blurred)
        if corners is None:
            opened = cv2.morphologyEx(grey, cv2.MORPH_OPEN, self._open_kernel)
            corners, rejected = self._detect_in(np.asarray(opened, dtype=np.uint8))
        if corners is not None:
            return corners, 0
        big = 0
        min_side = 0.04 * max(grey.shape)
        for quad in rejected:
            q = np.asarray(quad, dtype=float).reshape(-1, 2)
            sides = np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)
            if sides.min() >= min_side:
                big += 1
        return None, big

    def _detect_in(
        self, img: npt.NDArray[np.uint8], detector: Any = None
    ) -> tuple[FloatArray | None, Any]:
        """Return (the configured marker's corners (4, 2) or None, rejected candidates)
        found by ``detector`` (default: the one with all threshold windows)."""
        corners, ids, rejected = (detector or self._detector).detectMarkers(img)
        found = [
            np.asarray(c, dtype=np.float64).reshape(4, 2)
            for c, i in zip(corners, np.asarray(ids).reshape(-1), strict=False)
            if int(i) == self.layout.marker_id
        ]
        if not found:
            return None, rejected
        # The outer and the inner outline of the black border can both decode: keep the
        # outer one (the largest quad).
        return max(found, key=lambda q: abs(float(cv2.contourArea(q.astype(np.float32))))), rejected

    # -- corner refinement ------------------------------------------------------------------

    def _refine(self, grey: npt.NDArray[np.uint8], corners: FloatArray) -> FloatArray:
        """Return the corners (4, 2) refined by the configured method, px."""
        if self.vis.refine != "edges":
            return corners
        # A wide first pass (up to 0.6 module): the detector may return the inner outline
        # of the black border, several pixels inside; then narrow passes.
        refined = corners
        for half_window, step, density in ((12.0, 1.0, 0.5), (4.0, 0.5, 1.0)):
            better = refine_corners_by_edges(grey, refined, half_window, step, density)
            if better is None:
                return refined
            refined = better
        return refined

    # -- pose --------------------------------------------------------------------------------

    def _candidates(self, corners: FloatArray) -> list[_Candidate]:
        """Return the IPPE solutions as candidates sorted by RMS residual (px).

        ``vision.pose = "4dof"``: each solution is refined on the 4-DOF model (roll = pitch
        = 0) and its residual, Jacobian and pose are those of the refined state.
        """
        img = corners.reshape(4, 1, 2).astype(np.float64)
        n, rvecs, tvecs, _errs = cv2.solvePnPGeneric(
            self._obj_M.reshape(4, 1, 3), img, self.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        out: list[_Candidate] = []
        for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
            R_CM, _ = cv2.Rodrigues(rvec)
            R_CG = R_CM @ R_GM.T
            t = np.asarray(tvec, dtype=float).reshape(3)
            state, _tilt = state_from_camera_pose(R_CG, t, self.mount)
            if self.vis.pose == "4dof":
                state, rms, J4 = self._refine_4dof(state, corners)
                R_CG, t = camera_pose(state, self.mount)
                out.append(_Candidate(state=state, rms=rms, R_CG=R_CG, t=t, J4=J4))
            else:
                rms = self._rms(R_CG, t, corners)
                out.append(_Candidate(state=state, rms=rms, R_CG=R_CG, t=t))
        out.sort(key=lambda c: c.rms)
        return out

    def _refine_4dof(
        self, x0: FloatArray, corners: FloatArray
    ) -> tuple[FloatArray, float, FloatArray]:
        """Return (state, RMS residual px, Jacobian (8, 4)) of the state minimising the corner
        reprojection error with roll = pitch = 0: Gauss-Newton from ``x0`` with the analytic
        projection Jacobian of common/optics.py."""
        x = np.array(x0, dtype=float)
        target = corners.reshape(-1)
        uv, _depth, J = project_points_with_jacobian(x, self._obj_G, self.intrinsics, self.mount)
        r = uv.reshape(-1) - target
        for _ in range(6):
            try:
                delta = np.linalg.solve(J.T @ J, -J.T @ r)
            except np.linalg.LinAlgError:
                break
            x = x + delta
            uv, _depth, J = project_points_with_jacobian(
                x, self._obj_G, self.intrinsics, self.mount
            )
            r = uv.reshape(-1) - target
            if np.max(np.abs(delta)) < 1e-7:
                break
        x[3] = wrap_angle(float(x[3]))
        rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2.0))
        return x, rms, J

    def _rms(self, R_CG: FloatArray, t: FloatArray, corners: FloatArray) -> float:
        """Return the RMS reprojection error (px) of the pose (R_CG, t) (cv2.projectPoints)."""
        rvec, _ = cv2.Rodrigues(R_CG)
        proj, _ = cv2.projectPoints(self._obj_G.reshape(-1, 1, 3), rvec, t, self.K, None)
        return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))

    def _sigma(self, cand: _Candidate, corners: FloatArray) -> float:
        """Return the corner noise (px) for the covariance: the larger of
        ``vision.corner_sigma_px`` and the residual corrected for the fitted parameters."""
        n_res = corners.size
        n_par = 4 if self.vis.pose == "4dof" else 6
        return max(self.vis.corner_sigma_px, cand.rms * math.sqrt(n_res / max(n_res - n_par, 1)))

    def _covariance_fast(self, cand: _Candidate, corners: FloatArray) -> FloatArray:
        """Return the 4x4 state covariance sigma^2 (J4' J4)^-1 (m^2, rad^2) from the 4-DOF
        projection Jacobian J4 of the refined state (equal to cv2.projectPoints' Jacobian
        chained through the pose, see :meth:`_covariance`; tests/test_vision_estimator.py)."""
        if cand.J4 is None:
            return self._covariance(cand, corners)
        sigma = self._sigma(cand, corners)
        try:
            cov = np.asarray(sigma * sigma * np.linalg.inv(cand.J4.T @ cand.J4), dtype=np.float64)
        except np.linalg.LinAlgError:
            cov = np.full((4, 4), np.inf)
        return 0.5 * (cov + cov.T)

    def _covariance(self, cand: _Candidate, corners: FloatArray) -> FloatArray:
        """Return the 4x4 state covariance (m^2, rad^2) from cv2.projectPoints' Jacobian.

        J6 = d(pixels)/d(rvec, tvec) at the estimate and the corner noise sigma (the larger
        of ``vision.corner_sigma_px`` and the residual, corrected for the fitted degrees of
        freedom). 4-DOF: the pose is a function of the state, J4 = J6 d(rvec, tvec)/dx and
        cov = sigma^2 (J4' J4)^-1. 6-DOF: cov6 = sigma^2 (J6' J6)^-1 mapped by dx/d(rvec, tvec).
        """
        rvec, _ = cv2.Rodrigues(cand.R_CG)
        _, J = cv2.projectPoints(self._obj_G.reshape(-1, 1, 3), rvec, cand.t, self.K, None)
        J6 = np.asarray(J, dtype=float)[:, :6]
        sigma = self._sigma(cand, corners)
        h = 1e-6
        try:
            if self.vis.pose == "4dof":
                A = np.empty((6, 4))  # d(rvec, tvec) / d(state)
                for k in range(4):
                    dx = np.zeros(4)
                    dx[k] = h
                    Rp, tp = camera_pose(cand.state + dx, self.mount)
                    Rm, tm = camera_pose(cand.state - dx, self.mount)
                    A[:3, k] = (cv2.Rodrigues(Rp)[0] - cv2.Rodrigues(Rm)[0]).reshape(3) / (2 * h)
                    A[3:, k] = (tp - tm) / (2 * h)
                J4 = J6 @ A
                cov = np.asarray(sigma * sigma * np.linalg.inv(J4.T @ J4), dtype=np.float64)
            else:
                cov6 = sigma * sigma * np.linalg.inv(J6.T @ J6)
                B = np.empty((4, 6))  # d(state) / d(rvec, tvec)
                for k in range(6):
                    d6 = np.zeros(6)
                    d6[k] = h
                    sp = self._state_of(rvec.reshape(3) + d6[:3], cand.t + d6[3:])
                    sm = self._state_of(rvec.reshape(3) - d6[:3], cand.t - d6[3:])
                    diff = sp - sm
                    diff[3] = wrap_angle(float(diff[3]))
                    B[:, k] = diff / (2 * h)
                cov = B @ cov6 @ B.T
        except np.linalg.LinAlgError:
            cov = np.full((4, 4), np.inf)
        return 0.5 * (cov + cov.T)

    def _state_of(self, rvec: FloatArray, t: FloatArray) -> FloatArray:
        """Return the state of the camera pose (rvec, tvec) of an object in G."""
        R_CG, _ = cv2.Rodrigues(rvec)
        return state_from_camera_pose(R_CG, t, self.mount)[0]

    def _pose(
        self, corners: FloatArray, pred: FloatArray | None, roi_used: bool
    ) -> PoseEstimate | NoEstimate:
        cands = self._candidates(corners)
        if not cands:
            return NoEstimate(Reason.PNP_FAILED, "solvePnPGeneric gave no solution", roi_used)
        best = cands[0]
        ratio = 0.0
        used_prediction = False
        if len(cands) > 1:
            other = cands[1]
            ratio = best.rms / other.rms if other.rms > 0 else 1.0
            same = (
                abs(wrap_angle(float(best.state[3] - other.state[3]))) < math.radians(1.0)
                and float(np.linalg.norm(best.state[:3] - other.state[:3])) < 0.01
            )
            if not same and ratio >= self.vis.ambiguity_ratio:
                if pred is None:
                    return NoEstimate(
                        Reason.AMBIGUOUS,
                        f"two planar solutions fit alike (error ratio {ratio:.2f}) and no "
                        "predicted state was given",
                        roi_used,
                    )
                best = min(cands[:2], key=lambda c: _distance_to(c.state, pred))
                used_prediction = True
        x = best.state
        range_m = float(np.linalg.norm(best.t))
        if best.rms > self.vis.max_reproj_px:
            return NoEstimate(
                Reason.POOR_FIT,
                f"reprojection error {best.rms:.2f} px > {self.vis.max_reproj_px} px",
                roi_used,
            )
        if range_m > self.vis.max_range_m:
            return NoEstimate(
                Reason.OUT_OF_RANGE, f"range {range_m:.2f} m > {self.vis.max_range_m} m", roi_used
            )
        if x[0] >= 0.0 or abs(x[3]) >= 0.5 * math.pi:
            return NoEstimate(
                Reason.IMPLAUSIBLE_POSE,
                f"chi = {x[0]:.3f} m, psi = {math.degrees(x[3]):.1f} deg is not a view of the face",
                roi_used,
            )
        cov = self._covariance_fast(best, corners)
        return PoseEstimate(
            state=(float(x[0]), float(x[1]), float(x[2]), float(x[3])),
            cov=tuple(tuple(float(v) for v in row) for row in cov),
            reproj_px=best.rms,
            n_corners=int(corners.shape[0]),
            range_m=range_m,
            roi_used=roi_used,
            ambiguity_ratio=ratio,
            used_prediction=used_prediction,
            corners_px=tuple((float(u), float(v)) for u, v in corners),
        )


def _distance_to(x: FloatArray, pred: FloatArray) -> float:
    """Return a distance between two states: position (m) over range plus heading (rad)."""
    rng = max(float(np.linalg.norm(pred[:3])), 0.1)
    return float(np.linalg.norm(x[:3] - pred[:3])) / rng + abs(wrap_angle(float(x[3] - pred[3])))


def refine_corners_by_edges(
    grey: npt.NDArray[np.uint8],
    corners: FloatArray,
    max_half_window_px: float = 4.0,
    step_px: float = 0.5,
    samples_per_px: float = 1.0,
    to_image: Callable[[FloatArray], FloatArray] | None = None,
) -> FloatArray | None:
    """Return the marker corners (4, 2) refined by straight-line fits of its outer edges, px.

    ``corners`` (4, 2) are the detector's corners in order around the quad. Across each
    edge, the intensity is sampled (bilinear, 0.5 px steps) along the outward normal at
    ~1 sample per pixel of edge; the centroid of the positive gradient (dark border to
    white plate) locates the edge; a weighted line is fitted (with one pass of outlier
    rejection, e.g. marine snow) and adjacent lines are intersected. Returns None when an
    edge has too few usable samples or the lines are degenerate. ``max_half_window_px``
    bounds the half width of the profile (at most 0.6 module), ``step_px`` is its sampling
    step and ``samples_per_px`` the density of profiles along the edge.

    ``to_image`` (through a distorting lens): ``corners`` and the result are ideal
    (undistorted) pixels, where the edges are straight, and ``to_image`` maps ideal pixels
    (n, 2) to the pixels of ``grey`` where they are sampled.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    centroid = c.mean(axis=0)
    nxt = np.roll(c, -1, axis=0)  # edge k runs from corner k to corner k+1
    lengths = np.linalg.norm(nxt - c, axis=1)
    if float(lengths.min()) < 6.0:
        return None
    module = float(lengths.mean()) / 6.0
    w = float(np.clip(0.6 * module, 1.5, max_half_window_px))
    offsets = np.arange(-w, w + 1e-9, step_px)
    H, W = grey.shape
    d = (nxt - c) / lengths[:, None]
    nrm = np.column_stack((d[:, 1], -d[:, 0]))
    inward = np.sum(nrm * (0.5 * (c + nxt) - centroid), axis=1) < 0
    nrm[inward] = -nrm[inward]
    t0 = np.clip((w + 1.5) / lengths, 0.08, 0.3)
    usable = float(lengths.mean()) * (1 - 2 * float(t0.mean()))
    m = int(max(6, min(120, round(usable * samples_per_px))))
    frac = np.linspace(0.0, 1.0, m)
    s = (t0[:, None] + frac[None, :] * (1 - 2 * t0[:, None])) * lengths[:, None]  # (4, m)
    base = c[:, None, :] + s[:, :, None] * d[:, None, :]  # (4, m, 2)
    pts = base[:, :, None, :] + offsets[None, None, :, None] * nrm[:, None, None, :]
    if to_image is not None:
        pts = to_image(pts.reshape(-1, 2)).reshape(pts.shape)
        lo = np.floor(pts.reshape(-1, 2).min(axis=0) - 3).astype(int)
        hi = np.ceil(pts.reshape(-1, 2).max(axis=0) + 3).astype(int)
    else:
        lo = np.floor(c.min(axis=0) - w - 3).astype(int)
        hi = np.ceil(c.max(axis=0) + w + 3).astype(int)
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]) + 1, W), min(int(hi[1]) + 1, H)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    patch = grey[y0:y1, x0:x1].astype(np.float32)
    mapx = (pts[..., 0] - x0).astype(np.float32).reshape(4 * m, -1)
    mapy = (pts[..., 1] - y0).astype(np.float32).reshape(4 * m, -1)
    prof = cv2.remap(patch, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grad = np.clip(np.diff(prof.astype(np.float64), axis=1), 0.0, None).reshape(4, m, -1)
    mid = 0.5 * (offsets[1:] + offsets[:-1])
    weight = grad.sum(axis=2)  # (4, m)
    e = (grad * mid[None, None, :]).sum(axis=2) / np.maximum(weight, 1e-9)
    med = np.median(weight, axis=1, keepdims=True)
    wts = np.where(weight > 0.3 * med, weight, 0.0)
    if int((wts > 0).sum(axis=1).min()) < 5:
        return None
    fit = _fit_lines(s, e, wts)
    if fit is None:
        return None
    resid = e - (fit[0][:, None] + fit[1][:, None] * s)
    rms = np.sqrt((wts * resid**2).sum(axis=1) / wts.sum(axis=1))
    keep = np.abs(resid) <= np.maximum(2.5 * rms, 0.15)[:, None]
    wts2 = np.where(keep, wts, 0.0)
    if int((wts2 > 0).sum(axis=1).min()) >= 5:
        fit = _fit_lines(s, e, wts2) or fit
    a, b = fit
    points = c + a[:, None] * nrm
    dirs = d + b[:, None] * nrm
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Corner k is where edge k-1 (from corner k-1 to k) meets edge k.
    p1, d1 = np.roll(points, 1, axis=0), np.roll(dirs, 1, axis=0)
    det = d1[:, 0] * (-dirs[:, 1]) - d1[:, 1] * (-dirs[:, 0])
    if float(np.min(np.abs(det))) < 1e-6:
        return None
    rhs = points - p1
    t1 = (rhs[:, 0] * (-dirs[:, 1]) - rhs[:, 1] * (-dirs[:, 0])) / det
    out = p1 + t1[:, None] * d1
    if float(np.max(np.linalg.norm(out - c, axis=1))) > max(3.0, 1.5 * w):
        return None  # the fit wandered off: keep the detector's corners
    return out


def _fit_lines(s: FloatArray, e: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Return (a, b), each (k,), of the weighted least-squares lines e = a + b s, row by row
    of the (k, m) arrays, or None if a row is degenerate."""
    sw = w.sum(axis=1)
    if float(sw.min()) <= 0:
        return None
    ms = (w * s).sum(axis=1) / sw
    me = (w * e).sum(axis=1) / sw
    ds = s - ms[:, None]
    var = (w * ds * ds).sum(axis=1)
    if float(var.min()) <= 1e-12:
        return None
    b = (w * ds * (e - me[:, None])).sum(axis=1) / var
    return me - b * ms, b
