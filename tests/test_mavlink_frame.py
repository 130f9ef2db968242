"""The paper <-> MAVLink mapping (common/vehicle_frame.py) has the right signs everywhere."""

from __future__ import annotations

import math

import pytest

from common.model import nominal_step
from common.vehicle_frame import (
    ManualGains,
    body_to_paper,
    manual_control_to_paper,
    paper_to_body,
    paper_to_manual_control,
    psi_from_yaw_ned,
    wrap_pi,
    yaw_ned_from_psi,
)

QUADRANT_PSI = [0.6, 2.2, -2.2, -0.6]  # one heading in each quadrant of yaw
GAINS = ManualGains(u=2000.0, w=1000.0, r=2000.0)


def test_port_yaw_rate_is_negative_mavlink_yaw_rate() -> None:
    b = paper_to_body(0.1, 0.2, 0.3)
    assert (b.vx, b.vy, b.vz, b.yaw_rate) == (0.1, 0.0, 0.2, -0.3)
    assert body_to_paper(b.vx, b.vz, b.yaw_rate) == (0.1, 0.2, 0.3)


@pytest.mark.parametrize("psi", QUADRANT_PSI)
@pytest.mark.parametrize("heading", [0.0, 1.0, -2.5])
def test_yaw_and_psi_are_inverse_and_turn_opposite(psi: float, heading: float) -> None:
    yaw = yaw_ned_from_psi(psi, heading)
    assert psi_from_yaw_ned(yaw, heading) == pytest.approx(psi)
    # turning to port (psi grows) is turning anticlockwise: NED yaw decreases
    d = 0.01
    assert wrap_pi(yaw_ned_from_psi(psi + d, heading) - yaw) == pytest.approx(-d)


@pytest.mark.parametrize("psi", QUADRANT_PSI)
@pytest.mark.parametrize("heading", [0.0, 0.7])
def test_surge_moves_along_the_papers_heading(psi: float, heading: float) -> None:
    """Body-forward velocity rotated by NED yaw, expressed in G, matches model (3)."""
    u, dt = 0.2, 1.0
    yaw = yaw_ned_from_psi(psi, heading)
    vn, ve = u * math.cos(yaw), u * math.sin(yaw)  # NED velocity of a body-forward u
    # G is NED turned by `heading` about down: chi = N cos h + E sin h, y = -N sin h + E cos h
    vchi = vn * math.cos(heading) + ve * math.sin(heading)
    vy = -vn * math.sin(heading) + ve * math.cos(heading)
    x1 = nominal_step([0.0, 0.0, 0.0, psi], [u, 0.0, 0.0], dt)
    assert (vchi * dt, vy * dt) == pytest.approx((x1[0], x1[1]))


def test_manual_control_signs_and_neutral() -> None:
    assert paper_to_manual_control(0.0, 0.0, 0.0, GAINS) == paper_to_manual_control(
        -0.0, 0.0, -0.0, GAINS
    )
    n = paper_to_manual_control(0.0, 0.0, 0.0, GAINS)
    assert (n.x, n.y, n.z, n.r) == (0, 0, 500, 0)
    mc = paper_to_manual_control(0.1, 0.2, 0.3, GAINS)
    assert mc.x == 200  # forward
    assert mc.z == 300  # heave down -> below neutral
    assert mc.r == -600  # yaw to port -> left stick
    assert mc.y == 0  # sway never commanded
    assert manual_control_to_paper(mc.x, mc.z, mc.r, GAINS) == pytest.approx((0.1, 0.2, 0.3))


@pytest.mark.parametrize("value", [1e9, -1e9, math.inf, -math.inf, math.nan, 0.49, -0.51])
def test_manual_control_is_always_in_range(value: float) -> None:
    mc = paper_to_manual_control(value, value, value, GAINS)
    assert -1000 <= mc.x <= 1000 and -1000 <= mc.r <= 1000 and 0 <= mc.z <= 1000
    assert all(isinstance(v, int) for v in (mc.x, mc.y, mc.z, mc.r))
    if math.isnan(value):
        assert (mc.x, mc.y, mc.z, mc.r) == (0, 0, 500, 0)
