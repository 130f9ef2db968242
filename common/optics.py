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
There is no lens distortion in the model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from common.config import Config

__all__ = [
    "R_BC",
    "R_GM",
    "Intrinsics",
    "Vector",
    "camera_pose",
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
    """Pinhole intrinsics in pixels (OpenCV convention, see the module docstring)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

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
    def from_config(cls, cfg: Config) -> Intrinsics:
        """Return the intrinsics of ``cfg.camera`` (angles a, b and image size)."""
        return cls.from_angles(cfg.a, cfg.b, cfg.camera.width, cfg.camera.height)

    @property
    def K(self) -> FloatArray:
        """The 3x3 camera matrix, px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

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


def rotation_G_from_body(psi: float) -> FloatArray:
    """Return R_GB (columns: body axes in G) for heading ``psi`` (rad, positive to port)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_pose(x: Vector, mount_xyz_m: Vector = (0.0, 0.0, 0.0)) -> tuple[FloatArray, FloatArray]:
    """Return ``(R_CG, t)`` with X_C = R_CG X_G + t for the vehicle at state ``x``.

    ``x`` = [chi, y, z, psi] in G (m, rad); ``mount_xyz_m`` is the optical centre in the
    body frame (m). ``t`` (m) is OpenCV's ``tvec`` of an object given in G.
    """
    R_GB = rotation_G_from_body(float(x[3]))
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
) -> tuple[FloatArray, FloatArray]:
    """Return ``(uv, depth)``: pixels (n, 2) and camera depths z_C (n,, m) of points of G.

    ``points_G`` is (n, 3) in G (m). Points behind the camera get a depth <= 0 and a
    meaningless ``uv``; check ``depth`` before using them.
    """
    R_CG, t = camera_pose(x, mount_xyz_m)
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
    P = np.asarray(points_G, dtype=float).reshape(-1, 3)
    m = np.asarray(mount_xyz_m, dtype=float)
    c, s = math.cos(float(x[3])), math.sin(float(x[3]))
    E0 = P[:, 0] - float(x[0])
    E1 = P[:, 1] - float(x[1])
    E2 = P[:, 2] - float(x[2])
    bx = c * E0 - s * E1 - m[0]
    by = s * E0 + c * E1 - m[1]
    bz = E2 - m[2]
    safe = np.where(np.abs(bx) < 1e-12, 1e-12, bx)
    uv = np.column_stack((intr.fx * by / safe + intr.cx, intr.fy * bz / safe + intr.cy))
    n = P.shape[0]
    zeros, ones = np.zeros(n), np.ones(n)
    # d b / d [chi, y, z, psi], each (n, 4).
    dbx = np.column_stack((-c * ones, s * ones, zeros, -s * E0 - c * E1))
    dby = np.column_stack((-s * ones, -c * ones, zeros, c * E0 - s * E1))
    dbz = np.column_stack((zeros, zeros, -ones, zeros))
    inv2 = 1.0 / (safe * safe)
    du = intr.fx * (dby * bx[:, None] - by[:, None] * dbx) * inv2[:, None]
    dv = intr.fy * (dbz * bx[:, None] - bz[:, None] * dbx) * inv2[:, None]
    J = np.empty((2 * n, 4))
    J[0::2] = du
    J[1::2] = dv
    return uv, bx, J


def target_plane_homography(
    x: Vector,
    intr: Intrinsics,
    plane_to_yz: npt.ArrayLike,
    mount_xyz_m: Vector = (0.0, 0.0, 0.0),
) -> FloatArray:
    """Return the 3x3 homography from texture pixels of the plane chi = 0 to image pixels.

    ``plane_to_yz`` (3x3) maps homogeneous texture pixel coordinates (col, row, 1) to
    (y, z, 1) in G (m). The result maps (col, row, 1) to homogeneous image pixels.
    """
    R_CG, t = camera_pose(x, mount_xyz_m)
    M = np.column_stack((R_CG[:, 1], R_CG[:, 2], t))
    H: FloatArray = intr.K @ M @ np.asarray(plane_to_yz, dtype=float)
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
