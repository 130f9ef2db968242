"""Closed loop through MAVLink: paper control -> link -> vehicle -> plant -> telemetry.

In all four quadrants of yaw and both command modes, a yaw rate to port (r > 0) makes the
vehicle's reported NED yaw decrease and the paper's psi (recovered from telemetry) grow;
heave down (w > 0) makes the reported depth grow; and the recovered psi matches the plant.
"""

from __future__ import annotations

import math

import pytest
from _mavlink_support import SwitchableClock, link_and_vehicle, make_config, polled

from common.model import nominal_step
from common.vehicle_frame import psi_from_yaw_ned, wrap_pi

DT = 0.05


@pytest.mark.parametrize("command_mode", ["guided_velocity", "manual_control"])
@pytest.mark.parametrize("psi0", [0.6, 2.2, -2.2, -0.6])
@pytest.mark.parametrize("r_sign", [1.0, -1.0])
def test_yaw_rate_sign_in_every_quadrant(command_mode: str, psi0: float, r_sign: float) -> None:
    heading = 0.4  # G's chi axis is not north: the offset must cancel out
    clock = SwitchableClock()
    cfg = make_config(
        mavlink__command_mode=command_mode, vehicle__heading_of_chi_deg=math.degrees(heading),
        mavlink__attitude_hz=10.0,  # a GCS's rate: the match below is then within 0.04 rad
    )  # fmt: skip
    x = [-1.0, 0.2, 0.1, psi0]
    with link_and_vehicle(cfg, clock=clock) as (link, vehicle):
        vehicle.set_state(x)
        with polled(vehicle):
            link.handshake()
        t = clock.freeze()
        cmd = (0.1, 0.1, 0.25 * r_sign)
        yaws, depths = [], []
        for _ in range(40):  # 2 s
            t += DT
            clock.set(t)
            link.send_velocity(*cmd, now=t)
            link.poll(now=t)
            vehicle.poll(now=t, timeout_s=0.002)
            x = nominal_step(x, vehicle.body_velocity(t), DT)
            vehicle.set_state(x, now=t)
            tel = link.telemetry
            if tel.yaw is not None and tel.depth_m is not None:
                yaws.append(tel.yaw)
                depths.append(tel.depth_m)
        assert len(yaws) > 10
        d_yaw = wrap_pi(yaws[-1] - yaws[0])
        assert math.copysign(1.0, d_yaw) == -r_sign  # port is anticlockwise: NED yaw falls
        psi_tel = psi_from_yaw_ned(yaws[-1], heading)
        assert wrap_pi(psi_tel - psi0) * r_sign > 0.1
        # at most one ATTITUDE period and one poll late (plus float rounding)
        late_s = 1.0 / cfg.mavlink.attitude_hz + DT
        assert wrap_pi(psi_tel - x[3]) == pytest.approx(0.0, abs=0.25 * late_s + 1e-6)
        assert depths[-1] > depths[0] + 0.05  # w > 0 is down
        assert x[3] - psi0 == pytest.approx(r_sign * (abs(x[3] - psi0)))
