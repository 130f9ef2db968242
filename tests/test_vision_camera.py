"""The simulated camera: its geometry follows the convention of common/optics.py, its
field of view agrees with the constraints (8a)-(8b), and its frames are reproducible."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import default_config
from common.constraints import FovGeometry, state_constraints
from common.optics import (
    Intrinsics,
    camera_pose,
    project_points,
    project_points_with_jacobian,
    state_from_camera_pose,
)
from common.target import TargetLayout
from services.simplant.camera import UnderwaterCamera

CFG = default_config()


@pytest.fixture(scope="module")
def camera() -> UnderwaterCamera:
    return UnderwaterCamera(CFG, seed=3)


def test_intrinsics_put_the_image_borders_on_the_angles_of_view() -> None:
    intr = Intrinsics.from_config(CFG)
    a, b = CFG.a, CFG.b
    # Points on the rays at +-a/2 (chi-y plane) and +-b/2 (chi-z plane), vehicle at psi = 0.
    d = 2.0
    pts = [
        [0.0, d * math.tan(a / 2), 0.0],
        [0.0, -d * math.tan(a / 2), 0.0],
        [0.0, 0.0, d * math.tan(b / 2)],
        [0.0, 0.0, -d * math.tan(b / 2)],
    ]
    uv, depth = project_points([-d, 0.0, 0.0, 0.0], pts, intr)
    assert np.allclose(depth, d)
    assert uv[0, 0] == pytest.approx(intr.width - 0.5) and uv[1, 0] == pytest.approx(-0.5)
    assert uv[2, 1] == pytest.approx(intr.height - 0.5) and uv[3, 1] == pytest.approx(-0.5)


def test_psi_positive_turns_to_port_so_the_target_moves_right_in_the_image() -> None:
    intr = Intrinsics.from_config(CFG)
    centre = [[0.0, 0.0, 0.0]]
    ((u0, _),) = project_points([-1.0, 0.0, 0.0, 0.0], centre, intr)[0]
    ((u1, _),) = project_points([-1.0, 0.0, 0.0, 0.2], centre, intr)[0]
    # The starboard side of G (+y) appears on the image's right at psi = 0.
    ((u2, _),) = project_points([-1.0, 0.0, 0.0, 0.0], [[0.0, 0.1, 0.0]], intr)[0]
    assert u0 == pytest.approx(intr.cx) and u1 > u0 and u2 > u0
    # Vehicle below the target (z > 0, z down): the target appears in the upper half.
    ((_, v),) = project_points([-1.0, 0.0, 0.2, 0.0], centre, intr)[0]
    assert v < intr.cy


def test_state_and_camera_pose_round_trip_with_a_mount_offset() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = [rng.uniform(-2, -0.3), rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1.5, 1.5)]
        mount = rng.uniform(-0.1, 0.1, 3)
        R, t = camera_pose(x, mount)
        back, tilt = state_from_camera_pose(R, t, mount)
        assert np.allclose(back, x, atol=1e-12) and tilt == pytest.approx(0.0, abs=1e-9)


def test_analytic_projection_jacobian_matches_finite_differences() -> None:
    intr = Intrinsics.from_config(CFG)
    pts = TargetLayout.from_config(CFG).corners_G()
    x = np.array([-1.1, 0.3, 0.1, 0.3])
    mount = [0.1, 0.02, -0.03]
    uv, _, J = project_points_with_jacobian(x, pts, intr, mount)
    assert np.allclose(uv, project_points(x, pts, intr, mount)[0])
    for k in range(4):
        dx = np.zeros(4)
        dx[k] = 1e-6
        fd = (
            project_points(x + dx, pts, intr, mount)[0]
            - project_points(x - dx, pts, intr, mount)[0]
        )
        assert np.allclose(J[:, k], fd.reshape(-1) / 2e-6, atol=1e-5)


def test_marker_extent_is_the_constraints_target_size() -> None:
    layout = TargetLayout.from_config(CFG)
    corners = layout.corners_G()
    assert np.allclose(corners[:, 0], 0.0)
    assert np.allclose(np.abs(corners[:, 1]), CFG.target.y_T)
    assert np.allclose(np.abs(corners[:, 2]), CFG.target.z_T)
    tex, to_yz = layout.texture(4)
    h, w = tex.shape
    # Texel edges at -0.5 and w - 0.5 are the plate edges.
    lo = to_yz @ [-0.5, -0.5, 1.0]
    hi = to_yz @ [w - 0.5, h - 0.5, 1.0]
    assert np.allclose(lo[:2], -layout.plate_half_m) and np.allclose(hi[:2], layout.plate_half_m)


def test_field_of_view_agrees_with_constraints_8a_8b_at_zero_heading(
    camera: UnderwaterCamera,
) -> None:
    """At psi = 0 the camera sees the whole marker exactly when (8a) and (8b) hold (poses
    within 1 mm of an edge of the view excluded: either answer is right there)."""
    geo = FovGeometry.from_config(CFG)
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(2000):
        x = [rng.uniform(-2.5, -0.3), rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8), 0.0]
        g = np.array(state_constraints(x, geo)[:4], dtype=float)
        if np.min(np.abs(g)) < 0.001:
            continue
        checked += 1
        assert bool(np.all(g >= 0)) == camera.sees_whole_target(x), x
    assert checked > 1900


def test_field_of_view_and_8b_disagree_only_by_8bs_depth_error_when_turned(
    camera: UnderwaterCamera,
) -> None:
    """(8b) takes -chi as the depth of the target's top and bottom edges; the camera's depth
    is -chi cos(psi) - (y_p - y) sin(psi). So for psi != 0 the two may disagree, but only
    where (8b) is within tan(b/2) (|chi| (1 - cos psi) + |sin psi| (|y| + y_T)) of 0."""
    geo = FovGeometry.from_config(CFG)
    tb = math.tan(CFG.b / 2)
    rng = np.random.default_rng(3)
    disagree = 0
    for _ in range(3000):
        psi = rng.uniform(-math.radians(30), math.radians(30))
        x = [rng.uniform(-2.5, -0.3), rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8), psi]
        g = np.array(state_constraints(x, geo)[:4], dtype=float)
        if np.min(np.abs(g)) < 0.001:
            continue
        if bool(np.all(g >= 0)) != camera.sees_whole_target(x):
            disagree += 1
            bound = tb * (
                abs(x[0]) * (1 - math.cos(psi)) + abs(math.sin(psi)) * (abs(x[1]) + geo.y_T)
            )
            assert min(abs(g[2]), abs(g[3])) <= bound + 1e-9, x
    assert disagree > 0  # the effect is real at these headings


def test_8a_is_exact_at_any_heading(camera: UnderwaterCamera) -> None:
    geo = FovGeometry.from_config(CFG)
    intr = camera.intrinsics
    rng = np.random.default_rng(4)
    for _ in range(2000):
        x = [rng.uniform(-2.5, -0.3), rng.uniform(-1.0, 1.0), 0.0, rng.uniform(-0.6, 0.6)]
        g = np.array(state_constraints(x, geo)[:2], dtype=float)
        if np.min(np.abs(g)) < 0.005:
            continue
        uv, depth = camera.marker_corners_px(x)
        inside_u = bool(
            np.all(depth > 0) and np.all((uv[:, 0] >= -0.5) & (uv[:, 0] <= intr.width - 0.5))
        )
        assert bool(np.all(g >= 0)) == inside_u


def test_frames_are_reproducible_for_seed_and_index(camera: UnderwaterCamera) -> None:
    x = CFG.scenario.x_in
    a = camera.render(x, 5)
    assert a.shape == (CFG.camera.height, CFG.camera.width, 3) and a.dtype == np.uint8
    assert np.array_equal(a, UnderwaterCamera(CFG, seed=3).render(x, 5))
    assert not np.array_equal(a, camera.render(x, 6))
    assert not np.array_equal(a, UnderwaterCamera(CFG, seed=4).render(x, 5))


def test_water_attenuates_contrast_with_range(camera: UnderwaterCamera) -> None:
    def contrast(d: float) -> float:
        x = [-d, 0.0, 0.0, 0.0]
        img = camera.render(x, 0).astype(float).mean(axis=2)
        uv, _ = camera.marker_corners_px(x)
        (u0, v0), (u1, _v1) = uv.min(axis=0), uv.max(axis=0)
        inner = img[int(v0) + 2 : int(v0) + 4, int(u0) + 3 : int(u1) - 3].mean()  # black border
        side = max(2, int(0.5 * (u1 - u0) / 6))
        outer = img[int(v0) - side : int(v0) - 2, int(u0) : int(u1)].mean()  # white plate
        return float(outer - inner)

    assert contrast(0.5) > contrast(1.5) > contrast(2.5) > 10.0
