"""The pinhole camera and the one transform between the target frame G and the camera.

Owns: the intrinsics derived from the angles of view (a, b) of the constraints (8a)-(8b),
the rotations between G, the body frame B and the camera's optical frame C, the map
from a state x = [chi, y, z, psi] to the camera pose and back, and the projection of
points of G into the image. The renderer (services/simplant/camera.py) and the pose
estimator (services/vision/estimator.py) both use these functions and nothing else for
geometry, so the two ends cannot disagree on a sign.

Frames (all right-handed, metres):

- G, the target frame (docs/math.md section 1): origin at the target centre, ``chi``
  normal to the target pointing into its face (the vehicle is at chi < 0), ``y`` to
  starboard as seen by the vehicle facing the target, ``z`` down.
- B, the body frame: x forward (the heading), y starboard, z down. Roll and pitch are
  zero, psi is positive turning to port, so x_B = (cos psi, -sin psi, 0) and
  y_B = (sin psi, cos psi, 0) in G (common/model.py).
- C, the camera's optical frame (OpenCV): x right, y down, z forward (x_C = y_B,
  y_C = z_B, z_C = x_B). At psi = 0: z_C = +chi, x_C = +y, y_C = +z.
- M, the marker frame of OpenCV's ``SOLVEPNP_IPPE_SQUARE``: origin at the target centre,
  x right and y up as seen by the viewer, z out of the face towards the viewer; so
  x_M = +y, y_M = -z, z_M = -chi.

A point X_G is seen at X_C = R_CG (X_G - p_G) where p_G is the optical centre in G, i.e.
OpenCV's ``rvec, tvec`` of an object in G are ``R_CG`` and ``t = -R_CG p_G``.

Pixels follow OpenCV: integer coordinates are pixel centres, the image spans
[-0.5, W - 0.5] x [-0.5, H - 0.5]. The intrinsics are fx = (W/2) / tan(a/2),
fy = (H/2) / tan(b/2) and the principal point is the image centre, which in this
convention is cx = W/2 - 0.5, cy = H/2 - 0.5 (W/2, H/2 in the convention where pixel i
covers [i, i+1)). The image borders are then exactly the rays at +-a/2, +-b/2 of (8a)-(8b).

A real lens comes from OpenCV's calibration (``camera.calibration_file``:
``camera_matrix`` and ``distortion_coefficients``, :func:`load_calibration`): then the
intrinsics are those of the file and ``Intrinsics.dist`` holds OpenCV's radial-tangential
coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]). Every projection here gives *ideal*
pixels (the pinhole of K); :meth:`Intrinsics.distort` maps them to where the lens puts
them in the image and :meth:`Intrinsics.undistort` back, with OpenCV's model, so that the
renderer (which distorts) and the estimator (which undistorts) share one lens.

Attitude: the paper's vehicle is level. :func:`camera_pose` and the projections take an
optional ``attitude`` = (roll, pitch) (rad, FRD: roll positive starboard down, pitch
positive nose up), composed as R_GB = Rz(-psi) Ry(pitch) Rx(roll) (psi positive to port
is a negative rotation about G's downward z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt


class _CameraSection(Protocol):
    width: int
    height: int
    calibration_file: str


class CameraConfig(Protocol):
    """What the optics read of a config (``common.config.Config`` is one): the angles of
    view ``a``, ``b`` (rad) and the ``camera`` section. A Protocol, so that this module
    needs nothing of the config module (which checks a calibration file with it)."""

    @property
    def a(self) -> float: ...

    @property
    def b(self) -> float: ...

    @property
    def camera(self) -> _CameraSection: ...


__all__ = [
    "R_BC",
    "R_GM",
    "CalibrationError",
    "CameraConfig",
    "Intrinsics",
    "Vector",
    "calibrated_fov_deg",
    "camera_pose",
    "load_calibration",
    "project_points",
    "project_points_with_jacobian",
    "rotation_G_from_body",
    "state_from_camera_pose",
    "target_plane_homography",
    "wrap_angle",
]

FloatArray = npt.NDArray[np.float64]
#: A state [chi, y, z, psi] (m, rad) or a mount offset [x, y, z] (m): a sequence or an array.
Vector = Sequence[float] | npt.NDArray[np.float64]
#: Roll and pitch (rad, FRD) of the vehicle; (0, 0) is the paper's level vehicle.
Attitude = tuple[float, float]
LEVEL: Attitude = (0.0, 0.0)
#: Numbers of OpenCV distortion coefficients this model evaluates (radial-tangential and
#: rational); the thin-prism and tilted models (12, 14) are refused.
_DIST_SIZES = (0, 4, 5, 8)


class CalibrationError(ValueError):
    """A camera calibration file that cannot be used; the message names the file."""


#: Columns are the camera axes (x_C, y_C, z_C) in the body frame: x_C = y_B, y_C = z_B,
#: z_C = x_B.
R_BC: FloatArray = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

#: Columns are the marker axes (x_M, y_M, z_M) in G: x_M = +y, y_M = -z, z_M = -chi.
R_GM: FloatArray = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def wrap_angle(angle: float) -> float:
    """Return ``angle`` (rad) wrapped into (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, see the module docstring) and the
    lens distortion ``dist`` (OpenCV's coefficients; () = none)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = ()

    @classmethod
    def from_angles(cls, a: float, b: float, width: int, height: int) -> Intrinsics:
        """Return the intrinsics whose image borders are the rays at +-a/2 and +-b/2 (rad)."""
        return cls(
            fx=(width / 2.0) / math.tan(a / 2.0),
            fy=(height / 2.0) / math.tan(b / 2.0),
            cx=width / 2.0 - 0.5,
            cy=height / 2.0 - 0.5,
            width=width,
            height=height,
        )

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> Intrinsics:
        """Return the intrinsics of ``cfg.camera``: those of ``calibration_file`` (read
        here; raises CalibrationError), or the pinhole of the angles a, b and image size."""
        cam = cfg.camera
        if cam.calibration_file:
            return load_calibration(cam.calibration_file, cam.width, cam.height)
        return cls.from_angles(cfg.a, cfg.b, cam.width, cam.height)

    @property
    def K(self) -> FloatArray:
        """The 3x3 camera matrix, px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """Return whether the lens has a non-zero distortion."""
        return any(v != 0.0 for v in self.dist)

    @property
    def dist_array(self) -> FloatArray | None:
        """The distortion coefficients as OpenCV takes them (None when there are none)."""
        return np.array(self.dist, dtype=np.float64) if self.distorted else None

    def distort(self, uv: npt.ArrayLike) -> FloatArray:
        """Return where the lens images the ideal pixels ``uv`` (n, 2): OpenCV's
        radial-tangential (and rational) model applied to the normalised coordinates."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return pts.copy()
        d = np.zeros(8)
        d[: len(self.dist)] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        x = (pts[:, 0] - self.cx) / self.fx
        y = (pts[:, 1] - self.cy) / self.fy
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack((self.fx * xd + self.cx, self.fy * yd + self.cy))

    def undistort(self, uv: npt.ArrayLike) -> FloatArray:
        """Return the ideal pixels (n, 2) of image pixels ``uv`` (the inverse of
        :meth:`distort`, by ``cv2.undistortPoints`` with P = K)."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return pts.copy()
        import cv2

        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2),
            self.K,
            self.dist_array,
            R=None,
            P=self.K,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def contains(self, uv: npt.ArrayLike, margin_px: float = 0.0) -> bool:
        """Return True if every point of ``uv`` (n, 2) lies inside the image by ``margin_px``."""
        pts = np.asarray(uv, dtype=float).reshape(-1, 2)
        lo = -0.5 + margin_px
        return bool(
            np.all(pts[:, 0] >= lo)
            and np.all(pts[:, 0] <= self.width - 0.5 - margin_px)
            and np.all(pts[:, 1] >= lo)
            and np.all(pts[:, 1] <= self.height - 0.5 - margin_px)
        )


def load_calibration(path: str | Path, width: int, height: int) -> Intrinsics:
    """Return the intrinsics and distortion of an OpenCV calibration file (YAML, XML or
    JSON as ``cv2.FileStorage`` writes: ``camera_matrix`` 3x3, ``distortion_coefficients``
    of 4, 5 or 8 values, and ``image_width`` / ``image_height`` when present).

    Raises CalibrationError naming the file when it is missing, unreadable, incomplete,
    not finite, of another image size than ``width`` x ``height``, or of a distortion
    model this code does not evaluate.
    """
    import cv2

    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"camera calibration file not found: {p}")
    try:
        # a malformed file makes OpenCV's binding raise cv2.error or SystemError
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except Exception as exc:
        raise CalibrationError(f"{p}: not an OpenCV calibration file ({exc})") from exc
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{p}: cannot be read as an OpenCV calibration file")
        K = fs.getNode("camera_matrix").mat()
        dist_node = fs.getNode("distortion_coefficients")
        dist = dist_node.mat() if not dist_node.empty() else np.zeros((1, 5))
        w_node, h_node = fs.getNode("image_width"), fs.getNode("image_height")
        size = (
            (int(w_node.real()), int(h_node.real()))
            if not w_node.empty() and not h_node.empty()
            else None
        )
    except CalibrationError:
        raise
    except Exception as exc:
        raise CalibrationError(f"{p}: unreadable calibration entries ({exc})") from exc
    finally:
        fs.release()
    if K is None or np.asarray(K).shape != (3, 3):
        raise CalibrationError(f"{p}: needs a 3x3 camera_matrix")
    K = np.asarray(K, dtype=np.float64)
    d = np.asarray(dist if dist is not None else np.zeros(5), dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(d))):
        raise CalibrationError(f"{p}: camera_matrix and distortion_coefficients must be finite")
    if d.size not in _DIST_SIZES:
        raise CalibrationError(
            f"{p}: {d.size} distortion coefficients; this model takes 4, 5 or 8 "
            "(radial-tangential, rational), not the thin-prism or tilted ones"
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0.0 or K[2].tolist() != [0.0, 0.0, 1.0]:
        raise CalibrationError(f"{p}: camera_matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    if size is not None and size != (width, height):
        raise CalibrationError(
            f"{p}: calibrated at {size[0]}x{size[1]}, the camera is configured "
            f"{width}x{height} (camera.width / camera.height)"
        )
    return Intrinsics(
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        width=width,
        height=height,
        dist=tuple(float(v) for v in d),
    )


def calibrated_fov_deg(intr: Intrinsics) -> tuple[float, float]:
    """Return the angles of view (a, b) in degrees that the camera sees whole: twice the
    smallest half-angle from the optical axis to the image border, horizontally and
    vertically, with the lens distortion undone (what constraints (8a)-(8b) may use)."""
    W, H = intr.width, intr.height
    n = 64
    xs, ys = np.linspace(-0.5, W - 0.5, n), np.linspace(-0.5, H - 0.5, n)
    left = np.column_stack((np.full(n, -0.5), ys))
    right = np.column_stack((np.full(n, W - 0.5), ys))
    top = np.column_stack((xs, np.full(n, -0.5)))
    bottom = np.column_stack((xs, np.full(n, H - 0.5)))
    half_a = min(
        abs(float(np.max(intr.undistort(left)[:, 0])) - intr.cx),
        abs(float(np.min(intr.undistort(right)[:, 0])) - intr.cx),
    )
    half_b = min(
        abs(float(np.max(intr.undistort(top)[:, 1])) - intr.cy),
        abs(float(np.min(intr.undistort(bottom)[:, 1])) - intr.cy),
    )
    return (
        2.0 * math.degrees(math.atan(half_a / intr.fx)),
        2.0 * math.degrees(math.atan(half_b / intr.fy)),
    )


def rotation_G_from_body(psi: float, attitude: Attitude = LEVEL) -> FloatArray:
    """Return R_GB (columns: body axes in G) for heading ``psi`` (rad, positive to port)
    and ``attitude`` = (roll, pitch) (rad, FRD): Rz(-psi) Ry(pitch) Rx(roll)."""
    c, s = math.cos(psi), math.sin(psi)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    roll, pitch = attitude
    if roll == 0.0 and pitch == 0.0:
        return R
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return R @ Ry @ Rx


def camera_pose(
    x: Vector, mount_xyz_m: Vector = (0.0, 0.0, 0.0), attitude: Attitude = LEVEL
) -> tuple[FloatArray, FloatArray]:
    """Return ``(R_CG, t)`` with X_C = R_CG X_G + t for the vehicle at state ``x``.

    ``x`` = [chi, y, z, psi] in G (m, rad); ``mount_xyz_m`` is the optical centre in the
    body frame (m); ``attitude`` (roll, pitch) in rad. ``t`` (m) is OpenCV's ``tvec`` of
    an object given in G.
    """
    R_GB = rotation_G_from_body(float(x[3]), attitude)
    R_GC = R_GB @ R_BC
    p_G = np.array([float(x[0]), float(x[1]), float(x[2])]) + R_GB @ np.asarray(
        mount_xyz_m, dtype=float
    )
    R_CG = R_GC.T
    return R_CG, -R_CG @ p_G


def state_from_camera_pose(
    R_CG: npt.ArrayLike, t: npt.ArrayLike, mount_xyz_m: Vector = (0.0, 0.0, 0.0)
) -> tuple[FloatArray, float]:
    """Return ``(x, tilt)``: the state [chi, y, z, psi] (m, rad) of a camera pose, and its tilt.

    ``R_CG``, ``t`` as returned by :func:`camera_pose`. psi is the heading of the optical
    axis projected on the chi-y plane, wrapped into (-pi, pi]. ``tilt`` (rad) is the angle
    between the pose's body z axis and G's z: the roll/pitch the state cannot represent.
    """
    R_CG = np.asarray(R_CG, dtype=float).reshape(3, 3)
    R_GC = R_CG.T
    p_G = -R_GC @ np.asarray(t, dtype=float).reshape(3)
    R_GB = R_GC @ R_BC.T
    heading = R_GB[:, 0]
    psi = wrap_angle(math.atan2(-heading[1], heading[0]))
    tilt = math.acos(max(-1.0, min(1.0, float(R_GB[2, 2]))))
    origin = p_G - rotation_G_from_body(psi) @ np.asarray(mount_xyz_m, dtype=float)
    return np.array([origin[0], origin[1], origin[2], psi]), tilt


def project_points(
    x: Vector,
    points_G: npt.ArrayLike,
    intr: Intrinsics,
    mount_xyz_m: Vector = (0.0, 0.0, 0.0),
    attitude: Attitude = LEVEL,
) -> tuple[FloatArray, FloatArray]:
    """Return ``(uv, depth)``: ideal pixels (n, 2) and camera depths z_C (n,, m) of points
    of G (``intr.distort`` gives where a real lens images them).

    ``points_G`` is (n, 3) in G (m). Points behind the camera get a depth <= 0 and a
    meaningless ``uv``; check ``depth`` before using them.
    """
    R_CG, t = camera_pose(x, mount_xyz_m, attitude)
    P = np.asarray(points_G, dtype=float).reshape(-1, 3) @ R_CG.T + t
    depth = P[:, 2]
    safe = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
    uv = np.column_stack((intr.fx * P[:, 0] / safe + intr.cx, intr.fy * P[:, 1] / safe + intr.cy))
    return uv, depth


def project_points_with_jacobian(
    x: Vector,
    points_G: npt.ArrayLike,
    intr: Intrinsics,
    mount_xyz_m: Vector = (0.0, 0.0, 0.0),
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return ``(uv, depth, J)``: pixels (n, 2), depths (n,) and d(uv)/dx (2n, 4).

    The same projection as :func:`project_points`, written out for zero roll and pitch
    (the paper's 4-DOF model), with its analytic Jacobian with respect to the state
    x = [chi, y, z, psi]; rows of ``J`` are u_0, v_0, u_1, v_1, ... (px per m, px per rad).
    With E = X_G - (chi, y, z) and the mount offset m, the body coordinates of a point are
    b = R_GB^T E - m, and u = fx b_y / b_x + cx, v = fy b_z / b_x + cy.
    """
    # On Python floats, point by point: for the marker's 4 corners (its one use, up to a
    # dozen calls a frame in the 4-DOF fit) two dozen numpy calls on (4,)-arrays cost
    # several times the arithmetic (34 against 9 us a call).
    P = np.asarray(points_G, dtype=float).reshape(-1, 3).tolist()
    m0, m1, m2 = (float(v) for v in np.asarray(mount_xyz_m, dtype=float).reshape(3))
    x0, x1, x2, psi = (float(v) for v in np.asarray(x, dtype=float).reshape(-1)[:4])
    c, s = math.cos(psi), math.sin(psi)
    fx, fy, cx, cy = float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy)
    uv_rows: list[tuple[float, float]] = []
    depth: list[float] = []
    J_rows: list[tuple[float, float, float, float]] = []
    for X, Y, Z in P:
        E0, E1, E2 = X - x0, Y - x1, Z - x2
        bx = c * E0 - s * E1 - m0
        by = s * E0 + c * E1 - m1
        bz = E2 - m2
        safe = 1e-12 if abs(bx) < 1e-12 else bx
        uv_rows.append((fx * by / safe + cx, fy * bz / safe + cy))
        depth.append(bx)
        # d b / d [chi, y, z, psi]: bx (-c, s, 0, -s E0 - c E1), by (-s, -c, 0, c E0 - s E1),
        # bz (0, 0, -1, 0); d(u, v) by the quotient rule
        p_x, p_y = -s * E0 - c * E1, c * E0 - s * E1
        ku, kv = fx / (safe * safe), fy / (safe * safe)
        J_rows.append((ku * (-s * bx + by * c), ku * (-c * bx - by * s), 0.0,
                       ku * (p_y * bx - by * p_x)))  # fmt: skip
        J_rows.append((kv * (bz * c), kv * (-bz * s), kv * (-bx), kv * (-bz * p_x)))
    uv = np.array(uv_rows, dtype=float).reshape(-1, 2)
    J = np.array(J_rows, dtype=float).reshape(-1, 4)
    return uv, np.array(depth, dtype=float), J


def target_plane_homography(
    x: Vector,
    intr: Intrinsics,
    plane_to_yz: npt.ArrayLike,
    mount_xyz_m: Vector = (0.0, 0.0, 0.0),
    attitude: Attitude = LEVEL,
) -> FloatArray:
    """Return the 3x3 homography from texture pixels of the plane chi = 0 to ideal pixels.

    ``plane_to_yz`` (3x3) maps homogeneous texture pixel coordinates (col, row, 1) to
    (y, z, 1) in G (m). The result maps (col, row, 1) to homogeneous ideal pixels.
    """
    R_CG, t = camera_pose(x, mount_xyz_m, attitude)
    M = np.column_stack((R_CG[:, 1], R_CG[:, 2], t))
    H: FloatArray = intr.K @ M @ np.asarray(plane_to_yz, dtype=float)
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
