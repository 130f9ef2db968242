"""The state constraints (8a)-(8c): convention, ray casting and the tightened sets X_j."""

from __future__ import annotations

import math

import numpy as np

from common.config import default_config
from common.constraints import (
    CONSTRAINT_NAMES,
    FovGeometry,
    input_violation,
    state_constraints,
    state_violation,
)

CFG = default_config()
GEO = FovGeometry.from_config(CFG)


def _sees_target_by_ray_casting(x: np.ndarray) -> bool:
    """True when both target edges (0, +-y_T) lie within heading +- a/2 (chi-y plane)."""
    chi, y, _, psi = x
    heading = -psi  # psi positive to port = towards -y: bearing angle measured towards +y
    for edge in (-GEO.y_T, GEO.y_T):
        bearing = math.atan2(edge - y, -chi)
        if abs(bearing - heading) > GEO.a / 2:
            return False
    return True


def test_x_in_is_feasible_and_looks_at_the_target() -> None:
    x_in = np.array(CFG.scenario.x_in)
    assert state_violation(x_in, GEO) == 0.0
    assert _sees_target_by_ray_casting(x_in)


def test_point_just_outside_the_field_of_view_is_refused() -> None:
    # Put the target's starboard edge exactly on the starboard edge of the view, then
    # move the vehicle 1 mm further to port: (8a_1) must fail, by 1 mm.
    chi, psi = -1.0, 0.2
    y_edge = GEO.y_T - chi * math.tan(psi - GEO.a / 2)
    inside = np.array([chi, y_edge + 1e-3, 0.0, psi])
    outside = np.array([chi, y_edge - 1e-3, 0.0, psi])
    assert state_violation(inside, GEO) == 0.0
    assert math.isclose(state_violation(outside, GEO), 1e-3, rel_tol=1e-9)
    assert not _sees_target_by_ray_casting(outside)


def test_fov_constraint_agrees_with_ray_casting_on_random_poses() -> None:
    rng = np.random.default_rng(7)
    agree = 0
    for _ in range(2000):
        x = np.array([rng.uniform(-2.4, -0.3), rng.uniform(-1, 1), 0.0, rng.uniform(-0.8, 0.8)])
        g = state_constraints(x, GEO)
        fov_ok = g[0] >= 0 and g[1] >= 0
        assert fov_ok == _sees_target_by_ray_casting(x), x
        agree += 1
    assert agree == 2000


def test_vertical_and_range_constraints() -> None:
    tb = math.tan(GEO.b / 2)
    chi = -1.0
    z_lim = -chi * tb - GEO.z_T
    assert state_violation([chi, 0.0, z_lim - 1e-3, 0.0], GEO) == 0.0
    assert state_violation([chi, 0.0, -(z_lim + 1e-3), 0.0], GEO) > 0.0
    far = [-GEO.R_max - 0.01, 0.0, 0.0, 0.0]
    assert state_violation(far, GEO) > 0.0  # (8c)
    assert state_violation([-0.6, 0.0, 0.0, GEO.psi_max + 0.01], GEO) > 0.0


def test_tightened_constraint_holds_for_every_point_of_the_ball() -> None:
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(400):
        x = np.array(
            [
                rng.uniform(-2.0, -0.4),
                rng.uniform(-0.6, 0.6),
                rng.uniform(-0.3, 0.3),
                rng.uniform(-0.5, 0.5),
            ]
        )
        rho = rng.uniform(0.0, 0.2)
        if min(state_constraints(x, GEO, rho)) < 0:
            continue
        checked += 1
        for _ in range(30):
            d = rng.normal(size=3)
            d *= rho * rng.uniform(0, 1) ** (1 / 3) / np.linalg.norm(d)
            y = x + np.array([d[0], d[1], d[2], 0.0])
            assert min(state_constraints(y, GEO)) >= -1e-12
        # and the worst point on the sphere along the normal of 8a_1 touches the edge
    assert checked > 50


def test_tightening_is_exact_along_the_edge_normal() -> None:
    x = np.array([-1.0, 0.1, 0.0, 0.1])
    g0 = state_constraints(x, GEO)[0]
    t = math.tan(x[3] - GEO.a / 2)
    normal = np.array([t, 1.0]) / math.hypot(t, 1.0)  # gradient of 8a_1 in (chi, y)
    rho = 0.05
    assert math.isclose(state_constraints(x, GEO, rho)[0], g0 - rho * math.hypot(t, 1.0))
    moved = x - rho * np.array([normal[0], normal[1], 0.0, 0.0])
    assert math.isclose(state_constraints(moved, GEO)[0], state_constraints(x, GEO, rho)[0])


def test_constraint_names_and_input_violation() -> None:
    assert len(CONSTRAINT_NAMES) == len(state_constraints([-1.0, 0.0, 0.0, 0.0], GEO))
    assert input_violation([[0.2, -0.3, 0.3]], (0.2, 0.3, 0.3)) == 0.0
    assert math.isclose(input_violation([[0.25, 0.0, 0.0]], (0.2, 0.3, 0.3)), 0.05)
